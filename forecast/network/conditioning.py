"""What the forecaster does with a tracker's history before and after the network.

The packaged model was trained on ground-truth tracks, whose centres move smoothly from frame
to frame. A tracker's centres do not: a blob's centre jitters by a few centimetres a frame (its
footprint changes shape), and the model's heads, which read frame-to-frame velocities, turn
that jitter into metres of error at 3 s (on unseen synthetic scenes, 5.5 m against the CTRV
baseline's 1.2 m; docs/forecasting.md, "Online forecasting"). Two steps bring the tracker's
history back to what the model knows, on both paths that run it (the online forecaster of
``bevapps forecast`` and ``eval-forecast``'s windows):

1. **the fitted history**: the observed centres are replaced by their least-squares
   polynomial in time (order 2 by default: position, velocity and a constant acceleration
   over the observed second, so a turn or a braking car keeps its curvature while the
   frame-to-frame jitter goes);
2. **the stationary gate**: a target whose least-squares speed over the observed second is
   below ``stationary_mps`` is forecast by the least-squares constant-velocity line
   (:func:`forecast.baselines.least_squares_velocity`) instead of the network: the learned
   part never makes a standing vehicle worse than that prior;
3. **the shared standing motion**: the standing targets of one frame share one apparent motion,
   the error of the ego poses that move them into the reference frame (on real KITTI with the
   ORB-SLAM3 poses, the labelled parked cars' least-squares velocities spread 0.31 m/s rms, and
   0.09 m/s about their frame's mean). Each standing target's velocity is pulled towards the
   median of its frame's standing targets' by the weight ``d² / (d² + σ²)``, ``d`` its distance
   from that median (m/s) and ``σ = pool_sigma_mps``: a target near the median takes the shared
   motion, which one noisy second of its own centres estimates badly; one far from it (a car
   pulling away) keeps its own line (:func:`pool_standing`).

The settings were chosen on validation scenes and sequences; the model card has the tables.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError
from forecast.baselines import least_squares_line, least_squares_velocity

__all__ = ["HistoryConditioning", "conditioned_forecast", "fitted_history", "least_squares_speed_mps",
           "pool_standing"]


@dataclass(frozen=True)
class HistoryConditioning:
    """fit_order: the order of the least-squares polynomial in time that replaces the observed
    centres (None: the centres as observed); stationary_mps: below this least-squares speed
    over the observed frames a target is forecast by the least-squares line, m/s (0: never);
    pool_sigma_mps: the scale ``σ`` of the pull of a standing target's velocity towards its
    frame's shared standing motion (module doc, step 3), m/s (0: each target its own line)."""

    fit_order: int | None = 2
    stationary_mps: float = 1.5
    pool_sigma_mps: float = 0.2

    def __post_init__(self) -> None:
        o = self.fit_order
        if o is not None and (isinstance(o, bool) or not isinstance(o, (int, np.integer)) or not 0 <= o <= 3):
            raise BevappsError(f"HistoryConditioning.fit_order must be None or an integer in 0..3, got {o!r}")
        for name in ("stationary_mps", "pool_sigma_mps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not 0 <= v <= 100:
                raise BevappsError(f"HistoryConditioning.{name} must be in [0, 100] m/s, got {v!r}")


#: No conditioning: the network on the centres as observed (the trainers' and the old behaviour).
RAW = HistoryConditioning(fit_order=None, stationary_mps=0.0, pool_sigma_mps=0.0)


def _check(past_xz_m: np.ndarray) -> np.ndarray:
    p = np.asarray(past_xz_m, np.float64)
    if p.ndim != 3 or p.shape[-1] != 2 or p.shape[1] < 2 or not np.isfinite(p).all():
        raise BevappsError(f"past_xz_m must be finite (B, H >= 2, 2) centres, got shape {p.shape}")
    return p


def fitted_history(past_xz_m: np.ndarray, order: int) -> np.ndarray:
    """Each target's centres replaced by their least-squares polynomial of ``order`` in time.

    Args:
        past_xz_m: (B, H, 2) finite centres ``(x, z)``, metres, one per frame, oldest first.
        order: the polynomial's order (0 … 3; at least H − 1 returns the centres as they are).

    Returns:
        (B, H, 2) float64 fitted centres, metres.

    Raises:
        BevappsError: ``past_xz_m`` not finite (B, H, 2) with H >= 2.
    """
    p = _check(past_xz_m)
    h = p.shape[1]
    if order >= h - 1:
        return p.copy()
    t = np.linspace(-1.0, 1.0, h)  # a well-conditioned basis
    V = np.vander(t, order + 1)
    projection = V @ np.linalg.pinv(V)  # (H, H), the same for every target
    return np.einsum("hk,bkd->bhd", projection, p)


def least_squares_speed_mps(past_xz_m: np.ndarray, frame_rate_hz: float = KITTI_FRAME_RATE_HZ) -> np.ndarray:
    """(B,) speed of each target's least-squares line over its observed frames, m/s.

    Args:
        past_xz_m: (B, H, 2) finite centres ``(x, z)``, metres, one per frame, oldest first.
        frame_rate_hz: the frames' rate, Hz.

    Returns:
        (B,) float64 speeds, m/s.

    Raises:
        BevappsError: ``past_xz_m`` not finite (B, H, 2) with H >= 2.
    """
    p = _check(past_xz_m)
    line = least_squares_velocity(p, 2)
    return np.linalg.norm(line[:, 1] - line[:, 0], axis=-1) * frame_rate_hz


def _standing(p: np.ndarray, conditioning: HistoryConditioning, frame_rate_hz: float) -> np.ndarray:
    """(B,) bool: the targets the stationary gate hands to the line."""
    if conditioning.stationary_mps <= 0:
        return np.zeros(len(p), bool)
    return least_squares_speed_mps(p, frame_rate_hz) < conditioning.stationary_mps


def pool_standing(
    past_xz_m: np.ndarray,
    forecast_xz_m: np.ndarray,
    groups: np.ndarray,
    conditioning: HistoryConditioning,
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
) -> np.ndarray:
    """The forecasts with every standing target's line given its frame's shared motion (module doc, step 3).

    In each group with at least two standing targets, the median ``m`` of their least-squares
    velocities is the shared motion; a standing target of velocity ``v`` gets
    ``m + w (v − m)``, ``w = d² / (d² + σ²)``, ``d = |v − m|`` in m/s, on its least-squares line
    (the line through its observed centres' mean, at their mean time). Every other row is
    returned as given.

    Args:
        past_xz_m: (B, H, 2) finite observed centres in the reference frame, metres, oldest first.
        forecast_xz_m: (B, steps, 2) the forecasts, metres (the standing targets' rows: their lines).
        groups: (B,) the frame of each target (any hashable integers): targets seen at one frame
            share a group.
        conditioning: the settings (the gate's speed and ``pool_sigma_mps``; 0: nothing pooled).
        frame_rate_hz: the frames' rate, Hz.

    Returns:
        (B, steps, 2) float64 forecasts, metres.

    Raises:
        BevappsError: ``past_xz_m`` not finite (B, H, 2), or ``forecast_xz_m`` / ``groups`` of
            another length.
    """
    p = _check(past_xz_m)
    out = np.array(forecast_xz_m, np.float64)
    g = np.asarray(groups).reshape(-1)
    if out.ndim != 3 or len(out) != len(p) or out.shape[-1] != 2 or len(g) != len(p):
        raise BevappsError(f"pool_standing: {len(p)} histories, forecasts {out.shape} and {len(g)} groups differ")
    sigma = conditioning.pool_sigma_mps
    standing = _standing(p, conditioning, frame_rate_hz)
    if sigma <= 0 or standing.sum() < 2:
        return out
    _, v, _ = least_squares_line(p)  # metres per frame
    h, steps = p.shape[1], out.shape[1]
    k = np.arange(1, steps + 1, dtype=np.float64)[None, :, None] + (h - 1) / 2.0  # frames after the mean time
    for key in np.unique(g[standing]):
        rows = np.flatnonzero(standing & (g == key))
        if len(rows) < 2:
            continue
        shared = np.median(v[rows], axis=0)
        d2 = (((v[rows] - shared) * frame_rate_hz) ** 2).sum(-1)
        pooled = shared + (d2 / (d2 + sigma**2))[:, None] * (v[rows] - shared)
        out[rows] = p[rows].mean(1)[:, None] + k * pooled[:, None]
    return out


def conditioned_forecast(
    past_xz_m: np.ndarray,
    steps: int,
    network: Callable[[np.ndarray], np.ndarray],
    conditioning: HistoryConditioning,
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
    *,
    skip_standing: bool = False,
    groups: np.ndarray | None = None,
) -> np.ndarray:
    """The forecast of every target with the history fitted, the stationary gate and the shared
    standing motion (module doc).

    Args:
        past_xz_m: (B, H, 2) finite observed centres in the reference frame, metres, oldest first.
        steps: future frames.
        network: ``network(history)`` → (B, steps, 2) metres, given the (B, H, 2) history to use;
            with ``skip_standing``, ``network(history, rows)`` → (M, steps, 2) for the M targets
            ``rows`` ((M,) int indices) above the gate only, given their (M, H, 2) history.
        conditioning: the settings.
        frame_rate_hz: the frames' rate, Hz.
        skip_standing: do not run the network on the targets the gate hands to the line (the
            online forecaster: most targets of a real KITTI frame stand); the result is the same.
        groups: (B,) the frame each target was seen at, for :func:`pool_standing`; None: all
            targets of one frame (the online forecaster's call).

    Returns:
        (B, steps, 2) float64 future centres, metres.

    Raises:
        BevappsError: ``past_xz_m`` not finite (B, H, 2), ``network`` returned another shape,
            or ``groups`` of another length.
    """
    p = _check(past_xz_m)
    history = p if conditioning.fit_order is None else fitted_history(p, conditioning.fit_order)
    standing = _standing(p, conditioning, frame_rate_hz)
    if skip_standing:
        rows = np.flatnonzero(~standing)
        out = np.zeros((len(p), steps, 2))
        if len(rows):
            moving = np.asarray(network(history[rows], rows), np.float64)
            if moving.shape != (len(rows), steps, 2):
                raise BevappsError(f"the network returned {moving.shape}, expected ({len(rows)}, {steps}, 2)")
            out[rows] = moving
    else:
        out = np.asarray(network(history), np.float64)
        if out.shape != (len(p), steps, 2):
            raise BevappsError(f"the network returned {out.shape}, expected ({len(p)}, {steps}, 2)")
    if standing.any():
        out = out.copy()
        out[standing] = least_squares_velocity(p[standing], steps)
    return pool_standing(p, out, np.zeros(len(p), np.int64) if groups is None else groups, conditioning,
                         frame_rate_hz)
