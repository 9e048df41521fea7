"""A seeded layout-noise model: oracle vehicle occupancy degraded the way a network's is.

MonoLayout's published vehicle mIoU on KITTI is 26–32 %; the tracker is meant to work on
such layouts, not only on rasterised ground truth. :func:`degrade_occupancy` applies, per
frame and in this order:

1. missed frames: with probability ``missed_frame_rate`` the frame is empty;
2. missed vehicles: each instance vanishes with probability ``missed_vehicle_rate``;
3. position jitter: each instance moves by a Gaussian offset of ``shift_sigma_m`` per axis;
4. false blobs: Poisson(``false_blobs_per_frame``) vehicle-sized rectangles at random
   places and headings;
5. shape jitter and blur: a smooth random field (Gaussian-filtered white noise of standard
   deviation ``shape_noise``, correlation length ``shape_corr_m``) is added and the result
   is blurred with a Gaussian of ``blur_sigma_m``, then clipped to [0, 1].

Everything is drawn from one ``numpy.random.Generator`` seeded by the caller, so a level
and a seed give the same layouts on every machine. :data:`NOISE_LEVELS` holds the levels
calibrated on the shared KITTI sequences (0000–0010) to vehicle IoU ≈ 0.5 and ≈ 0.3.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges
from layout.grid import BevGrid
from layout.raster import rasterise_boxes

__all__ = ["NOISE_LEVELS", "NoiseConfig", "degrade_occupancy", "noise_level", "vehicle_iou"]


@dataclass(frozen=True)
class NoiseConfig:
    """One level of the layout-noise model (the steps in the module docstring).

    Args:
        missed_frame_rate: probability in [0, 1] that a frame comes out empty.
        missed_vehicle_rate: probability in [0, 1] that each vehicle instance vanishes.
        shift_sigma_m: standard deviation of each instance's offset per axis, metres (rounded to cells).
        false_blobs_per_frame: mean of the Poisson number of false vehicle-sized blobs per frame.
        shape_noise: standard deviation of the smooth random field added on and around vehicles.
        shape_corr_m: correlation length (Gaussian sigma) of that field, metres, > 0.
        blur_sigma_m: sigma of the final Gaussian blur, metres (0: none).
        vehicle_length_m: length of a false blob before its random 0.6–1.1 scale, metres, > 0.
        vehicle_width_m: width of a false blob before that scale, metres, > 0.

    Raises:
        BevappsError: if a rate is outside [0, 1], a sigma, rate or noise amount is negative, or a
            length is not positive.
    """
    missed_frame_rate: float = 0.0
    missed_vehicle_rate: float = 0.0
    shift_sigma_m: float = 0.0
    false_blobs_per_frame: float = 0.0
    shape_noise: float = 0.0
    shape_corr_m: float = 1.0
    blur_sigma_m: float = 0.0
    vehicle_length_m: float = 4.2
    vehicle_width_m: float = 1.8

    def __post_init__(self) -> None:
        for name in ("missed_frame_rate", "missed_vehicle_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise BevappsError(f"NoiseConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("shift_sigma_m", "false_blobs_per_frame", "shape_noise", "blur_sigma_m"):
            if not getattr(self, name) >= 0.0:
                raise BevappsError(f"NoiseConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("shape_corr_m", "vehicle_length_m", "vehicle_width_m"):
            if not getattr(self, name) > 0.0:
                raise BevappsError(f"NoiseConfig.{name} must be positive, got {getattr(self, name)}")
        check_ranges("NoiseConfig", self, {
            "shift_sigma_m": (0.0, 40.0, "m"), "false_blobs_per_frame": (0.0, 1000.0, "blobs"),
            "shape_noise": (0.0, 100.0, "(occupancy units)"), "shape_corr_m": (0.01, 100.0, "m"),
            "blur_sigma_m": (0.0, 40.0, "m"), "vehicle_length_m": (0.5, 30.0, "m"), "vehicle_width_m": (0.3, 10.0, "m")})


#: Calibrated levels (see the module docstring); ``"none"`` leaves layouts untouched.
NOISE_LEVELS: dict[str, NoiseConfig] = {
    "none": NoiseConfig(),
    "iou50": NoiseConfig(  # vehicle IoU 0.511 on shared 0000–0010, seed 0
        missed_frame_rate=0.05,
        missed_vehicle_rate=0.08,
        shift_sigma_m=0.4,
        false_blobs_per_frame=0.3,
        shape_noise=0.2,
        shape_corr_m=0.8,
        blur_sigma_m=0.4,
    ),
    "iou30": NoiseConfig(  # vehicle IoU 0.311 on shared 0000–0010, seed 0
        missed_frame_rate=0.08,
        missed_vehicle_rate=0.15,
        shift_sigma_m=0.7,
        false_blobs_per_frame=0.5,
        shape_noise=0.3,
        shape_corr_m=0.8,
        blur_sigma_m=0.5,
    ),
}


def noise_level(name: str) -> NoiseConfig:
    """The calibrated :class:`NoiseConfig` named ``name``.

    Args:
        name: a key of :data:`NOISE_LEVELS` (``"none"``, ``"iou50"``, ``"iou30"``).

    Returns:
        The level's :class:`NoiseConfig`.

    Raises:
        BevappsError: if ``name`` is not a known level, listing the valid ones.
    """
    try:
        return NOISE_LEVELS[name]
    except KeyError:
        raise BevappsError(f"unknown noise level {name!r}; valid: {', '.join(NOISE_LEVELS)}") from None


def degrade_occupancy(
    vehicle: np.ndarray,
    label_image: np.ndarray,
    grid: BevGrid,
    config: NoiseConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Degraded copy of an occupancy sequence given its instance labels (steps in the module docstring).

    Args:
        vehicle: (T, N, N) float32 vehicle occupancy probabilities in [0, 1], N = ``grid.size``.
        label_image: (T, N, N) int32 instance labels of ``vehicle``'s cells (0: none, k ≥ 1:
            one vehicle instance), as :func:`layout.raster.rasterise_boxes` writes them.
        grid: the BEV grid of the occupancy (its ``res_m`` turns the metre settings into cells).
        config: the noise to apply.
        rng: the generator every random draw comes from (seeded by the caller).

    Returns:
        (T, N, N) float32 degraded occupancy in [0, 1], a new array.

    Raises:
        BevappsError: if ``vehicle`` is not (T, N, N) float32 for ``grid``, or ``label_image``
            has another shape.
    """
    vehicle = np.asarray(vehicle)
    if vehicle.ndim != 3 or vehicle.shape[1:] != grid.shape or vehicle.dtype != np.float32:
        raise BevappsError(f"vehicle must be (T, {grid.size}, {grid.size}) float32, got {vehicle.shape} {vehicle.dtype}")
    if label_image.shape != vehicle.shape:
        raise BevappsError(f"label_image must have the shape of vehicle {vehicle.shape}, got {label_image.shape}")
    n, res = grid.size, grid.res_m
    out = np.zeros_like(vehicle)
    corr_px = config.shape_corr_m / res
    blur_px = config.blur_sigma_m / res
    for t in range(len(vehicle)):
        if rng.random() < config.missed_frame_rate:
            continue
        occ, lab = vehicle[t], label_image[t]
        rows, cols = np.nonzero(lab)
        frame = np.zeros(grid.shape, np.float32)
        if len(rows):
            num = int(lab.max())
            keep = rng.random(num + 1) >= config.missed_vehicle_rate
            shift = np.rint(rng.normal(0.0, config.shift_sigma_m / res, (num + 1, 2))).astype(np.int64)
            k = lab[rows, cols]
            r2, c2 = rows + shift[k, 0], cols + shift[k, 1]
            ok = keep[k] & (r2 >= 0) & (r2 < n) & (c2 >= 0) & (c2 < n)
            np.maximum.at(frame, (r2[ok], c2[ok]), occ[rows[ok], cols[ok]])
        num_false = rng.poisson(config.false_blobs_per_frame)
        if num_false:
            half = grid.range_m / 2
            centre = np.stack([rng.uniform(-half, half, num_false), rng.uniform(0.0, grid.range_m, num_false)], axis=1)
            size = np.tile([config.vehicle_length_m, config.vehicle_width_m], (num_false, 1))
            size *= rng.uniform(0.6, 1.1, (num_false, 1))
            fake = rasterise_boxes(centre, size, rng.uniform(-np.pi, np.pi, num_false), grid,
                                   values=rng.uniform(0.55, 1.0, num_false))
            frame = np.maximum(frame, fake.occupancy)
        if config.shape_noise > 0:
            field = rng.normal(0.0, 1.0, grid.shape).astype(np.float32)
            field = cv2.GaussianBlur(field, (0, 0), corr_px)
            field *= config.shape_noise / max(float(field.std()), 1e-6)
            frame = frame + field * (frame > 0.05)  # noise on and around vehicles, not everywhere
        if blur_px > 0:
            frame = cv2.GaussianBlur(frame, (0, 0), blur_px)
        out[t] = np.clip(frame, 0.0, 1.0)
    return out


def vehicle_iou(pred: np.ndarray, truth: np.ndarray, threshold: float = 0.5) -> tuple[float, float]:
    """Vehicle IoU of occupancy sequences, pooled and per frame.

    Args:
        pred: (T, N, N) predicted occupancy probabilities.
        truth: (T, N, N) true occupancy probabilities.
        threshold: a cell is occupied where its value is above this.

    Returns:
        ``(pooled, per_frame)``: the dataset-level Σ∩ / Σ∪, and the mean of per-frame IoUs over
        the frames where either grid is non-empty; each 1.0 where nothing is occupied at all.
    """
    p, g = pred > threshold, truth > threshold
    inter = np.logical_and(p, g).sum(axis=(1, 2)).astype(np.float64)
    union = np.logical_or(p, g).sum(axis=(1, 2)).astype(np.float64)
    total = float(inter.sum() / union.sum()) if union.sum() else 1.0
    used = union > 0
    per_frame = float((inter[used] / union[used]).mean()) if used.any() else 1.0
    return total, per_frame
