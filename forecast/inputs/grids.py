"""The forecaster's output grids and resampling between grids (with optional ego motion).

Two grids are in use:

* **native**: our :class:`~layout.grid.BevGrid` (128², 0.3125 m by default), unchanged;
* **INFER**: :class:`InferGrid`, INFER's 256² grid at 0.5 m per cell (128 m × 128 m).
  MonoLayout's 40 m × 40 m square is *placed* into it, not stretched: it covers 80 × 80
  INFER cells. By default the ego camera sits at the **bottom centre** of the INFER grid,
  as it does in ours (continuous cell coordinates ``row = 256``, ``col = 128`` for
  ``x = z = 0``), so our grid occupies INFER rows 176–255 and columns 88–167; the rest of
  the INFER grid lies outside what a MonoLayout layout observes and is zero.

Both grids share the camera-frame convention of docs/conventions.md (x right, z forward, row 0
farthest ahead) and both are :class:`~layout.grid.SquareGrid` subclasses: each has its own
``metres_to_continuous`` and ``continuous_to_metres``, and the rest (``metres_to_cells``,
``cells_to_metres``, ``contains``, ``cells_in_bounds``, ``cell_centres_m``, ``shape``) is the
base class's, so code written for one takes either.

Continuous cell coordinates: cell ``(r, c)`` spans ``[r, r+1) × [c, c+1)``; its centre is
``(r + 0.5, c + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from bevcore.constants import KITTI_CAMERA_HEIGHT_M
from bevcore.errors import BevappsError
from layout.grid import BevGrid, SquareGrid

__all__ = [
    "GRID_MODES",
    "InferGrid",
    "ground_affine",
    "ground_transforms",
    "output_grid",
    "resample",
    "transform_points_xz",
]

GRID_MODES = ("native", "infer")


@dataclass(frozen=True)
class InferGrid(SquareGrid):
    """A square BEV grid with the ego at an arbitrary (continuous) cell position.

    size: cells per side; res_m: cell side, metres; ego_row / ego_col: continuous cell
    coordinates of the camera's ground point ``x = z = 0``. Row ``r`` of a point is
    ``ego_row − z / res_m``, its column ``ego_col + x / res_m``. The cells, their centres
    and the bounds are :class:`~layout.grid.SquareGrid`'s, as for :class:`~layout.grid.BevGrid`.
    """

    size: int = 256
    res_m: float = 0.5
    ego_row: float = 256.0
    ego_col: float = 128.0

    def __post_init__(self) -> None:
        if not isinstance(self.size, (int, np.integer)) or isinstance(self.size, bool) or self.size <= 0:
            raise BevappsError(f"InferGrid.size must be a positive integer, got {self.size!r}")
        if not (np.isfinite(self.res_m) and self.res_m > 0):
            raise BevappsError(f"InferGrid.res_m must be a positive finite number, got {self.res_m!r}")
        if not (np.isfinite(self.ego_row) and np.isfinite(self.ego_col)):
            raise BevappsError(
                f"InferGrid.ego_row/ego_col must be finite, got {self.ego_row!r}, {self.ego_col!r}"
            )

    @property
    def range_m(self) -> float:
        return self.size * self.res_m

    def metres_to_continuous(self, xz_m: np.ndarray) -> np.ndarray:
        """Ground points → continuous cell coordinates ``(ego_row − z / res_m, ego_col + x / res_m)``.

        Args:
            xz_m: (..., 2) float points ``(x, z)``, metres, camera frame.

        Returns:
            (..., 2) float64 continuous ``(row, col)``.

        Raises:
            BevappsError: the last axis is not of size 2.
        """
        xz = np.asarray(xz_m, dtype=np.float64)
        if xz.shape[-1:] != (2,):
            raise BevappsError(f"xz_m must have shape (..., 2), got {xz.shape}")
        return np.stack(
            [self.ego_row - xz[..., 1] / self.res_m, self.ego_col + xz[..., 0] / self.res_m], axis=-1
        )

    def continuous_to_metres(self, rc: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`metres_to_continuous`.

        Args:
            rc: (..., 2) float continuous ``(row, col)`` cell coordinates.

        Returns:
            (..., 2) float64 points ``(x, z)``, metres.

        Raises:
            BevappsError: the last axis is not of size 2.
        """
        rc = np.asarray(rc, dtype=np.float64)
        if rc.shape[-1:] != (2,):
            raise BevappsError(f"rc must have shape (..., 2), got {rc.shape}")
        return np.stack(
            [(rc[..., 1] - self.ego_col) * self.res_m, (self.ego_row - rc[..., 0]) * self.res_m], axis=-1
        )

    @classmethod
    def like(cls, grid: BevGrid) -> "InferGrid":
        """The :class:`InferGrid` equal to a :class:`BevGrid` (same cells, same metres).

        Args:
            grid: the native grid (ego at the bottom centre: ``ego_row = size``, ``ego_col = size / 2``).

        Returns:
            The equivalent :class:`InferGrid`.
        """
        return cls(size=grid.size, res_m=grid.res_m, ego_row=float(grid.size), ego_col=grid.size / 2)


def output_grid(mode: str, grid: BevGrid, infer_grid: InferGrid | None = None) -> BevGrid | InferGrid:
    """The grid channels are rendered on.

    Args:
        mode: ``"native"`` or ``"infer"`` (:data:`GRID_MODES`).
        grid: the native grid of the layouts.
        infer_grid: the INFER grid to use for ``"infer"``; ``None`` = :class:`InferGrid` defaults
            (256², 0.5 m).

    Returns:
        ``grid`` for ``"native"``; ``infer_grid`` (or the default INFER grid) for ``"infer"``.

    Raises:
        BevappsError: an unknown mode (the message lists the valid ones).
    """
    if mode == "native":
        return grid
    if mode == "infer":
        return infer_grid or InferGrid()
    raise BevappsError(f"unknown grid mode {mode!r}; valid: {', '.join(GRID_MODES)}")


def transform_points_xz(T: np.ndarray, xz_m: np.ndarray, camera_height_m: float = KITTI_CAMERA_HEIGHT_M) -> np.ndarray:
    """Ground points through rigid camera transforms.

    The points are taken on the road (``y = camera_height_m``); the height change is dropped,
    so they stay on the ground plane.

    Args:
        T: (..., 4, 4) float rigid ``dst_T_src``, translation in metres.
        xz_m: (..., P, 2) float ground points ``(x, z)`` in the source camera frame, metres.
        camera_height_m: camera height above the road, metres.

    Returns:
        (..., P, 2) float64 points ``(x, z)`` in the destination frame, metres.
    """
    A = ground_affine(T, camera_height_m)
    xz = np.asarray(xz_m, dtype=np.float64)
    return np.einsum("...ij,...pj->...pi", A[..., :2, :2], xz) + A[..., None, :2, 2]


def ground_transforms(frame0_T_cam: np.ndarray, frames: np.ndarray, ref_frame: int) -> np.ndarray:
    """Transforms from each camera frame ``k`` of ``frames`` to camera frame ``ref_frame``.

    Args:
        frame0_T_cam: (T, 4, 4) float poses (``p_frame0 = P_k · p_k``), metres, as
            :meth:`KittiTracking.poses` gives.
        frames: (K,) int frame indices.
        ref_frame: index of the reference frame.

    Returns:
        (K, 4, 4) float64 ``ref_T_k``.

    Raises:
        BevappsError: ``frame0_T_cam`` not (T, 4, 4), or a frame (or ``ref_frame``) negative
            or beyond the last pose.
    """
    poses = np.asarray(frame0_T_cam, dtype=np.float64)
    frames = np.asarray(frames, dtype=np.int64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise BevappsError(f"frame0_T_cam must have shape (T, 4, 4), got {poses.shape}")
    hi = int(max(frames.max(initial=0), ref_frame))
    if hi >= len(poses) or frames.min(initial=0) < 0 or ref_frame < 0:
        raise BevappsError(f"frames up to {hi} requested but only {len(poses)} poses are available")
    return np.linalg.inv(poses[ref_frame])[None] @ poses[frames]


def ground_affine(T: np.ndarray, camera_height_m: float = KITTI_CAMERA_HEIGHT_M) -> np.ndarray:
    """Rigid camera transforms → affine maps of ground points ``(x, z, 1)``.

    The points are taken on the road (``y = camera_height_m``); the height change is dropped.

    Args:
        T: (..., 4, 4) float rigid ``dst_T_src``, translation in metres.
        camera_height_m: camera height above the road, metres.

    Returns:
        (..., 3, 3) float64 affine maps (last row ``(0, 0, 1)``), translation in metres.
    """
    T = np.asarray(T, dtype=np.float64)
    A = np.zeros(T.shape[:-2] + (3, 3))
    A[..., :2, :2] = T[..., [0, 2], :][..., :, [0, 2]]
    A[..., :2, 2] = T[..., [0, 2], 1] * camera_height_m + T[..., [0, 2], 3]
    A[..., 2, 2] = 1.0
    return A


def _metres_to_cont(grid: BevGrid | InferGrid) -> np.ndarray:
    """(3, 3) affine map ``(x, z, 1)`` metres → ``(col, row, 1)`` continuous cell coordinates."""
    o, ex, ez = grid.metres_to_continuous(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    ex, ez = ex - o, ez - o
    return np.array([[ex[1], ez[1], o[1]], [ex[0], ez[0], o[0]], [0.0, 0.0, 1.0]])


def resample(
    images: np.ndarray,
    src: BevGrid | InferGrid,
    dst: BevGrid | InferGrid,
    dst_T_src: np.ndarray | None = None,
    mode: str = "bilinear",
    camera_height_m: float = KITTI_CAMERA_HEIGHT_M,
) -> np.ndarray:
    """Resample images from grid ``src`` onto grid ``dst``, optionally moving them rigidly.

    Each destination cell centre is mapped into the source image and sampled (``"bilinear"``
    between source cell centres, or ``"nearest"``); what falls outside the source grid is 0
    (the semantics of ``torch.nn.functional.grid_sample`` with ``align_corners=False`` and
    zero padding; it is what runs). Vectorised over the batch.

    Args:
        images: (B, C, N, N) or (B, N, N) float images on ``src`` (N = ``src.size``).
        src: the images' grid.
        dst: the output grid (side M).
        dst_T_src: (B, 4, 4) float rigid transforms from each image's camera frame to the
            destination camera frame (ego motion), metres; ``None`` = same frame.
        mode: ``"bilinear"`` or ``"nearest"``.
        camera_height_m: camera height above the road, metres.

    Returns:
        (B, C, M, M) (or (B, M, M)) float32 images on ``dst``.

    Raises:
        BevappsError: images of another shape than ``src``'s, an unknown mode, or
            ``dst_T_src`` not finite of shape (B, 4, 4).
    """
    x = np.ascontiguousarray(images, dtype=np.float32)
    squeeze = x.ndim == 3
    if squeeze:
        x = x[:, None]
    if x.ndim != 4 or tuple(x.shape[-2:]) != src.shape:
        raise BevappsError(f"images must have shape (B, C, {src.size}, {src.size}) for {src}, got {x.shape}")
    if mode not in ("bilinear", "nearest"):
        raise BevappsError(f"resample mode must be 'bilinear' or 'nearest', got {mode!r}")
    b = x.shape[0]
    if dst_T_src is None and dst == src:
        return x[:, 0] if squeeze else x
    # Every step is affine in the ground plane, so one (3, 3) map per image takes the
    # destination's cell indices to the source's: dst cells → dst metres → (ego motion)
    # source-frame metres → source cells.
    if dst_T_src is None:
        G = np.broadcast_to(np.eye(3), (b, 3, 3))
    else:
        T = np.asarray(dst_T_src, dtype=np.float64)
        if T.shape != (b, 4, 4) or not np.isfinite(T).all():
            raise BevappsError(f"dst_T_src must be finite with shape ({b}, 4, 4), got {T.shape}")
        G = ground_affine(np.linalg.inv(T), camera_height_m)
    # grid_sample's normalised coordinates (align_corners=False): −1 and 1 are the outer
    # edges of the grid, so u = 2·col / N − 1 and v = 2·row / N − 1
    to_norm = lambda k: np.array([[2.0 / k, 0.0, -1.0], [0.0, 2.0 / k, -1.0], [0.0, 0.0, 1.0]])  # noqa: E731
    A = (
        (to_norm(src.size) @ _metres_to_cont(src))[None]
        @ G
        @ np.linalg.inv(to_norm(dst.size) @ _metres_to_cont(dst))[None]
    )
    th = torch.as_tensor(np.ascontiguousarray(A[:, :2]), dtype=torch.float32)[:, :, :, None, None]
    m = dst.size
    centres = (torch.arange(m, dtype=torch.float32) + 0.5) * (2.0 / m) - 1.0  # normalised cell centres
    u, v = centres[None, :], centres[:, None]  # u along columns, v along rows
    sample_at = torch.stack(
        [th[:, 0, 0] * u + th[:, 0, 1] * v + th[:, 0, 2], th[:, 1, 0] * u + th[:, 1, 1] * v + th[:, 1, 2]],
        dim=-1,
    )  # (B, M, M, 2)
    out = F.grid_sample(
        torch.from_numpy(x), sample_at, mode=mode, padding_mode="zeros", align_corners=False
    ).numpy()
    out = np.ascontiguousarray(out, dtype=np.float32)
    return out[:, 0] if squeeze else out
