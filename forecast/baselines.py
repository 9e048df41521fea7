"""Trajectory baselines on the same windows as the forecaster.

Both take the observed centres of each target, ``past_xz_m (B, T_obs, 2)`` metres (NaN
where a frame has no observation), and return ``(B, steps, 2)`` future centres at the same
frame rate, in the same camera frame as the inputs:

* :func:`constant_velocity` — the last observed displacement per frame, repeated
  (between the last two finite observations, divided by their frame gap).
* :func:`kalman_constant_velocity` — a constant-velocity Kalman filter (filterpy), state
  ``[x, vx, z, vz]``, white-noise acceleration of spectral density ``accel_noise`` and
  isotropic measurement noise ``measurement_noise_m``; filtered over the observations
  (NaN frames: predict only), then predicted forward.

A target with fewer than two finite observations is predicted to stand still at its last
observation; one with none gives NaN rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from layout.errors import BevappsError

__all__ = ["BASELINES", "KalmanBaselineConfig", "constant_velocity", "kalman_constant_velocity", "run_baseline"]


def _check_past(past_xz_m: np.ndarray, steps: int) -> np.ndarray:
    p = np.asarray(past_xz_m, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[-1] != 2 or p.shape[1] < 1:
        raise BevappsError(f"past_xz_m must have shape (B, T_obs, 2) or (T_obs, 2), got {np.shape(past_xz_m)}")
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise BevappsError(f"steps must be a positive integer, got {steps!r}")
    if np.isinf(p).any():
        raise BevappsError("past_xz_m contains infinite values (use NaN for missing observations)")
    return p


def constant_velocity(past_xz_m: np.ndarray, steps: int = 30) -> np.ndarray:
    """Last observed displacement, extrapolated: (B, T_obs, 2) → (B, steps, 2) metres.

    (T_obs, 2) in → (steps, 2) out. Vectorised over targets.
    """
    single = np.ndim(past_xz_m) == 2
    p = _check_past(past_xz_m, steps)
    b, t, _ = p.shape
    finite = np.isfinite(p).all(-1)  # (B, T)
    idx = np.where(finite, np.arange(t), -1)
    last = idx.max(1)  # (B,) last finite frame or -1
    idx_prev = np.where(idx < last[:, None], idx, -1)
    prev = idx_prev.max(1)
    rows = np.arange(b)
    p_last = p[rows, np.maximum(last, 0)]
    p_prev = p[rows, np.maximum(prev, 0)]
    gap = np.maximum(last - prev, 1)[:, None]
    v = np.where((prev >= 0)[:, None], (p_last - p_prev) / gap, 0.0)  # (B, 2) metres per frame
    ahead = (t - 1 - last)[:, None] + np.arange(1, steps + 1)[None]  # frames from the last observation
    out = p_last[:, None] + ahead[..., None] * v[:, None]
    out[last < 0] = np.nan
    return out[0] if single else out


@dataclass(frozen=True)
class KalmanBaselineConfig:
    """Noise of the constant-velocity Kalman baseline.

    accel_noise: variance of the white-noise acceleration (m²/s³, filterpy's ``var`` of
    ``Q_discrete_white_noise``); measurement_noise_m: std of a position measurement;
    initial_speed_std_mps: prior std of each velocity component.
    """

    accel_noise: float = 2.0
    measurement_noise_m: float = 0.3
    initial_speed_std_mps: float = 10.0
    frame_rate_hz: float = 10.0

    def __post_init__(self) -> None:
        for name in ("accel_noise", "measurement_noise_m", "initial_speed_std_mps", "frame_rate_hz"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise BevappsError(f"KalmanBaselineConfig.{name} must be a positive number, got {v!r}")


def _kalman_filter(config: KalmanBaselineConfig) -> KalmanFilter:
    dt = 1.0 / config.frame_rate_hz
    kf = KalmanFilter(dim_x=4, dim_z=2)  # state [x, vx, z, vz]
    f1 = np.array([[1.0, dt], [0.0, 1.0]])
    kf.F = np.kron(np.eye(2), f1)
    kf.H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=config.accel_noise, block_size=2)
    kf.R = np.eye(2) * config.measurement_noise_m**2
    return kf


def kalman_constant_velocity(
    past_xz_m: np.ndarray, steps: int = 30, config: KalmanBaselineConfig | None = None
) -> np.ndarray:
    """Constant-velocity Kalman filter: (B, T_obs, 2) → (B, steps, 2) metres ((T_obs, 2) → (steps, 2))."""
    config = config or KalmanBaselineConfig()
    single = np.ndim(past_xz_m) == 2
    p = _check_past(past_xz_m, steps)
    b, t, _ = p.shape
    out = np.full((b, steps, 2), np.nan)
    kf = _kalman_filter(config)
    p0 = np.diag([config.measurement_noise_m**2, config.initial_speed_std_mps**2] * 2)
    for i in range(b):
        finite = np.flatnonzero(np.isfinite(p[i]).all(-1))
        if len(finite) == 0:
            continue
        first = int(finite[0])
        kf.x = np.array([p[i, first, 0], 0.0, p[i, first, 1], 0.0])
        kf.P = p0.copy()
        for k in range(first + 1, t):
            kf.predict()
            if np.isfinite(p[i, k]).all():
                kf.update(p[i, k])
        x, f = kf.x.copy(), kf.F
        for k in range(steps):
            x = f @ x
            out[i, k] = x[0], x[2]
    return out[0] if single else out


BASELINES = {
    "constant-velocity": constant_velocity,
    "kalman-cv": kalman_constant_velocity,
}


def run_baseline(name: str, past_xz_m: np.ndarray, steps: int = 30) -> np.ndarray:
    """A baseline by name (``BASELINES``); an unknown name lists the valid ones."""
    if name not in BASELINES:
        raise BevappsError(f"unknown baseline {name!r}; valid: {', '.join(BASELINES)}")
    return BASELINES[name](past_xz_m, steps)
