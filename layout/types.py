"""The layout stage's output container."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bevcore.checks import check_shape
from bevcore.errors import BevappsError
from layout.grid import BevGrid

__all__ = ["Layout", "check_occupancy"]


def check_occupancy(name: str, grid_values: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Validate one occupancy grid: (N, N) float32, finite, in [0, 1].

    Args:
        name: the argument or field, for messages (``"Layout.road"``).
        grid_values: the grid, (N, N) float32 probabilities.
        grid: the BEV grid it must match.

    Returns:
        ``grid_values``, unchanged.

    Raises:
        BevappsError: naming ``name`` and what is wrong (type, shape, dtype, non-finite or
            out-of-range values).
    """
    a = grid_values
    if not isinstance(a, np.ndarray):
        raise BevappsError(f"{name} must be a numpy array, got {type(a).__name__}")
    check_shape(name, a, grid.shape, detail=f"for {grid}")
    if a.dtype != np.float32:
        raise BevappsError(f"{name} must be float32, got {a.dtype}")
    lo, hi = float(a.min()), float(a.max())  # NaN propagates into both
    if not (lo >= 0.0 and hi <= 1.0):
        bad = ~np.isfinite(a)
        if bad.any():
            raise BevappsError(f"{name} contains {int(bad.sum())} non-finite values")
        raise BevappsError(f"{name} values must lie in [0, 1], got range [{lo:.4g}, {hi:.4g}]")
    return a


@dataclass(frozen=True, eq=False)
class Layout:
    """BEV layout of one frame; a cell counts as occupied at > 0.5.

    Args:
        road: (N, N) float32 probabilities of road, in [0, 1].
        vehicle: (N, N) float32 probabilities of vehicle occupancy, in [0, 1].
        grid: the BEV grid of both (N = ``grid.size``).
        frame: the frame index in its sequence, ≥ 0.
        time_s: its timestamp, seconds, finite.

    Raises:
        BevappsError: naming the field, if ``grid`` is not a :class:`BevGrid`, a grid is not a finite
            (N, N) float32 array in [0, 1], ``frame`` is not a non-negative integer or ``time_s`` not finite.
    """

    road: np.ndarray
    vehicle: np.ndarray
    grid: BevGrid = field(default_factory=BevGrid)
    frame: int = 0
    time_s: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.grid, BevGrid):
            raise BevappsError(f"Layout.grid must be a BevGrid, got {type(self.grid).__name__}")
        check_occupancy("Layout.road", self.road, self.grid)
        check_occupancy("Layout.vehicle", self.vehicle, self.grid)
        if isinstance(self.frame, bool) or not isinstance(self.frame, (int, np.integer)) or self.frame < 0:
            raise BevappsError(f"Layout.frame must be a non-negative integer, got {self.frame!r}")
        if not np.isfinite(self.time_s):
            raise BevappsError(f"Layout.time_s must be finite, got {self.time_s!r}")

    @classmethod
    def empty(cls, grid: BevGrid | None = None, frame: int = 0, time_s: float = 0.0) -> "Layout":
        """A layout with nothing on it (road and vehicle all zero).

        Args:
            grid: the BEV grid (None: the default :class:`BevGrid`).
            frame: the frame index in its sequence.
            time_s: the timestamp, seconds.

        Returns:
            A new :class:`Layout` with (N, N) float32 zero grids.

        Raises:
            BevappsError: if ``frame`` is not a non-negative integer or ``time_s`` is not finite.
        """
        grid = grid or BevGrid()
        z = np.zeros(grid.shape, np.float32)
        return cls(road=z, vehicle=z.copy(), grid=grid, frame=frame, time_s=time_s)
