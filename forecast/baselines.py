"""Trajectory baselines on the same windows as the forecaster.

Both take the observed centres of each target, ``past_xz_m (B, T_obs, 2)`` metres (NaN
where a frame has no observation), and return ``(B, steps, 2)`` future centres at the same
frame rate, in the same camera frame as the inputs:

* :func:`constant_velocity` — the last observed displacement per frame, repeated
  (between the last two finite observations, divided by their frame gap).
* :func:`least_squares_velocity` — constant velocity with the velocity (and the position
  at the last observed frame) fitted by least squares to a straight line through all
  observed centres (the whole observed second): the strongest of the constant-velocity
  baselines, and the prior of the forecaster's ``"cv"`` frame.
* :func:`kalman_constant_velocity` — a constant-velocity Kalman filter (filterpy), state
  ``[x, vx, z, vz]``, white-noise acceleration of spectral density ``accel_noise`` and
  isotropic measurement noise ``measurement_noise_m``; filtered over the observations
  (NaN frames: predict only), then predicted forward.
* :func:`constant_turn_rate` — CTRV: constant speed and constant yaw rate, both fitted over
  the observed frames (speed and the position at the last frame from the least-squares
  line, heading and yaw rate from a least-squares line through the unwrapped headings of
  the frame-to-frame displacements, weighted by their length); slow targets (fitted speed
  below ``min_speed_mps``) or too few moving frames fall back to the least-squares
  constant velocity (yaw rate 0).

A target with fewer than two finite observations is predicted to stand still at its last
observation; one with none gives NaN rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError

__all__ = [
    "BASELINES",
    "KalmanBaselineConfig",
    "constant_turn_rate",
    "constant_velocity",
    "fit_constant_turn_rate",
    "kalman_constant_velocity",
    "least_squares_line",
    "least_squares_velocity",
    "run_baseline",
    "turn_rate_path",
]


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

    The displacement between the last two finite observations, divided by their frame gap,
    repeated from the last observation. Vectorised over targets.

    Args:
        past_xz_m: (B, T_obs, 2) or (T_obs, 2) float observed centres ``(x, z)``, metres,
            NaN where a frame has no observation.
        steps: number of future frames to predict (a positive int), at the input frame rate.

    Returns:
        (B, steps, 2) float64 future centres, metres ((steps, 2) for a (T_obs, 2) input); a
        target with one observation stands still, one with none gives NaN rows.

    Raises:
        BevappsError: ``past_xz_m`` of another shape or with infinite values, or ``steps`` not
            a positive integer.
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


def least_squares_line(past_xz_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Straight-line fit ``p(k) = p_end + (k − (T − 1)) · v`` to the finite observations.

    One observation: ``v = 0``, ``p_end`` = it; none: ``p_end`` NaN.

    Args:
        past_xz_m: (B, T, 2) or (T, 2) float observed centres ``(x, z)``, metres, NaN where a
            frame has no observation.

    Returns:
        ``(p_end, v, n)``: ``p_end`` (B, 2) the fitted position at the last frame, metres;
        ``v`` (B, 2) velocity, metres per frame; ``n`` (B,) number of finite observations
        (all float64; B = 1 for a (T, 2) input).

    Raises:
        BevappsError: ``past_xz_m`` of another shape or with infinite values.
    """
    p = _check_past(past_xz_m, 1)
    b, t, _ = p.shape
    w = np.isfinite(p).all(-1).astype(np.float64)  # (B, T)
    k = np.arange(t, dtype=np.float64) - (t - 1)
    q = np.nan_to_num(p)
    n = w.sum(1)
    nn = np.maximum(n, 1)[:, None]
    k_mean = (w * k).sum(1, keepdims=True) / nn  # (B, 1)
    p_mean = (w[..., None] * q).sum(1) / nn  # (B, 2)
    dk = (k[None] - k_mean) * w  # (B, T)
    sxx = (dk * dk).sum(1)
    sxy = (dk[..., None] * (q - p_mean[:, None])).sum(1)
    v = np.where((sxx > 0)[:, None], sxy / np.where(sxx > 0, sxx, 1.0)[:, None], 0.0)
    p_end = p_mean - k_mean * v  # the line at k = 0 (the last frame)
    p_end[n == 0] = np.nan
    return p_end, v, n


def least_squares_velocity(past_xz_m: np.ndarray, steps: int = 30) -> np.ndarray:
    """Constant velocity fitted over all observed frames: (B, T_obs, 2) → (B, steps, 2) metres.

    The least-squares line through the observed centres (:func:`least_squares_line`),
    continued from its position at the last observed frame.

    Args:
        past_xz_m: (B, T_obs, 2) or (T_obs, 2) float observed centres ``(x, z)``, metres,
            NaN where a frame has no observation.
        steps: number of future frames to predict (a positive int), at the input frame rate.

    Returns:
        (B, steps, 2) float64 future centres, metres ((steps, 2) for a (T_obs, 2) input).

    Raises:
        BevappsError: ``past_xz_m`` of another shape or with infinite values, or ``steps`` not
            a positive integer.
    """
    single = np.ndim(past_xz_m) == 2
    p = _check_past(past_xz_m, steps)
    p_end, v, _ = least_squares_line(p)
    out = p_end[:, None] + np.arange(1, steps + 1)[None, :, None] * v[:, None]
    return out[0] if single else out


def turn_rate_path(anchor_xz_m: np.ndarray, velocity_xz_m: np.ndarray, yaw_rate: np.ndarray,
                   index: np.ndarray) -> np.ndarray:
    """Points of constant-speed, constant-yaw-rate paths.

    The exact arc ``p(k) = a + (s/ω)(sin(θ+ωk) − sin θ, cos θ − cos(θ+ωk))`` with heading θ
    and speed s of the velocity in the (x, z) plane; a straight line for ω = 0.

    Args:
        anchor_xz_m: (B, 2) float positions at frame 0, metres.
        velocity_xz_m: (B, 2) float velocities at frame 0, metres per frame.
        yaw_rate: (B,) float yaw rates, rad per frame.
        index: (K,) frame indices relative to frame 0 (negative: before it).

    Returns:
        (B, K, 2) float64 path points ``(x, z)``, metres.
    """
    a, v = np.asarray(anchor_xz_m, np.float64), np.asarray(velocity_xz_m, np.float64)
    w = np.asarray(yaw_rate, np.float64)[:, None]
    k = np.asarray(index, np.float64)[None]
    speed = np.linalg.norm(v, axis=-1)[:, None]
    theta = np.arctan2(v[:, 1], v[:, 0])[:, None]
    small = np.abs(w) < 1e-9
    ws = np.where(small, 1.0, w)
    dx = np.where(small, speed * k * np.cos(theta), speed / ws * (np.sin(theta + w * k) - np.sin(theta)))
    dz = np.where(small, speed * k * np.sin(theta), speed / ws * (np.cos(theta) - np.cos(theta + w * k)))
    return a[:, None] + np.stack([dx, dz], -1)


def fit_constant_turn_rate(
    past_xz_m: np.ndarray,
    *,
    min_speed_mps: float = 1.0,
    min_step_m: float = 0.05,
    max_yaw_rate_rad_s: float = 1.0,
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The CTRV fit of :func:`constant_turn_rate` (see there for the method).

    Targets with fewer than four finite observations, fewer than three displacements longer
    than ``min_step_m``, or a fitted speed below ``min_speed_mps`` keep the least-squares line
    (:func:`least_squares_line`) and yaw rate 0.

    Args:
        past_xz_m: (B, T, 2) or (T, 2) float observed centres ``(x, z)``, metres, NaN where a
            frame has no observation.
        min_speed_mps: slowest fitted speed that gets a turn rate, m/s.
        min_step_m: shortest frame-to-frame displacement whose heading counts, metres.
        max_yaw_rate_rad_s: the yaw rate is clipped to ± this, rad/s.
        frame_rate_hz: frame rate of the observations, Hz.

    Returns:
        ``(anchor, velocity, yaw_rate)``: anchors (B, 2) metres at the last frame, velocities
        (B, 2) metres per frame there, yaw rates (B,) rad per frame (float64).

    Raises:
        BevappsError: ``past_xz_m`` of another shape or with infinite values.
    """
    p = _check_past(past_xz_m, 1)
    b, t, _ = p.shape
    dt = 1.0 / frame_rate_hz
    anchor, vel, _ = least_squares_line(p)
    omega_all = np.zeros(b)
    for i in range(b):
        fin = np.flatnonzero(np.isfinite(p[i]).all(-1))
        if len(fin) < 4:
            continue
        d = np.diff(p[i, fin], axis=0) / np.diff(fin)[:, None]  # per-frame displacement
        mid = (fin[1:] + fin[:-1]) / 2.0 - (t - 1)  # frame of each displacement, last frame = 0
        length = np.linalg.norm(d, axis=1)
        moving = length > min_step_m
        if moving.sum() < 3 or not np.linalg.norm(vel[i]) / dt >= min_speed_mps:
            continue
        theta = np.unwrap(np.arctan2(d[moving, 1], d[moving, 0]))
        wts, km, lm = length[moving], mid[moving], length[moving]
        k_mean = (wts * km).sum() / wts.sum()
        th_mean = (wts * theta).sum() / wts.sum()
        sxx = (wts * (km - k_mean) ** 2).sum()
        omega = (wts * (km - k_mean) * (theta - th_mean)).sum() / sxx if sxx > 0 else 0.0
        omega = float(np.clip(omega, -max_yaw_rate_rad_s * dt, max_yaw_rate_rad_s * dt))
        heading = th_mean - k_mean * omega  # at the last frame
        # the speed at the last frame: a least-squares line through the step lengths (chords → arcs)
        kc = km - km.mean()
        slope = (kc * (lm - lm.mean())).sum() / max((kc * kc).sum(), 1e-12)
        step = float(lm.mean() - km.mean() * slope) / (np.sinc(omega / (2 * np.pi)) if omega else 1.0)
        v_i = step * np.array([np.cos(heading), np.sin(heading)])
        # the anchor: the offset of the model's own path that fits the observed frames best
        # (a straight line's end point would cut the corner of a turn)
        rel = turn_rate_path(np.zeros((1, 2)), v_i[None], np.array([omega]), fin - (t - 1))[0]
        anchor[i] = (p[i, fin] - rel).mean(0)
        vel[i], omega_all[i] = v_i, omega
    return anchor, vel, omega_all


def constant_turn_rate(
    past_xz_m: np.ndarray,
    steps: int = 30,
    *,
    min_speed_mps: float = 1.0,
    min_step_m: float = 0.05,
    max_yaw_rate_rad_s: float = 1.0,
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
) -> np.ndarray:
    """CTRV: constant speed and yaw rate fitted over the observed frames: (B, T_obs, 2) →
    (B, steps, 2) metres ((T_obs, 2) → (steps, 2)).

    Heading and yaw rate: a weighted least-squares line through the unwrapped headings of
    the frame-to-frame displacements longer than ``min_step_m`` (weights = their lengths),
    the heading taken at the last frame. Speed: a least-squares line through those
    displacements' lengths, taken at the last frame (so an accelerating target is not
    behind). Start point: the offset of that path which fits the observed centres best.
    Targets slower than ``min_speed_mps`` or with fewer than three such displacements keep
    the least-squares constant velocity (:func:`least_squares_velocity`); the yaw rate is
    clipped to ``± max_yaw_rate_rad_s``. A circle sampled exactly is continued exactly.
    (Speed and start point were chosen on the training and validation windows only;
    docs/forecasting.md has the figures.)

    Args:
        past_xz_m: (B, T_obs, 2) or (T_obs, 2) float observed centres ``(x, z)``, metres,
            NaN where a frame has no observation.
        steps: number of future frames to predict (a positive int), at the input frame rate.
        min_speed_mps: slowest fitted speed that gets a turn rate, m/s.
        min_step_m: shortest frame-to-frame displacement whose heading counts, metres.
        max_yaw_rate_rad_s: the yaw rate is clipped to ± this, rad/s.
        frame_rate_hz: frame rate of the observations, Hz.

    Returns:
        (B, steps, 2) float64 future centres, metres ((steps, 2) for a (T_obs, 2) input); NaN
        rows for a target without observations.

    Raises:
        BevappsError: ``past_xz_m`` of another shape or with infinite values, or ``steps`` not
            a positive integer.
    """
    single = np.ndim(past_xz_m) == 2
    p = _check_past(past_xz_m, steps)
    anchor, vel, omega = fit_constant_turn_rate(p, min_speed_mps=min_speed_mps, min_step_m=min_step_m,
                                                max_yaw_rate_rad_s=max_yaw_rate_rad_s, frame_rate_hz=frame_rate_hz)
    out = turn_rate_path(anchor, vel, omega, np.arange(1, steps + 1))
    out[~np.isfinite(anchor).all(-1)] = np.nan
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
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ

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
    """Constant-velocity Kalman filter: (B, T_obs, 2) → (B, steps, 2) metres ((T_obs, 2) → (steps, 2)).

    filterpy's filter, state ``[x, vx, z, vz]``, started at rest at the first finite
    observation, filtered over the later frames (NaN frames: predict only), then predicted
    forward ``steps`` frames.

    Args:
        past_xz_m: (B, T_obs, 2) or (T_obs, 2) float observed centres ``(x, z)``, metres,
            NaN where a frame has no observation.
        steps: number of future frames to predict (a positive int), at the input frame rate.
        config: the noise and frame rate (:class:`KalmanBaselineConfig`); ``None`` = defaults.

    Returns:
        (B, steps, 2) float64 future centres, metres; NaN rows for a target without
        observations.

    Raises:
        BevappsError: ``past_xz_m`` of another shape or with infinite values, or ``steps`` not
            a positive integer.
    """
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
    "cv-least-squares": least_squares_velocity,
    "constant-velocity": constant_velocity,
    "kalman-cv": kalman_constant_velocity,
    "ctrv": constant_turn_rate,
}
"""Every baseline by its ``--method`` name; ``cv-least-squares`` (the velocity fitted over the
whole observed second) is the strongest constant-velocity yardstick and the forecaster's prior."""


def run_baseline(name: str, past_xz_m: np.ndarray, steps: int = 30) -> np.ndarray:
    """A baseline by name (:data:`BASELINES`), with its default settings.

    Args:
        name: ``"cv-least-squares"``, ``"constant-velocity"``, ``"kalman-cv"`` or ``"ctrv"``.
        past_xz_m: (B, T_obs, 2) or (T_obs, 2) float observed centres ``(x, z)``, metres,
            NaN where a frame has no observation.
        steps: number of future frames to predict (a positive int), at the input frame rate.

    Returns:
        (B, steps, 2) float64 future centres, metres ((steps, 2) for a (T_obs, 2) input).

    Raises:
        BevappsError: an unknown name (the message lists the valid ones), or the baseline's
            own input errors.
    """
    if name not in BASELINES:
        raise BevappsError(f"unknown baseline {name!r}; valid: {', '.join(BASELINES)}")
    return BASELINES[name](past_xz_m, steps)
