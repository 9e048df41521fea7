"""The bird's-eye-view grid: one definition used by every module.

Convention (the official MonoLayout code's; see docs/conventions.md):

* KITTI camera frame: x right, y down, z forward, metres; a box's ``(x, z)`` is its
  ground contact point.
* ``N × N`` cells covering lateral ``x ∈ [−R/2, R/2)`` and forward ``z ∈ (0, R]``
  (``R = 40 m`` by default), cell size ``R / N`` m.
* column ``c = floor((x + R/2) / res)``, row ``r = floor((R − z) / res)``: row 0 is
  ``R`` metres ahead, forward is image-up, and the ego camera sits just below the
  bottom-centre of the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevcore.errors import BevappsError

__all__ = ["BevGrid", "MAX_GRID_SIZE", "MAX_METRES", "SquareGrid"]

#: Cells per side at most: 4096 cells over 40 m are 1 cm cells, finer than any layout network
#: predicts (MonoLayout: 128 or 256), and one float32 grid is already 64 MiB.
MAX_GRID_SIZE = 4096
#: Coordinates (and sizes) handed to the grid arithmetic, metres: within this, cell indices are
#: exact in float64 and int64 (1e300 would overflow the cast to int64 silently).
MAX_METRES = 1e6


class SquareGrid:
    """The cell arithmetic of a square BEV grid, written once for every grid class.

    A grid class (:class:`BevGrid`, :class:`forecast.inputs.grids.InferGrid`) has ``size``, its
    cells per side, and ``res_m``, the cell side in metres, and defines its own map between
    metres and continuous cell coordinates (``metres_to_continuous`` and its inverse
    ``continuous_to_metres``); the cells, their centres and the bounds follow from them here.
    Continuous cell coordinates: cell ``(r, c)`` spans ``[r, r+1) × [c, c+1)``.
    """

    size: int
    res_m: float

    @property
    def shape(self) -> tuple[int, int]:
        return (self.size, self.size)

    def metres_to_continuous(self, xz_m: np.ndarray) -> np.ndarray:
        """Continuous cell coordinates of points (each grid class has its own).

        Args:
            xz_m: (..., 2) lateral x and forward z, metres (array-like).

        Returns:
            (..., 2) float64 ``(row, col)`` in cells.

        Raises:
            NotImplementedError: always; a grid class defines it.
        """
        raise NotImplementedError(f"{type(self).__name__} does not define metres_to_continuous")

    def continuous_to_metres(self, rc: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`metres_to_continuous` (each grid class has its own).

        Args:
            rc: (..., 2) float ``(row, col)`` continuous cell coordinates, cells (array-like).

        Returns:
            (..., 2) float64 ``(x, z)``, metres.

        Raises:
            NotImplementedError: always; a grid class defines it.
        """
        raise NotImplementedError(f"{type(self).__name__} does not define continuous_to_metres")

    def metres_to_cells(self, xz_m: np.ndarray) -> np.ndarray:
        """Integer cell indices of points.

        Points outside the grid give indices outside ``[0, N)``; see :meth:`contains`.
        Coordinates must be finite and within :data:`MAX_METRES` (the int64 cast would
        silently wrap otherwise).

        Args:
            xz_m: (..., 2) lateral x and forward z, metres (array-like).

        Returns:
            (..., 2) int64 ``(row, col)`` cell indices (the floor of :meth:`metres_to_continuous`).

        Raises:
            BevappsError: if the last dimension is not 2, or a coordinate is not finite or lies
                beyond :data:`MAX_METRES`.
        """
        rc = self.metres_to_continuous(xz_m)
        if not (np.abs(rc) <= MAX_METRES / self.res_m).all():
            if not np.isfinite(rc).all():
                bad = np.asarray(xz_m, dtype=np.float64).reshape(-1, 2)
                row = int(np.flatnonzero(~np.isfinite(bad).all(axis=1))[0])
                raise BevappsError(f"xz_m must be finite, got non-finite values (first at point {row}: "
                                   f"{bad[row].tolist()})")
            raise BevappsError(f"xz_m must be finite and within {MAX_METRES:g} m, got values up to "
                               f"{float(np.nanmax(np.abs(np.asarray(xz_m, dtype=np.float64)))):g}")
        return np.floor(rc).astype(np.int64)

    def cells_to_metres(self, rc: np.ndarray) -> np.ndarray:
        """Centres of cells.

        Args:
            rc: (..., 2) integer ``(row, col)`` cell indices (array-like).

        Returns:
            (..., 2) float64 ``(x, z)`` of the cell centres, metres.

        Raises:
            BevappsError: if the last dimension of ``rc`` is not 2.
        """
        return self.continuous_to_metres(np.asarray(rc, dtype=np.float64) + 0.5)

    def contains(self, xz_m: np.ndarray) -> np.ndarray:
        """Which points fall on the grid.

        Args:
            xz_m: (..., 2) lateral x and forward z, metres (array-like).

        Returns:
            (...,) bool, true where the point's cell is on the grid.

        Raises:
            BevappsError: as :meth:`metres_to_cells` (last dimension not 2, non-finite or too
                large coordinates).
        """
        return self.cells_in_bounds(self.metres_to_cells(xz_m))

    def cells_in_bounds(self, rc: np.ndarray) -> np.ndarray:
        """Which integer ``(row, col)`` indices lie on the grid.

        Args:
            rc: (..., 2) integer ``(row, col)`` cell indices (array-like).

        Returns:
            (...,) bool, true where both indices are in ``[0, N)``.
        """
        rc = np.asarray(rc)
        return np.all((rc >= 0) & (rc < self.size), axis=-1)

    def cell_centres_m(self) -> np.ndarray:
        """(N, N, 2) ``(x, z)`` of every cell centre, metres."""
        r, c = np.meshgrid(np.arange(self.size), np.arange(self.size), indexing="ij")
        return self.cells_to_metres(np.stack([r, c], axis=-1))


@dataclass(frozen=True)
class BevGrid(SquareGrid):
    """A square BEV grid in front of the camera.

    A point is on it (:meth:`~SquareGrid.contains`) for ``x ∈ [−R/2, R/2)`` and ``z ∈ (0, R]``
    (the row convention): a point at z = 0 (the camera's depth) lies just below the last row.

    Args:
        size: cells per side, ``N`` (128 for MonoLayout's 512² models, 256 for 1024²).
        range_m: side length of the covered square, metres.
    """

    size: int = 128
    range_m: float = 40.0

    def __post_init__(self) -> None:
        if not isinstance(self.size, (int, np.integer)) or isinstance(self.size, bool) or self.size <= 0:
            raise BevappsError(f"BevGrid.size must be a positive integer, got {self.size!r}")
        if self.size > MAX_GRID_SIZE:
            raise BevappsError(f"BevGrid.size must be at most {MAX_GRID_SIZE} cells per side, got {self.size}")
        if isinstance(self.range_m, bool) or not isinstance(self.range_m, (int, float, np.floating, np.integer)) \
                or not np.isfinite(self.range_m) or self.range_m <= 0 or self.range_m > MAX_METRES:
            raise BevappsError(f"BevGrid.range_m must be a positive finite number of metres up to {MAX_METRES:g}, "
                               f"got {self.range_m!r}")

    @property
    def res_m(self) -> float:
        """Cell side, metres."""
        return self.range_m / self.size

    @property
    def x_min_m(self) -> float:
        return -self.range_m / 2

    @property
    def x_max_m(self) -> float:
        return self.range_m / 2

    @property
    def z_min_m(self) -> float:
        return 0.0

    @property
    def z_max_m(self) -> float:
        return self.range_m

    @property
    def cell_area_m2(self) -> float:
        return self.res_m**2

    # -- conversions -------------------------------------------------------------------

    def metres_to_continuous(self, xz_m: np.ndarray) -> np.ndarray:
        """Continuous cell coordinates of points.

        Args:
            xz_m: (..., 2) lateral x and forward z, metres (array-like).

        Returns:
            (..., 2) float64 ``(row, col)`` in cells, where cell ``(r, c)`` spans
            ``[r, r+1) × [c, c+1)``.

        Raises:
            BevappsError: if the last dimension of ``xz_m`` is not 2.
        """
        xz = np.asarray(xz_m, dtype=np.float64)
        if xz.shape[-1:] != (2,):
            raise BevappsError(f"xz_m must have shape (..., 2), got {xz.shape}")
        rc = np.empty_like(xz)
        rc[..., 0] = (self.range_m - xz[..., 1]) / self.res_m
        rc[..., 1] = (xz[..., 0] + self.range_m / 2) / self.res_m
        return rc

    def continuous_to_metres(self, rc: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`metres_to_continuous`.

        Args:
            rc: (..., 2) float ``(row, col)`` continuous cell coordinates, cells (array-like).

        Returns:
            (..., 2) float64 ``(x, z)``, metres.

        Raises:
            BevappsError: if the last dimension of ``rc`` is not 2.
        """
        rc = np.asarray(rc, dtype=np.float64)
        if rc.shape[-1:] != (2,):
            raise BevappsError(f"rc must have shape (..., 2), got {rc.shape}")
        xz = np.empty_like(rc)
        xz[..., 0] = rc[..., 1] * self.res_m - self.range_m / 2
        xz[..., 1] = self.range_m - rc[..., 0] * self.res_m
        return xz
