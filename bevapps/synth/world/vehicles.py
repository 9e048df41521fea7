"""The vehicles of the synthetic world: KITTI types, their size distributions, and draws from the
ranges of a :class:`~bevapps.synth.config.WorldConfig`."""

from __future__ import annotations

import numpy as np

from bevapps.synth.config import WorldConfig

__all__ = ["TYPE_NAMES", "draw_size", "draw_type", "uniform"]

TYPE_NAMES = ("Car", "Van", "Truck")
# KITTI-like mean size (h, w, l) and standard deviation per type, metres
_TYPE_SIZE_HWL_M = np.array([[1.53, 1.63, 3.88], [2.15, 1.90, 5.05], [3.20, 2.55, 9.5]])
_TYPE_SIZE_SIGMA_M = np.array([[0.12, 0.09, 0.40], [0.20, 0.10, 0.50], [0.35, 0.15, 1.8]])


def uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    """A value drawn uniformly from the range ``r = (lo, hi)`` (``lo`` itself when the range is empty).

    Args:
        rng: the random generator (not drawn from when the range is empty).
        r: ``(lo, hi)``, in the units of the range.

    Returns:
        A float in ``[lo, hi)``, or ``lo`` when ``hi <= lo``.
    """
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def draw_type(rng: np.random.Generator, cfg: WorldConfig, parked: bool = False) -> int:
    """A type index into :data:`TYPE_NAMES`, by the config's shares (fewer trucks among parked cars).

    Args:
        rng: the random generator.
        cfg: gives ``car_share``, ``van_share`` and ``truck_share`` (normalised to sum to 1).
        parked: for a parked vehicle: the truck share is multiplied by 0.3.

    Returns:
        0 (Car), 1 (Van) or 2 (Truck).
    """
    p = np.array([cfg.car_share, cfg.van_share, cfg.truck_share * (0.3 if parked else 1.0)])
    return int(rng.choice(3, p=p / p.sum()))


def draw_size(rng: np.random.Generator, type_index: int) -> np.ndarray:
    """A size of a vehicle of ``type_index``: the type's mean plus Gaussian noise.

    Args:
        rng: the random generator.
        type_index: 0 (Car), 1 (Van) or 2 (Truck), into :data:`TYPE_NAMES`.

    Returns:
        (3,) float64 ``(h, w, l)``, metres, each clipped to 0.6–1.5 × the type's mean.
    """
    m, sd = _TYPE_SIZE_HWL_M[type_index], _TYPE_SIZE_SIGMA_M[type_index]
    return np.clip(m + sd * rng.standard_normal(3), 0.6 * m, 1.5 * m)
