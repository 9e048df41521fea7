"""Boxes on the ground plane → vehicle occupancy and an instance label image.

A box is its ground contact point ``(x, z)``, footprint length and width and KITTI's
``rotation_y`` (yaw about the camera's y axis: 0 = length axis along +x, −π/2 = along +z).

Two rasterisation modes:

* ``"subcell"`` (default): the exact footprint, not snapped to cells; a cell is filled
  when its centre lies inside it (exact half-plane tests on each box's window of cells,
  vectorised over boxes). OpenCV's ``fillPoly`` is not used here: it also fills every
  cell its outline touches, which inflates a 4 m × 2 m car from 72 to 112 cells.
* ``"monolayout_compat"``: the official MonoLayout ground-truth generator's arithmetic —
  centre and sizes truncated to whole cells, then filled with Pillow's polygon drawing —
  so that its layouts can be reproduced cell for cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from bevcore.errors import BevappsError
from layout.grid import MAX_METRES, BevGrid

__all__ = ["RASTER_MODES", "Raster", "box_corners_xz_m", "rasterise_boxes"]

RASTER_MODES = ("subcell", "monolayout_compat")


@dataclass(frozen=True, eq=False)
class Raster:
    """The rasterised boxes of :func:`rasterise_boxes`.

    Args:
        occupancy: (N, N) float32 in [0, 1].
        label_image: (N, N) int32, 0 = none, k+1 = box k.
    """

    occupancy: np.ndarray
    label_image: np.ndarray


def box_corners_xz_m(centre_xz_m: np.ndarray, size_lw_m: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Footprint corners of ground-plane boxes, in convex order.

    Args:
        centre_xz_m: (K, 2) box centres ``(x, z)``, metres (reshaped to (-1, 2)).
        size_lw_m: (K, 2) length and width, metres.
        yaw_rad: (K,) heading, KITTI ``rotation_y``, radians.

    Returns:
        (K, 4, 2) float64 corner ``(x, z)``, metres.
    """
    centre = np.asarray(centre_xz_m, dtype=np.float64).reshape(-1, 2)
    size = np.asarray(size_lw_m, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
    # length axis in (x, z) for KITTI's rotation_y; the width axis is perpendicular to it
    length_dir = np.stack([np.cos(yaw), -np.sin(yaw)], axis=1)
    width_dir = np.stack([np.sin(yaw), np.cos(yaw)], axis=1)
    half_l = (size[:, 0] / 2)[:, None] * length_dir
    half_w = (size[:, 1] / 2)[:, None] * width_dir
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)  # convex order
    return centre[:, None, :] + signs[None, :, 0:1] * half_l[:, None, :] + signs[None, :, 1:2] * half_w[:, None, :]


def _validate(centre: np.ndarray, size: np.ndarray, yaw: np.ndarray, values: np.ndarray) -> None:
    k = len(centre)
    if centre.shape != (k, 2) or size.shape != (k, 2) or yaw.shape != (k,) or values.shape != (k,):
        raise BevappsError(
            f"boxes need centre_xz_m (K, 2), size_lw_m (K, 2), yaw_rad (K,), values (K,); got "
            f"{centre.shape}, {size.shape}, {yaw.shape}, {values.shape}"
        )
    for name, a in (("centre_xz_m", centre), ("size_lw_m", size), ("yaw_rad", yaw), ("values", values)):
        if not np.isfinite(a).all():
            raise BevappsError(f"{name} contains non-finite values")
    for name, a in (("centre_xz_m", centre), ("size_lw_m", size)):
        if a.size and np.abs(a).max() > MAX_METRES:  # the cell arithmetic would overflow int64
            raise BevappsError(f"{name} must lie within {MAX_METRES:g} m, got {float(np.abs(a).max()):g}")
    if (size < 0).any():
        raise BevappsError(f"size_lw_m must be non-negative, got {size[(size < 0).any(axis=1)][0]}")
    if ((values < 0) | (values > 1)).any():
        raise BevappsError("values (occupancy per box) must lie in [0, 1]")


def rasterise_boxes(
    centre_xz_m: np.ndarray,
    size_lw_m: np.ndarray,
    yaw_rad: np.ndarray,
    grid: BevGrid,
    values: np.ndarray | None = None,
    mode: str = "subcell",
) -> Raster:
    """Rasterise K ground-plane boxes onto ``grid``.

    Where boxes overlap the occupancy is the largest value and the label the box nearest to the
    camera. Boxes partly or wholly off the grid are clipped. ``"subcell"`` fills the cells whose
    centre lies inside a footprint; ``"monolayout_compat"`` repeats the official
    ``generate_supervision.py`` arithmetic.

    Args:
        centre_xz_m: (K, 2) box centres ``(x, z)``, metres.
        size_lw_m: (K, 2) length and width, metres, non-negative.
        yaw_rad: (K,) KITTI ``rotation_y``, radians.
        grid: the BEV grid to draw on.
        values: (K,) occupancy value of each box in [0, 1] (None: 1 for every box).
        mode: one of :data:`RASTER_MODES`.

    Returns:
        A :class:`Raster`: (N, N) float32 occupancy and (N, N) int32 label image
        (0 = none, k+1 = box k).

    Raises:
        BevappsError: for an unknown ``mode``, mismatched shapes, non-finite values, coordinates
            or sizes beyond :data:`~layout.grid.MAX_METRES`, negative sizes, or values outside [0, 1].
    """
    if mode not in RASTER_MODES:
        raise BevappsError(f"unknown rasterisation mode {mode!r}; valid modes: {', '.join(RASTER_MODES)}")
    centre = np.asarray(centre_xz_m, dtype=np.float64).reshape(-1, 2)
    size = np.asarray(size_lw_m, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
    vals = np.ones(len(centre)) if values is None else np.asarray(values, dtype=np.float64).reshape(-1)
    _validate(centre, size, yaw, vals)

    n = grid.size
    occupancy = np.zeros(grid.shape, np.float32)
    labels = np.zeros(grid.shape, np.int32)
    if len(centre) == 0:
        return Raster(occupancy, labels)

    # boxes nearer to the camera own shared cells
    priority = np.empty(len(centre), np.int64)
    priority[np.argsort(-np.hypot(centre[:, 0], centre[:, 1]), kind="stable")] = np.arange(len(centre))
    if mode == "subcell":
        cell, box = _cells_inside(centre, size, yaw, grid)
    else:
        cell, box = _cells_inside_monolayout_compat(centre, size, yaw, grid)
    flat_labels = labels.reshape(-1)
    flat_occ = occupancy.reshape(-1)
    if len(cell):
        np.maximum.at(flat_occ, cell, vals[box].astype(np.float32))
        best = np.full(n * n, -1, np.int64)
        np.maximum.at(best, cell, priority[box])
        owner_of_priority = np.argsort(priority)
        hit = best >= 0
        flat_labels[hit] = owner_of_priority[best[hit]] + 1
    return Raster(occupancy, labels)


def _cells_inside(centre, size, yaw, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the cells whose centre lies inside each footprint, and their box index.

    Exact half-plane tests on each box's bounding window of cells, vectorised over boxes.
    """
    n, res = grid.size, grid.res_m
    corners_rc = grid.metres_to_continuous(box_corners_xz_m(centre, size, yaw))  # (K, 4, 2)
    lo = np.clip(np.floor(corners_rc.min(axis=1) - 0.5).astype(np.int64), 0, n)  # (K, 2)
    hi = np.clip(np.ceil(corners_rc.max(axis=1) + 0.5).astype(np.int64), 0, n)
    extent = hi - lo
    keep = (extent > 0).all(axis=1)
    if not keep.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    idx = np.flatnonzero(keep)
    wr, wc = extent[idx].max(axis=0)
    r = lo[idx, 0, None, None] + np.arange(wr)[None, :, None]  # (K, wr, 1)
    c = lo[idx, 1, None, None] + np.arange(wc)[None, None, :]  # (K, 1, wc)
    # cell centres relative to the box centre, metres
    dx = (c + 0.5) * res - grid.range_m / 2 - centre[idx, 0, None, None]
    dz = grid.range_m - (r + 0.5) * res - centre[idx, 1, None, None]
    cos, sin = np.cos(yaw[idx])[:, None, None], np.sin(yaw[idx])[:, None, None]
    along = dx * cos - dz * sin  # along the length axis (cos, −sin)
    across = dx * sin + dz * cos  # along the width axis (sin, cos)
    inside = (np.abs(along) <= size[idx, 0, None, None] / 2) & (np.abs(across) <= size[idx, 1, None, None] / 2)
    inside &= (r < hi[idx, 0, None, None]) & (c < hi[idx, 1, None, None])
    k, i, j = np.nonzero(inside)
    rows = lo[idx[k], 0] + i
    cols = lo[idx[k], 1] + j
    return rows * n + cols, idx[k]


def _cells_inside_monolayout_compat(centre, size, yaw, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """The official ``generate_supervision.py`` arithmetic (vehicle layouts from labels).

    Centre column ``int(x / res + W / (2 res))``, centre row ``N − int(z / res)``, length and
    width ``int(l / res)``, ``int(w / res)`` cells, corners rotated by ``rotation_y`` about
    the truncated centre and filled by Pillow's polygon fill.
    """
    n, res = grid.size, grid.res_m
    cells, boxes = [], []
    for k in range(len(centre)):
        cx = int(centre[k, 0] / res + grid.range_m / (2 * res))
        cz = int(centre[k, 1] / res)
        length, width = int(size[k, 0] / res), int(size[k, 1] / res)
        theta = -yaw[k]
        half = np.array([[-length, -width], [length, -width], [length, width], [-length, width]], float) / 2
        rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        poly = half @ rot + np.array([cx, n - cz], float)
        mask = Image.new("1", (n, n), 0)
        ImageDraw.Draw(mask).polygon([tuple(p) for p in poly], fill=1)
        flat = np.flatnonzero(np.asarray(mask).reshape(-1))
        cells.append(flat)
        boxes.append(np.full(len(flat), k, np.int64))
    return np.concatenate(cells), np.concatenate(boxes)
