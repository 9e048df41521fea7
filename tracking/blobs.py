"""Vehicle occupancy → vehicle instances: OpenCV connected components ("blobs").

The "traditional OpenCV blob detector" of MonoLayout's tracking application, plus an
optional split of blobs that merge several touching vehicles (the paper's failure case).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges
from layout.grid import BevGrid
from layout.types import check_occupancy
from tracking.classes import CLASS_METHODS, FootprintClasses, classify_footprints, truck_shaped
from tracking.types import Detections

__all__ = ["FOOTPRINT_METHODS", "SPLIT_METHODS", "BlobConfig", "extract_blobs"]

_any = np.logical_or.reduce
_FEW_BLOBS = 16  # up to this many blobs, per-blob arithmetic in plain floats beats array calls

SPLIT_METHODS = ("none", "size-prior")
#: The physical range of each numeric setting (bevcore.ranges): areas up to a square kilometre (a
#: grid's whole extent), a vehicle size prior between a bicycle's and a road train's.
BLOB_RANGES = {"min_area_m2": (0.0, 1e6, "m²"), "max_area_m2": (0.0, 1e6, "m²"),
               "vehicle_length_m": (0.5, 50.0, "m"), "vehicle_width_m": (0.3, 10.0, "m"),
               "split_min_area_m2": (0.0, 1e6, "m²")}
SCORE_METHODS = ("mean", "peak")
FOOTPRINT_METHODS = ("min-area-rect", "moments")


@dataclass(frozen=True)
class BlobConfig:
    """Blob extraction settings.

    threshold: a cell is occupied when its value is above it (MonoLayout's argmax = 0.5).
    min_area_m2 / max_area_m2: blobs outside this area range are dropped.
    connectivity: 4 or 8 neighbours.
    split: ``"none"`` or ``"size-prior"``: a blob much longer or wider than one vehicle
    (``vehicle_length_m`` × ``vehicle_width_m``) is cut along its axes into
    ``round(length / vehicle_length_m)`` × ``round(width / vehicle_width_m)`` pieces;
    considered only for blobs above ``split_min_area_m2``. A truck-shaped blob
    (:func:`tracking.classes.truck_shaped`), or one as wide as a truck that the grid's
    border cuts, is one vehicle and never cut.
    vehicle_class: ``"none"`` (every blob a ``Car``, the paper) or ``"footprint"`` (``Car``,
    ``Van`` or ``Truck`` by the blob's length and width, :mod:`tracking.classes`, with the
    thresholds of ``class_thresholds``; these also say what is truck-shaped for the split).
    score: ``"mean"`` (the paper: mean occupancy over the blob) or ``"peak"`` (its highest
    occupancy; the same for rasterised detections, but robust to the soft edges of a
    network's or a blurred layout's blobs).
    edge_completion: a blob touching the grid's border is a vehicle cut by it; its extent
    across that border is grown to the prior vehicle size (length when the blob is narrow
    in the other direction, else width) and its centre moved outward accordingly. What it
    did is kept in ``Detections.edge_shift_m`` / ``edge_extent_m``, so that offline results
    can redo it with the track's own size (:func:`tracking.history.refine_edge_centres`).
    footprint: how length, width and yaw are measured: ``"min-area-rect"`` (OpenCV's
    minimum-area rectangle around the cells, one call per blob) or ``"moments"`` (the
    rectangle with the blob's second moments: heading = principal axis, side =
    ``sqrt(12 variance + 1)`` cells, exact for a rectangle of cells; all blobs at once from
    the same segment sums as the centroid).
    """

    threshold: float = 0.5
    min_area_m2: float = 0.5
    max_area_m2: float = 200.0
    connectivity: int = 4
    split: str = "none"
    vehicle_length_m: float = 4.2
    vehicle_width_m: float = 1.8
    split_min_area_m2: float = 11.0
    edge_completion: bool = False
    score: str = "mean"
    vehicle_class: str = "none"
    class_thresholds: FootprintClasses = FootprintClasses()
    footprint: str = "min-area-rect"

    def __post_init__(self) -> None:
        if self.footprint not in FOOTPRINT_METHODS:
            raise BevappsError(f"unknown footprint {self.footprint!r}; valid: {', '.join(FOOTPRINT_METHODS)}")
        if self.vehicle_class not in CLASS_METHODS:
            raise BevappsError(f"unknown vehicle_class {self.vehicle_class!r}; valid: {', '.join(CLASS_METHODS)}")
        if self.score not in SCORE_METHODS:
            raise BevappsError(f"unknown blob score {self.score!r}; valid: {', '.join(SCORE_METHODS)}")
        if not 0.0 <= self.threshold < 1.0:
            raise BevappsError(f"threshold must be in [0, 1), got {self.threshold}")
        if self.connectivity not in (4, 8):
            raise BevappsError(f"connectivity must be 4 or 8, got {self.connectivity}")
        if self.split not in SPLIT_METHODS:
            raise BevappsError(f"unknown split method {self.split!r}; valid: {', '.join(SPLIT_METHODS)}")
        if not 0 <= self.min_area_m2 <= self.max_area_m2:
            raise BevappsError(f"need 0 <= min_area_m2 <= max_area_m2, got {self.min_area_m2}, {self.max_area_m2}")
        if self.vehicle_length_m <= 0 or self.vehicle_width_m <= 0:
            raise BevappsError("vehicle_length_m and vehicle_width_m must be positive")
        check_ranges("BlobConfig", self, BLOB_RANGES)


def extract_blobs(occupancy: np.ndarray, grid: BevGrid, config: BlobConfig | None = None, frame: int = 0) -> Detections:
    """Vehicle instances of one occupancy grid. Centre = centroid of the blob's cells; length,
    width and yaw from ``cv2.minAreaRect`` around the cells' centres grown by one cell, or from
    the blob's second moments (``footprint``); score = mean (or peak) occupancy; class from the
    footprint. Per-blob statistics are segment reductions over the cells sorted by blob.

    Args:
        occupancy: (N, N) float32 vehicle occupancy in [0, 1] on ``grid``.
        grid: the BEV grid (N = ``grid.size``).
        config: blob settings (default ``BlobConfig()``, the paper's).
        frame: the frame index, stored in the result.

    Returns:
        :class:`Detections` (K instances, no track ids): ``centre_xz_m`` (K, 2) m,
        ``size_lw_m`` (K, 2) m, ``yaw_rad`` (K,), ``score`` (K,), ``area_m2`` (K,) m²,
        ``class_id`` (K,), ``label_image`` (N, N) int32.

    Raises:
        BevappsError: an occupancy of another shape or dtype, or values outside [0, 1].
    """
    config = config or BlobConfig()
    check_occupancy("occupancy", occupancy, grid)
    mask = np.greater(occupancy, config.threshold).view(np.uint8)
    count, labels = cv2.connectedComponents(mask, connectivity=config.connectivity, ltype=cv2.CV_32S)
    if count <= 1:
        return Detections.empty(grid, frame)
    rows, cols, lab, starts, cells = _cells_by_blob(mask, labels, count)
    if config.footprint == "moments":
        occ = occupancy[rows, cols]
        sums = _moment_sums(occ, rows, cols, starts)
        size, yaw = _moment_footprints(sums, cells, grid)
        if config.split != "none":
            cut = _split_merged(rows, cols, lab, starts, cells, grid, config, size)
            if cut is not None:
                labels, rows, cols, lab, starts, cells = cut
                occ = occupancy[rows, cols]
                sums = _moment_sums(occ, rows, cols, starts)
                size, yaw = _moment_footprints(sums, cells, grid)
    else:
        if config.split != "none":
            cut = _split_merged(rows, cols, lab, starts, cells, grid, config)
            if cut is not None:
                labels, rows, cols, lab, starts, cells = cut
        occ = occupancy[rows, cols]
        # one segment reduction for the three per-blob sums: occupancy, row, column
        sums = np.add.reduceat(np.stack([occ, rows, cols], axis=1).astype(np.float64), starts)
    area = cells * grid.cell_area_m2
    keep = (area >= config.min_area_m2) & (area <= config.max_area_m2)
    if not keep.any():
        return Detections.empty(grid, frame)
    if config.footprint != "moments":
        size, yaw = _footprints(rows, cols, starts, grid)
    score = sums[:, 0] / cells if config.score == "mean" else np.maximum.reduceat(occ, starts)
    centre = grid.cells_to_metres(sums[:, 1:3] / cells[:, None])
    edge = None  # what edge completion did, where some blob touches the border
    step = max(grid.size - 1, 1)  # the first and the last row (column)
    if config.edge_completion and (np.count_nonzero(mask[::step]) or np.count_nonzero(mask[:, ::step])):
        edge = np.zeros((2, len(centre), 2))  # the centre's shift and the visible extent, along x and z
        centre = _complete_at_edges(centre, rows, cols, starts, grid, config, edge)

    kept = np.flatnonzero(keep)
    label_image, cell_order = _kept_cells(keep, kept, labels, rows, cols, lab, starts, cells)
    size = size[kept]
    dets = Detections(
        centre_xz_m=centre[kept],
        size_lw_m=size,
        yaw_rad=yaw[kept],
        score=score[kept].astype(np.float64),
        area_m2=area[kept].astype(np.float64),
        label_image=label_image,
        grid=grid,
        frame=frame,
        class_id=classify_footprints(size, config.class_thresholds) if config.vehicle_class == "footprint" else None,
        edge_shift_m=None if edge is None else edge[0, kept],
        edge_extent_m=None if edge is None else edge[1, kept],
    )
    dets.prime_instance_cells(*cell_order)
    return dets


def _kept_cells(keep, kept, labels, rows, cols, lab, starts, cells):
    """The label image of the kept blobs (renumbered 1..K where some were dropped) and their
    cells in instance order ``(cells (P, 2), starts (K,), counts (K,))``."""
    if len(kept) == len(keep):
        return labels, (np.stack([rows, cols], axis=1), starts, cells)
    lut = np.zeros(len(keep) + 1, np.int32)
    lut[kept + 1] = np.arange(1, len(kept) + 1, dtype=np.int32)
    sel = keep[lab - 1]  # each blob's cells stay in order
    counts = cells[kept]
    kept_starts = np.zeros(len(kept), np.int64)
    np.cumsum(counts[:-1], out=kept_starts[1:])
    return lut[labels], (np.stack([rows[sel], cols[sel]], axis=1), kept_starts, counts)


def _cells_by_blob(mask: np.ndarray, labels: np.ndarray, count: int):
    """The occupied cells sorted by blob: rows, cols, labels (1…count−1) and each blob's start."""
    pts = cv2.findNonZero(mask).reshape(-1, 2)  # (x = col, y = row), raster order
    cols, rows = pts[:, 0].astype(np.int64), pts[:, 1].astype(np.int64)
    lab = labels[rows, cols]
    order = np.argsort(lab, kind="stable")
    rows, cols, lab = rows[order], cols[order], lab[order]
    cells = np.bincount(lab, minlength=count)[1:]
    starts = np.zeros(len(cells), np.int64)
    np.cumsum(cells[:-1], out=starts[1:])
    return rows, cols, lab, starts, cells


def _footprints(rows, cols, starts, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """Length, width (m) and yaw (KITTI rotation_y, in [−π/2, π/2)) of each blob's rectangle."""
    pts = np.stack([cols, rows], axis=1).astype(np.float32)  # OpenCV points are (x=col, y=row)
    bounds = starts.tolist() + [len(pts)]
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        # ((cx, cy), (w, h), angle°): the side of length w runs along (cos angle, sin angle)
        _, (w, h), angle = cv2.minAreaRect(pts[a:b])
        # the long side's direction (d col, d row); x grows with columns, z shrinks with rows,
        # so rotation_y = atan2(−dz, dx) = atan2(d row, d col) = that side's angle
        out.append((w, h, angle) if w >= h else (h, w, angle + 90.0))
    lwa = np.array(out, np.float64)
    yaw = (np.radians(lwa[:, 2]) + np.pi / 2) % np.pi - np.pi / 2
    return (lwa[:, :2] + 1.0) * grid.res_m, yaw  # + 1: cell centres → cell edges


def _moment_sums(occ: np.ndarray, rows: np.ndarray, cols: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(K, 6) per-blob sums of occupancy, r, c, r², c² and r·c: one segment reduction."""
    values = np.empty((6, len(rows)))
    values[0] = occ
    values[1] = rows
    values[2] = cols
    np.multiply(values[1], values[1], out=values[3])
    np.multiply(values[2], values[2], out=values[4])
    np.multiply(values[1], values[2], out=values[5])
    return np.add.reduceat(values, starts, axis=1).T


def _moment_footprints(sums: np.ndarray, cells: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """Length, width (m) and yaw (KITTI rotation_y, in (−π/2, π/2]) of the rectangle with
    each blob's second moments. sums: (K, 6) per-blob sums of (occupancy, r, c, r², c², rc).

    A frame's few blobs are done in plain floats (the same operations, in the same order, as
    the array version below, which takes over above :data:`_FEW_BLOBS` blobs: a dozen array
    operations cost more than the loop for a handful of blobs; libm's ``atan2`` and
    ``hypot`` may differ from numpy's in the last bit)."""
    if len(cells) > _FEW_BLOBS:
        return _moment_footprints_arrays(sums, cells, grid)
    res, size, yaw = grid.res_m, [], []
    for (_, sr, sc, srr, scc, src), n in zip(sums.tolist(), cells.tolist()):
        mr, mc = sr / n, sc / n
        vrr = srr / n - mr * mr
        vcc = scc / n - mc * mc
        two_vrc = 2.0 * (src / n - mr * mc)
        diff = vcc - vrr
        half_gap = 0.5 * math.hypot(diff, two_vrc)
        mean = 0.5 * (vrr + vcc)
        length = (mean + half_gap) * 12.0 + 1.0
        width = (mean - half_gap) * 12.0 + 1.0
        size.append((math.sqrt(length if length > 1.0 else 1.0) * res, math.sqrt(width if width > 1.0 else 1.0) * res))
        yaw.append(0.5 * math.atan2(two_vrc, diff))
    return np.array(size).reshape(-1, 2), np.array(yaw)


def _moment_footprints_arrays(sums: np.ndarray, cells: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_moment_footprints` on arrays, for many blobs."""
    m = sums[:, 1:] / cells[:, None]  # means of r, c, r², c², rc
    mr, mc = m[:, 0], m[:, 1]
    vrr = m[:, 2] - mr * mr
    vcc = m[:, 3] - mc * mc
    two_vrc = 2.0 * (m[:, 4] - mr * mc)
    diff = vcc - vrr
    # eigenvalues of the covariance: mean ± half_gap; a run of n cells has variance (n² − 1) / 12
    half_gap = 0.5 * np.hypot(diff, two_vrc)
    mean = 0.5 * (vrr + vcc)
    size = np.empty((len(mean), 2))
    np.add(mean, half_gap, out=size[:, 0])
    np.subtract(mean, half_gap, out=size[:, 1])
    size *= 12.0
    size += 1.0
    np.sqrt(np.maximum(size, 1.0, out=size), out=size)
    size *= grid.res_m
    # the major axis's direction (d col, d row); rotation_y = atan2(d row, d col) as in _footprints
    return size, 0.5 * np.arctan2(two_vrc, diff)


def _complete_at_edges(centre, rows, cols, starts, grid: BevGrid, config: BlobConfig,
                       edge: np.ndarray) -> np.ndarray:
    """Move the centres of blobs cut by the grid's border to where a whole vehicle's would be.

    edge: (2, K, 2), filled in: ``edge[0]`` the ``(dx, dz)`` shift of each centre, ``edge[1]``
    the visible extent along x and z of the blobs that one border cuts across that axis,
    signed towards the hidden part (see :func:`tracking.history.refine_edge_centres`, which
    redoes the completion with a track's own size); it stays 0 for the other blobs.
    Only the few blobs that touch the border are looked at, one by one, in plain floats
    (a frame has one or two; the arithmetic is the same IEEE operations as array ones).
    """
    last, res, half, range_m = grid.size - 1, grid.res_m, grid.range_m / 2, grid.range_m
    rc = np.stack([rows, cols], axis=1)
    lo, hi = np.minimum.reduceat(rc, starts), np.maximum.reduceat(rc, starts)  # (K, 2) row, col bounds
    cut = np.flatnonzero(_any(lo == 0, axis=1) | _any(hi == last, axis=1))
    if len(cut) == 0:
        return centre
    L, W = config.vehicle_length_m, config.vehicle_width_m
    centre = centre.copy()
    for k, (r_min, c_min), (r_max, c_max) in zip(cut.tolist(), lo[cut].tolist(), hi[cut].tolist()):
        top, bottom, left, right = r_min == 0, r_max == last, c_min == 0, c_max == last
        ez = (r_max - r_min + 1) * res  # extent along z (rows)
        ex = (c_max - c_min + 1) * res  # extent along x (columns)
        # extent a whole vehicle would have across a horizontal (top/bottom) or vertical (left/right) border
        need_z = L if ex <= 1.3 * W else W
        need_x = L if ez <= 1.3 * W else W
        far, near = top and not bottom, bottom and not top  # cut at one end only (the top row is far)
        towards_left, towards_right = left and not right, right and not left
        # the near end is seen, the centre lies half a vehicle beyond it; and so on
        x0, z0 = centre[k].tolist()
        z = x = None
        if ez < need_z:
            if near:
                z = (range_m - r_min * res) - need_z / 2
            elif far:
                z = (range_m - (r_max + 1) * res) + need_z / 2
        if ex < need_x:
            if towards_right:
                x = (c_min * res - half) + need_x / 2
            elif towards_left:
                x = ((c_max + 1) * res - half) - need_x / 2
        if x is not None:
            centre[k, 0], edge[0, k, 0] = x, x - x0
        if z is not None:
            centre[k, 1], edge[0, k, 1] = z, z - z0
        edge[1, k, 0] = ex if towards_right else -ex if towards_left else 0.0
        edge[1, k, 1] = ez if far else -ez if near else 0.0
    return centre


def _split_merged(rows, cols, lab, starts, cells, grid: BevGrid, config: BlobConfig,
                  size_lw_m: np.ndarray | None = None):
    """Cut over-sized blobs into a grid of vehicle-sized pieces along their principal axes.

    size_lw_m: (K, 2) footprints, when the caller has them: only the blobs that they say
    need cutting (more than one piece, not truck-shaped) are looked at one by one.
    Returns None when no blob is cut, else the new label image and the cells sorted by the
    new labels (the same tuple as :func:`_cells_by_blob` gives, after the label image)."""
    min_cells = config.split_min_area_m2 / grid.cell_area_m2
    if max(cells.tolist()) <= min_cells:  # (most frames: no blob to cut; one call instead of two)
        return None
    big = cells > min_cells
    if size_lw_m is not None:
        pieces = (np.maximum(1, np.rint(size_lw_m[:, 0] / config.vehicle_length_m))
                  * np.maximum(1, np.rint(size_lw_m[:, 1] / config.vehicle_width_m)))
        big &= (pieces > 1) & ~truck_shaped(size_lw_m, config.class_thresholds)
    big = np.flatnonzero(big)
    if len(big) == 0:
        return None
    res, last = grid.res_m, grid.size - 1
    thresholds = config.class_thresholds
    bounds = np.append(starts, len(rows))
    new_lab = None
    next_label = len(cells) + 1  # labels 1..len(cells) are in use
    for b in big.tolist():
        a, e = int(bounds[b]), int(bounds[b + 1])
        r, c = rows[a:e].astype(np.float64), cols[a:e].astype(np.float64)
        pr, pc = r - r.mean(), c - c.mean()
        # principal axis of the 2 × 2 covariance in closed form: angle of the major eigenvector
        theta = 0.5 * np.arctan2(2.0 * (pc * pr).sum(), (pc * pc).sum() - (pr * pr).sum())
        cos, sin = np.cos(theta), np.sin(theta)
        u = pc * cos + pr * sin
        v = -pc * sin + pr * cos
        u_min, v_min = u.min(), v.min()
        length = (u.max() - u_min + 1) * res
        width = (v.max() - v_min + 1) * res
        wide = thresholds.truck_min_width_m <= width <= thresholds.truck_max_width_m
        if wide and (length >= thresholds.truck_min_length_m or r.min() == 0 or r.max() == last
                     or c.min() == 0 or c.max() == last):
            continue  # one truck, or the part of one that the grid shows
        n_l = max(1, int(round(length / config.vehicle_length_m)))
        n_w = max(1, int(round(width / config.vehicle_width_m)))
        if n_l * n_w == 1:
            continue
        iu = np.minimum(((u - u_min) / (length / res) * n_l).astype(np.int64), n_l - 1)
        iv = np.minimum(((v - v_min) / (width / res) * n_w).astype(np.int64), n_w - 1)
        piece = iu * n_w + iv
        if new_lab is None:
            new_lab = lab.astype(np.int64)
        new_lab[a:e] = np.where(piece == 0, b + 1, next_label + piece - 1)
        next_label += n_l * n_w - 1
    if new_lab is None:
        return None
    _, new_lab = np.unique(new_lab, return_inverse=True)  # drop pieces that got no cell
    new_lab = new_lab.astype(np.int32) + 1
    order = np.argsort(new_lab, kind="stable")  # cells of each blob stay in raster order
    rows, cols, new_lab = rows[order], cols[order], new_lab[order]
    counts = np.bincount(new_lab)[1:]
    new_starts = np.zeros(len(counts), np.int64)
    np.cumsum(counts[:-1], out=new_starts[1:])
    labels = np.zeros(grid.shape, np.int32)
    labels[rows, cols] = new_lab
    return labels, rows, cols, new_lab, new_starts, counts
