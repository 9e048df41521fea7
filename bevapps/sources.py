"""Vehicle occupancy from KITTI objects: ground-truth boxes or 3D detections on the BEV grid."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from bevapps.kitti import KITTI_TYPES, KittiObjects, normalise_sequence
from bevapps.sequence_source import SequenceSource
from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges
from layout.grid import BevGrid
from layout.raster import RASTER_MODES, rasterise_boxes

__all__ = ["RasterConfig", "SequenceRaster", "rasterise_frame", "rasterise_sequence", "score_to_occupancy"]


@dataclass(frozen=True)
class RasterConfig:
    """How objects become occupancy.

    classes: object types rasterised (the official MonoLayout ground truth uses Car, Van,
    Truck). min_score: detections below it are dropped (ground truth has no score).
    mode: ``"subcell"`` or ``"monolayout_compat"`` (see :mod:`layout.raster`).
    score_centre, score_scale: a detection's raw score s becomes the occupancy
    ``0.5 + 0.5 · sigmoid((s − score_centre) / score_scale)`` — monotone, always above the
    0.5 occupied threshold, so the tracker can recover a confidence from the occupancy.
    The default centre is AB3DMOT's score threshold for PointRCNN cars, 3.24.
    """

    classes: tuple[str, ...] = ("Car", "Van", "Truck")
    min_score: float = -math.inf
    mode: str = "subcell"
    score_centre: float = 3.24
    score_scale: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in RASTER_MODES:
            raise BevappsError(f"unknown rasterisation mode {self.mode!r}; valid modes: {', '.join(RASTER_MODES)}")
        if not self.classes:
            raise BevappsError("classes must name at least one object type")
        valid = [t for t in KITTI_TYPES if t != "DontCare"]  # DontCare boxes have no 3D extent
        unknown = [c for c in self.classes if c not in valid]
        if unknown:
            hint = [t for t in valid if t.lower() == str(unknown[0]).lower()]
            raise BevappsError(f"unknown class {unknown[0]!r}" + (f" (did you mean {hint[0]!r}? names are "
                               "case-sensitive)" if hint else "") + f"; KITTI's classes are {', '.join(valid)}")
        if isinstance(self.min_score, bool) or not isinstance(self.min_score, (int, float)) \
                or math.isnan(self.min_score) or self.min_score == math.inf:
            raise BevappsError(f"min_score must be a number or -inf (no threshold), got {self.min_score!r}")
        for name in ("score_centre", "score_scale"):
            if not math.isfinite(getattr(self, name)):
                raise BevappsError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not (self.score_scale > 0):
            raise BevappsError(f"score_scale must be positive, got {self.score_scale}")
        check_ranges("RasterConfig", self, {"score_centre": (-1000.0, 1000.0, "(detector score units)"),
                                            "score_scale": (1e-3, 1000.0, "(detector score units)")})


def score_to_occupancy(score: np.ndarray, config: RasterConfig) -> np.ndarray:
    """Raw detector score → occupancy in (0.5, 1]; NaN (no score, ground truth) → 1.

    ``0.5 + 0.5 · sigmoid((s − score_centre) / score_scale)``, kept strictly above 0.5.

    Args:
        score: (K,) raw detector scores (any real; NaN = no score).
        config: gives ``score_centre`` and ``score_scale``.

    Returns:
        (K,) float64 occupancy values in (0.5, 1].
    """
    s = np.asarray(score, dtype=np.float64)
    z = np.clip((s - config.score_centre) / config.score_scale, -50, 50)
    value = 0.5 + 0.5 / (1.0 + np.exp(-z))
    return np.where(np.isnan(s), 1.0, np.maximum(value, np.nextafter(0.5, 1.0)))


def select_objects(objects: KittiObjects, config: RasterConfig) -> KittiObjects:
    """Objects of the configured classes whose score (if any) reaches ``min_score``.

    Args:
        objects: a sequence's or frame's objects.
        config: gives ``classes`` and ``min_score``; objects without a score (NaN) always pass
            the score test.

    Returns:
        The kept objects, in their order.
    """
    keep = np.isin(objects.type, list(config.classes))
    keep &= np.isnan(objects.score) | (objects.score >= config.min_score)
    return objects[keep]


def rasterise_frame(objects: KittiObjects, grid: BevGrid, config: RasterConfig):
    """Occupancy of one frame's (already selected) objects; label k+1 = ``objects[k]``.

    Args:
        objects: the frame's objects (K of them), e.g. from :func:`select_objects`.
        grid: the BEV grid (N × N cells).
        config: gives the rasterisation ``mode`` and the score → occupancy mapping.

    Returns:
        A :class:`layout.raster.Raster`: ``occupancy`` (N, N) float32 in [0, 1] (each box
        filled with :func:`score_to_occupancy` of its score), ``label_image`` (N, N) int32.
    """
    return rasterise_boxes(
        objects.centre_xz_m,
        objects.size_lw_m,
        objects.rotation_y_rad,
        grid,
        values=score_to_occupancy(objects.score, config),
        mode=config.mode,
    )


@dataclass(frozen=True, eq=False)
class SequenceRaster:
    """Rasterised sequence.

    vehicle: (T, N, N) float32 occupancy; label_image: (T, N, N) int32, 0 = none and
    k+1 = ``objects[k]`` (indices into the whole sequence's selected objects).
    """

    sequence: str
    source: str
    grid: BevGrid
    vehicle: np.ndarray
    label_image: np.ndarray
    objects: KittiObjects

    @property
    def num_frames(self) -> int:
        return len(self.vehicle)


#: Largest (T, N, N) occupancy + label stack a sequence may take (float32 + int32 per cell): above
#: it the machine would swap or fail; a smaller grid or fewer frames fit.
MAX_RASTER_BYTES = 8 << 30


def check_raster_memory(num_frames: int, grid: BevGrid, what: str) -> None:
    """Refuse a (T, N, N) occupancy + label stack larger than :data:`MAX_RASTER_BYTES`.

    Args:
        num_frames: T, the frames to rasterise.
        grid: the BEV grid (N × N cells); 8 bytes per cell and frame (float32 + int32).
        what: what is rasterised, for the message (``"sequence 0003"``).

    Raises:
        BevappsError: the stack would need more than :data:`MAX_RASTER_BYTES` (8 GiB).
    """
    need = int(num_frames) * grid.size * grid.size * 8
    if need > MAX_RASTER_BYTES:
        raise BevappsError(f"{what}: {num_frames} frames of {grid.size}×{grid.size} cells need "
                           f"{need / (1 << 30):.1f} GiB of grids, more than the {MAX_RASTER_BYTES >> 30} GiB "
                           "allowed; use a smaller --grid-size or fewer frames")


def rasterise_sequence(
    dataset: SequenceSource,
    seq: str,
    source: str,
    grid: BevGrid | None = None,
    config: RasterConfig | None = None,
    progress: bool = False,
) -> SequenceRaster:
    """Rasterise every frame ``0 … T−1`` of a sequence (frames without objects are empty).

    Args:
        dataset: the dataset (a KITTI root, or any :class:`~bevapps.sequence_source.SequenceSource`); T is
            its ``num_frames``.
        seq: the sequence (``7``, ``"0007"`` …).
        source: ``"labels"`` or ``"detections"``.
        grid: the BEV grid; default ``BevGrid()``.
        config: which objects and how; default ``RasterConfig()``.
        progress: show a progress bar on stderr.

    Returns:
        The :class:`SequenceRaster`: ``vehicle`` (T, N, N) float32 occupancy, ``label_image``
        (T, N, N) int32 (k+1 = row k of its ``objects``, the selected objects sorted by frame).

    Raises:
        BevappsError: a bad ``seq`` or ``source``, objects past the last frame, or a stack over
            :data:`MAX_RASTER_BYTES`.
        InputFormatError: the sequence's files are missing or malformed.
    """
    grid = grid or BevGrid()
    config = config or RasterConfig()
    seq = normalise_sequence(seq)
    num_frames = dataset.num_frames(seq)
    objects = select_objects(dataset.objects(seq, source), config)
    late = objects.frame >= num_frames  # the readers refuse these with the line; objects from elsewhere
    if late.any():
        raise BevappsError(
            f"sequence {seq}: {int(late.sum())} {source} lie beyond the last frame {num_frames - 1} "
            f"(first at frame {int(objects.frame[late].min())})"
        )
    check_raster_memory(num_frames, grid, f"sequence {seq}")
    order = np.argsort(objects.frame, kind="stable")
    objects = objects[order]
    bounds = np.searchsorted(objects.frame, np.arange(num_frames + 1))
    vehicle = np.zeros((num_frames, *grid.shape), np.float32)
    labels = np.zeros((num_frames, *grid.shape), np.int32)
    frames = range(num_frames)
    if progress:
        frames = tqdm(frames, desc=f"rasterise {seq} ({source})", unit="frame", leave=False, disable=None)
    for t in frames:
        lo, hi = bounds[t], bounds[t + 1]
        if lo == hi:
            continue
        r = rasterise_frame(objects[lo:hi], grid, config)
        vehicle[t] = r.occupancy
        labels[t] = np.where(r.label_image > 0, r.label_image + lo, 0)
    return SequenceRaster(seq, source, grid, vehicle, labels, objects)
