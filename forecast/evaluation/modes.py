"""Several futures per target: K trajectories with probabilities around the top forecast.

The packaged network's heatmap is one Gaussian at its centre (the model card: its decoder
scores stay zero), so its peaks offer no second future. The modes here come instead from a
small *error head* fitted on validation windows of the online path: the top trajectory's error
at the horizon, in the frame of its own direction of travel, is taken as a zero-mean Gaussian
whose along-track and cross-track spreads grow linearly with the forecast's mean speed
(:class:`ModeSpread`, fitted by :func:`fit_mode_spread`). Its K endpoints are chosen greedily,
as HOME (Gilles et al., 2021) samples its heatmap for the miss rate: the first is the top
trajectory's own end; each next one is the point of the distribution whose disc of
``radius_m`` (the miss threshold, 2 m; the larger standard deviation where that is smaller, so
that a narrow distribution still gets K distinct modes) covers the most probability not yet
covered. A mode's
probability is the mass its disc added, normalised over the K modes; greedy coverage of a
centred unimodal distribution adds less with each mode, so the modes come most likely first
and mode 0 is always the top trajectory. Mode j deviates from the top trajectory linearly in
time, from 0 at the last observed frame to its endpoint's offset at the horizon.

What the modes are not: alternative manoeuvres (left or straight at a junction) that the
scene would suggest. They spread the top forecast where its errors fall, so that one of K is
near the truth far more often; the model card reports minADE₆, minFDE₆, the miss rate and
brier-minFDE beside the top trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError

__all__ = ["ModeSpread", "Modes", "fit_mode_spread", "mode_errors", "trajectory_modes"]

_SAMPLES = 15  # sample points per axis of the error distribution (±3 σ)
_GRID = np.linspace(-3.0, 3.0, _SAMPLES)
#: (P, 2) the sample points in σ units (along, across) and (P,) their Gaussian weights
_STD = np.stack([a.ravel() for a in np.meshgrid(_GRID, _GRID, indexing="ij")], -1)
# whole numbers (< 2^32 each), so that every sum of them is exact in float64 whatever the order of
# summation: equal gains of symmetric candidates tie exactly on every CPU, and the first one wins
_WEIGHT = np.rint(np.exp(-0.5 * (_STD ** 2).sum(-1)) * 2.0 ** 32)
# ties between equal gains go to the candidate nearest the origin (in σ units), then to the first
_NEAREST_FIRST = 1024.0 - np.argsort(np.argsort(np.concatenate([[0.0], (_STD ** 2).sum(-1)]), kind="stable"))
#: (1 + P, P, 2) squared differences, in σ units, of each candidate (the origin, then the samples) to each sample
_CANDIDATES = np.concatenate([np.zeros((1, 2)), _STD])  # (1 + P, 2): the origin (mode 0), then the samples
_DIFF2 = (_CANDIDATES[:, None] - _STD[None]) ** 2
_MIN_TRAVEL_M = 0.5  # below this travel the direction of travel is x (lateral)


@dataclass(frozen=True)
class ModeSpread:
    """The error head: at the horizon, the top trajectory's error has the standard deviations
    ``along_m[0] + along_m[1] · v`` along its direction of travel and ``across_m[0] +
    across_m[1] · v`` across it, metres, v its mean speed over the horizon in m/s (the
    second coefficients in metres per m/s); k: the number of modes; radius_m: the coverage
    disc of each mode (the miss threshold; at most the larger standard deviation), metres. The defaults were fitted for the packaged
    model on validation windows (:func:`fit_mode_spread`; the model card has the command)."""

    along_m: tuple[float, float] = (1.764, 0.598)
    across_m: tuple[float, float] = (1.08, 0.002)
    k: int = 6
    radius_m: float = 2.0

    def __post_init__(self) -> None:
        for name in ("along_m", "across_m"):
            v = getattr(self, name)
            if (len(v) != 2 or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)
                    or not np.isfinite(v).all() or min(v) < 0 or v[0] <= 0):
                raise BevappsError(f"ModeSpread.{name} must be two finite numbers >= 0, the first > 0; got {v!r}")
        if isinstance(self.k, bool) or not isinstance(self.k, (int, np.integer)) or not 1 <= self.k <= 64:
            raise BevappsError(f"ModeSpread.k must be an integer in 1..64, got {self.k!r}")
        r = self.radius_m
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not np.isfinite(r) or r <= 0:
            raise BevappsError(f"ModeSpread.radius_m must be a positive finite number, got {r!r}")


@dataclass(frozen=True, eq=False)
class Modes:
    """trajectories_xz_m: (B, K, F, 2) metres, mode 0 the top trajectory; probabilities: (B, K),
    each row summing to 1, non-increasing."""

    trajectories_xz_m: np.ndarray
    probabilities: np.ndarray


def _travel_frames(top: np.ndarray, centre: np.ndarray, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(B, 2) unit direction of travel (x where the top trajectory travels < 0.5 m) and (B,)
    mean speed over the horizon, m/s."""
    d = top[:, -1] - centre
    travel = np.linalg.norm(d, axis=-1)
    unit = np.where((travel >= _MIN_TRAVEL_M)[:, None], d / np.maximum(travel, 1e-9)[:, None], [1.0, 0.0])
    return unit, travel / horizon_s


def _check_inputs(top_xz_m: np.ndarray, centre_xz_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    top = np.asarray(top_xz_m, np.float64)
    centre = np.asarray(centre_xz_m, np.float64)
    if top.ndim != 3 or top.shape[-1] != 2 or centre.shape != (len(top), 2):
        raise BevappsError(f"top_xz_m must be (B, F, 2) and centre_xz_m (B, 2); got {top.shape}, {centre.shape}")
    if not (np.isfinite(top).all() and np.isfinite(centre).all()):
        raise BevappsError("top_xz_m and centre_xz_m must be finite")
    return top, centre


def trajectory_modes(top_xz_m: np.ndarray, centre_xz_m: np.ndarray, spread: ModeSpread | None = None,
                     frame_rate_hz: float = KITTI_FRAME_RATE_HZ) -> Modes:
    """The K modes of each target's forecast (see the module doc).

    Args:
        top_xz_m: (B, F, 2) the top forecast of each target, metres.
        centre_xz_m: (B, 2) each target's centre at the last observed frame, metres (same frame).
        spread: the error head; None = :class:`ModeSpread`'s defaults.
        frame_rate_hz: the forecast's frame rate, Hz.

    Returns:
        The :class:`Modes`: (B, K, F, 2) trajectories and (B, K) probabilities.

    Raises:
        BevappsError: inputs of other shapes or not finite.
    """
    s = spread or ModeSpread()
    top, centre = _check_inputs(top_xz_m, centre_xz_m)
    b, f, _ = top.shape
    unit, speed = _travel_frames(top, centre, f / frame_rate_hz)
    sig = np.stack([s.along_m[0] + s.along_m[1] * speed, s.across_m[0] + s.across_m[1] * speed], -1)  # (B, 2)
    # candidate 0 is the top trajectory's end (offset 0), the others the sample points
    disc = np.minimum(s.radius_m, sig.max(1))  # (B,) a disc no wider than the spread
    d2 = _DIFF2[None, :, :, 0] * sig[:, 0, None, None] ** 2 + _DIFF2[None, :, :, 1] * sig[:, 1, None, None] ** 2
    covers = (d2 <= (disc ** 2)[:, None, None]).astype(np.float64)  # (B, 1 + P, P)
    uncovered = np.ones((b, len(_STD)))
    picks = np.zeros((b, s.k), np.int64)
    probs = np.zeros((b, s.k))
    rows = np.arange(b)
    # never twice the same point: the origin is mode 0, and the centre sample is the origin too
    allowed = np.ones((b, 1 + len(_STD)), bool)
    allowed[:, 1 + len(_STD) // 2] = False
    for j in range(s.k):
        gain = np.matmul(covers, (_WEIGHT * uncovered)[:, :, None])[:, :, 0]  # (B, 1 + P)
        # gain · 1024 + a rank < 1024 stays a whole number below 2^53: exact, so a tie is a tie
        score = np.where(allowed, gain * 1024.0 + _NEAREST_FIRST, -np.inf)
        pick = np.zeros(b, np.int64) if j == 0 else np.argmax(score, axis=1)
        picks[:, j], probs[:, j] = pick, gain[rows, pick]
        allowed[rows, pick] = False
        uncovered *= 1.0 - covers[rows, pick]
    probs = probs / probs.sum(1, keepdims=True)
    off_local = _CANDIDATES[picks] * sig[:, None]  # (B, K, 2) metres, along / across
    across = np.stack([-unit[:, 1], unit[:, 0]], -1)
    off = off_local[..., :1] * unit[:, None] + off_local[..., 1:] * across[:, None]  # (B, K, 2) x, z
    ramp = (np.arange(1, f + 1) / f)[None, None, :, None]
    return Modes(top[:, None] + ramp * off[:, :, None], probs)


def mode_errors(modes_xz_m: np.ndarray, probabilities: np.ndarray, truth_xz_m: np.ndarray) -> dict[str, np.ndarray]:
    """Each window's errors of its K modes, the Argoverse way: the mode with the lowest final
    error is the best one; minADE and minFDE are both that mode's.

    Args:
        modes_xz_m: (W, K, F, 2) metres.
        probabilities: (W, K), rows summing to 1.
        truth_xz_m: (W, F, 2) the true future, metres (F frames; the last is the horizon).

    Returns:
        ``{"min_ade_m", "min_fde_m", "p_best"}``, each (W,) float64: the best mode's average and
        final displacement errors, metres, and its probability (brier-minFDE adds (1 − p_best)²).

    Raises:
        BevappsError: shapes that do not agree.
    """
    m = np.asarray(modes_xz_m, np.float64)
    p = np.asarray(probabilities, np.float64)
    t = np.asarray(truth_xz_m, np.float64)
    if m.ndim != 4 or p.shape != m.shape[:2] or t.shape != (m.shape[0], *m.shape[2:]):
        raise BevappsError(f"modes (W, K, F, 2), probabilities (W, K) and truth (W, F, 2) must agree; got "
                           f"{m.shape}, {p.shape}, {t.shape}")
    err = np.linalg.norm(m - t[:, None], axis=-1)  # (W, K, F)
    best = np.argmin(err[:, :, -1], axis=1)
    rows = np.arange(len(m))
    return {"min_ade_m": err[rows, best].mean(-1), "min_fde_m": err[rows, best, -1], "p_best": p[rows, best]}


def fit_mode_spread(top_xz_m: np.ndarray, centre_xz_m: np.ndarray, truth_xz_m: np.ndarray, *, k: int = 6,
                    radius_m: float = 2.0, frame_rate_hz: float = KITTI_FRAME_RATE_HZ) -> ModeSpread:
    """The error head fitted to windows: each spread's two coefficients by least squares of
    ``sqrt(π / 2) · |error|`` (a Gaussian's σ from its mean absolute error) on the speed.

    Args:
        top_xz_m: (W, F, 2) the top forecasts, metres.
        centre_xz_m: (W, 2) the centres at the last observed frame, metres.
        truth_xz_m: (W, F, 2) the true futures, metres.
        k, radius_m: the :class:`ModeSpread`'s number of modes and disc.
        frame_rate_hz: the frame rate, Hz.

    Returns:
        The fitted :class:`ModeSpread` (coefficients ≥ 0; each intercept at least 1 cm).

    Raises:
        BevappsError: fewer than 10 windows, or inputs of other shapes or not finite.
    """
    top, centre = _check_inputs(top_xz_m, centre_xz_m)
    truth = np.asarray(truth_xz_m, np.float64)
    if truth.shape != top.shape or not np.isfinite(truth).all():
        raise BevappsError(f"truth_xz_m must be finite and shaped like top_xz_m {top.shape}, got {truth.shape}")
    if len(top) < 10:
        raise BevappsError(f"fit_mode_spread needs at least 10 windows, got {len(top)}")
    unit, speed = _travel_frames(top, centre, top.shape[1] / frame_rate_hz)
    e = truth[:, -1] - top[:, -1]
    along = np.abs((e * unit).sum(-1))
    across = np.abs(e[:, 0] * -unit[:, 1] + e[:, 1] * unit[:, 0])
    design = np.stack([np.ones_like(speed), speed], -1)

    def line(y: np.ndarray) -> tuple[float, float]:
        a, c = np.linalg.lstsq(design, np.sqrt(np.pi / 2) * y, rcond=None)[0]
        c = max(float(c), 0.0)
        a = float(np.mean(np.sqrt(np.pi / 2) * y - c * speed)) if c > 0 else float(np.sqrt(np.pi / 2) * y.mean())
        return round(max(a, 0.01), 3), round(c, 3)

    return ModeSpread(line(along), line(across), k=k, radius_m=radius_m)
