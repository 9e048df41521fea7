"""Forecasting metrics per horizon (1 / 2 / 3 s at 10 Hz), vectorised over windows.

For predicted and true future centres ``(W, T, 2)`` metres (W windows, T future frames;
NaN in the truth = frame not scored):

* **ADE@h** — mean over windows of the mean L2 error over future frames ``1 … h·rate``;
* **FDE@h** — mean over windows of the L2 error at frame ``h·rate``;
* **miss rate@h** — fraction of windows whose FDE@h exceeds ``miss_threshold_m`` (2 m);
* **best-of-k ADE/FDE@h** (minADE / minFDE, :func:`summarise_best_of_k`) — the ADE and FDE of
  the one of ``k`` candidate trajectories per window with the lowest error at the horizon (the
  Argoverse way; the candidates are the K modes of :func:`forecast.evaluation.modes.trajectory_modes`);
* **turning windows** (:func:`turning_windows`) — the target's heading at the end of the
  future differs from its heading at the last observed frame by at least 15°, both taken
  over 3 frames of motion faster than 1.7 m/s;
* **INFER top-k@h** — INFER's reported metric: at every future frame, the distance from
  the truth to the nearest of the heatmap's ``k`` highest peaks (local maxima in a
  ``3 × 3`` neighbourhood, cell centres via the grid), averaged over frames ``1 … h·rate``
  and windows. It needs heatmaps, so baselines report none.

Heatmaps are large, so per-window errors are computed batch by batch
(:func:`displacement_errors`, :func:`topk_peak_errors`) and summarised once
(:func:`summarise_errors`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError
from layout.grid import BevGrid

__all__ = [
    "HorizonMetrics",
    "displacement_errors",
    "format_metric_table",
    "format_ratio_line",
    "heatmap_peaks",
    "horizon_steps",
    "metrics_json",
    "summarise_best_of_k",
    "summarise_errors",
    "topk_peak_errors",
    "turning_windows",
]


def horizon_steps(horizons_s: tuple[float, ...], frame_rate_hz: float, max_steps: int) -> list[int]:
    """Horizons in seconds → numbers of future frames.

    Args:
        horizons_s: horizons, seconds.
        frame_rate_hz: frame rate, Hz.
        max_steps: the most future frames available.

    Returns:
        One int per horizon: ``h · frame_rate_hz`` frames.

    Raises:
        BevappsError: a horizon that is not a whole number of frames in ``1 … max_steps``.
    """
    steps = []
    for h in horizons_s:
        k = int(round(h * frame_rate_hz))
        if k < 1 or k > max_steps or abs(k - h * frame_rate_hz) > 1e-6:
            raise BevappsError(f"horizon {h} s is not a whole number of frames in 1 … {max_steps} "
                               f"at {frame_rate_hz} Hz")
        steps.append(k)
    return steps


def displacement_errors(pred_xz_m: np.ndarray, true_xz_m: np.ndarray) -> np.ndarray:
    """L2 errors per window and future frame.

    Args:
        pred_xz_m: (W, T, 2) float predicted centres, metres.
        true_xz_m: (W, T, 2) float true centres, metres (NaN = not scored).

    Returns:
        (W, T) float64 errors, metres (NaN where either is NaN).

    Raises:
        BevappsError: the two are not both (W, T, 2).
    """
    p, t = np.asarray(pred_xz_m, np.float64), np.asarray(true_xz_m, np.float64)
    if p.shape != t.shape or p.shape[-1:] != (2,) or p.ndim != 3:
        raise BevappsError(f"predicted and true trajectories must both be (W, T, 2); got {p.shape}, {t.shape}")
    return np.linalg.norm(p - t, axis=-1)


def heatmap_peaks(heatmaps: np.ndarray, grid: BevGrid, k: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` highest local maxima of each map.

    A peak is a cell with a positive value not exceeded in its 3 × 3 neighbourhood (cells of
    a plateau all count); a map with fewer than ``k`` peaks has its extra slots marked
    invalid.

    Args:
        heatmaps: (..., N, N) float maps on ``grid``.
        grid: the maps' grid (cell centres in metres).
        k: number of peaks per map (≥ 1).

    Returns:
        ``(peaks_xz_m, valid)``: (..., k, 2) float64 cell centres of the peaks, metres, in
        decreasing order of value, and (..., k) bool.

    Raises:
        BevappsError: maps not ending in the grid's shape, or ``k < 1``.
    """
    h = np.asarray(heatmaps, dtype=np.float32)
    n = grid.size
    if h.shape[-2:] != (n, n):
        raise BevappsError(f"heatmaps must end in {grid.shape} for {grid}, got {h.shape}")
    if k < 1:
        raise BevappsError(f"k must be >= 1, got {k}")
    lead = h.shape[:-2]
    flat_maps = h.reshape(-1, n, n)
    local_max = (maximum_filter(flat_maps, size=(1, 3, 3), mode="constant", cval=-np.inf) == flat_maps) & (flat_maps > 0)
    scores = np.where(local_max, flat_maps, -np.inf).reshape(len(flat_maps), -1)
    kk = min(k, scores.shape[1])
    top = np.argpartition(-scores, kk - 1, axis=1)[:, :kk]
    order = np.argsort(-np.take_along_axis(scores, top, 1), axis=1, kind="stable")
    top = np.take_along_axis(top, order, 1)
    valid = np.isfinite(np.take_along_axis(scores, top, 1))
    rc = np.stack([top // n, top % n], -1)
    xz = grid.cells_to_metres(rc)
    if kk < k:  # tiny grids
        xz = np.concatenate([xz, np.zeros((len(xz), k - kk, 2))], 1)
        valid = np.concatenate([valid, np.zeros((len(valid), k - kk), bool)], 1)
    return xz.reshape(*lead, k, 2), valid.reshape(*lead, k)


def topk_peak_errors(heatmaps: np.ndarray, true_xz_m: np.ndarray, grid: BevGrid, k: int = 5) -> np.ndarray:
    """Best-of-top-``k`` peak errors (INFER's top-k metric per frame).

    Args:
        heatmaps: (W, T, N, N) float maps on ``grid``.
        true_xz_m: (W, T, 2) float true centres on the maps' frames, metres (NaN = not scored).
        grid: the maps' grid.
        k: number of peaks per map.

    Returns:
        (W, T) float64 distance from the truth to the nearest valid peak, metres (NaN where
        the truth is NaN or the map has no peak).

    Raises:
        BevappsError: ``true_xz_m`` not of the heatmaps' leading shape, or the errors of
            :func:`heatmap_peaks`.
    """
    peaks, valid = heatmap_peaks(heatmaps, grid, k)
    t = np.asarray(true_xz_m, np.float64)
    if t.shape != peaks.shape[:-2] + (2,):
        raise BevappsError(f"true_xz_m must be {peaks.shape[:-2] + (2,)} for these heatmaps, got {t.shape}")
    d = np.linalg.norm(peaks - t[..., None, :], axis=-1)
    d = np.where(valid, d, np.inf).min(-1)
    return np.where(np.isfinite(d) | np.isnan(t).any(-1), d, np.nan)


@dataclass(frozen=True)
class HorizonMetrics:
    """Metrics of one method at one horizon; ``infer_topk_m`` is None without heatmaps."""

    horizon_s: float
    windows: int
    ade_m: float
    fde_m: float
    miss_rate: float
    infer_topk_m: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _mean_windows(per_window: np.ndarray) -> float:
    ok = np.isfinite(per_window)
    return float(per_window[ok].mean()) if ok.any() else float("nan")


def summarise_errors(
    errors_m: np.ndarray,
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0),
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
    miss_threshold_m: float = 2.0,
    topk_errors_m: np.ndarray | None = None,
) -> list[HorizonMetrics]:
    """Per-window errors → one metric row per horizon.

    Frames with NaN error are skipped in ADE; a window whose frame ``h·rate`` is NaN is not
    counted in FDE / miss rate at ``h``.

    Args:
        errors_m: (W, T) float errors, metres (:func:`displacement_errors`).
        horizons_s: horizons, seconds (each a whole number of frames).
        frame_rate_hz: frame rate of the windows, Hz.
        miss_threshold_m: a window whose FDE at a horizon exceeds this is a miss, metres.
        topk_errors_m: (W, T) float best-of-top-k peak errors, metres
            (:func:`topk_peak_errors`); ``None`` = no INFER top-k column.

    Returns:
        One :class:`HorizonMetrics` per horizon (ADE, FDE in metres; miss rate in [0, 1]).

    Raises:
        BevappsError: ``errors_m`` not 2-dimensional, ``topk_errors_m`` of another shape, or a
            horizon that does not fit (:func:`horizon_steps`).
    """
    e = np.asarray(errors_m, np.float64)
    if e.ndim != 2:
        raise BevappsError(f"errors_m must be (W, T), got {e.shape}")
    if topk_errors_m is not None and np.shape(topk_errors_m) != e.shape:
        raise BevappsError(f"topk_errors_m must have the shape of errors_m {e.shape}, got {np.shape(topk_errors_m)}")
    rows = []
    for h, k in zip(horizons_s, horizon_steps(tuple(horizons_s), frame_rate_hz, e.shape[1])):
        with np.errstate(invalid="ignore"):
            ade_w = np.nanmean(e[:, :k], axis=1) if e.size else np.zeros(0)
        fde_w = e[:, k - 1]
        counted = np.isfinite(fde_w)
        miss = float((fde_w[counted] > miss_threshold_m).mean()) if counted.any() else float("nan")
        top = None
        if topk_errors_m is not None:
            with np.errstate(invalid="ignore"):
                top = _mean_windows(np.nanmean(np.asarray(topk_errors_m, np.float64)[:, :k], axis=1))
        rows.append(HorizonMetrics(float(h), int(counted.sum()), _mean_windows(ade_w), _mean_windows(fde_w),
                                   miss, top))
    return rows


def format_metric_table(results: dict[str, list[HorizonMetrics]], miss_threshold_m: float = 2.0, top_k: int = 5) -> str:
    """One text table: a row per method and horizon.

    Args:
        results: ``{method: [HorizonMetrics per horizon]}``.
        miss_threshold_m: the miss threshold, metres, for the column header.
        top_k: the k of the INFER top-k column, for its header.

    Returns:
        The table, lines joined by newlines (``n/a`` for missing or non-finite values).
    """

    def num(v: float | None) -> str:
        return "n/a" if v is None or not np.isfinite(v) else f"{v:.3f}"

    head = (f"{'method':<20} {'horizon':>7} {'windows':>7} {'ADE m':>7} {'FDE m':>7} "
            f"{f'miss@{miss_threshold_m:g}m':>8} {f'INFER top-{top_k} m':>14}")
    lines = [head, "-" * len(head)]
    for name, rows in results.items():
        for r in rows:
            lines.append(f"{name:<20} {r.horizon_s:>6g}s {r.windows:>7d} {num(r.ade_m):>7} {num(r.fde_m):>7} "
                         f"{num(r.miss_rate):>8} {num(r.infer_topk_m):>14}")
    return "\n".join(lines)


def format_ratio_line(results: dict[str, list[HorizonMetrics]], model: str = "convlstm-enet") -> str:
    """The model's ADE and FDE per horizon divided by the strongest baseline's.

    The strongest baseline is the row without the model's name prefix that has the lowest
    ADE at the last horizon.

    Args:
        results: ``{method: [HorizonMetrics per horizon]}``.
        model: the model's row name (rows starting with it are not baselines).

    Returns:
        ``"model / strongest baseline (name): 1s ADE r× FDE r×, …"``, or ``""`` when the model
        or every baseline is absent.
    """
    base = {k: v for k, v in results.items() if not k.startswith(model)}
    if model not in results or not base:
        return ""
    best = min(base, key=lambda k: base[k][-1].ade_m if np.isfinite(base[k][-1].ade_m) else np.inf)
    parts = [f"{m.horizon_s:g}s ADE {m.ade_m / b.ade_m:.3f}x FDE {m.fde_m / b.fde_m:.3f}x"
             for m, b in zip(results[model], base[best])]
    return f"{model} / strongest baseline ({best}): " + ", ".join(parts)


def metrics_json(results: dict[str, list[HorizonMetrics]], **meta: Any) -> str:
    """The table as JSON: ``{"meta": {...}, "methods": {name: [row, …]}}``.

    Args:
        results: ``{method: [HorizonMetrics per horizon]}``.
        meta: JSON-serialisable facts stored under ``"meta"`` (checkpoint, windows, …).

    Returns:
        The JSON text, indented, ending in a newline.
    """
    return json.dumps({"meta": meta, "methods": {k: [r.to_dict() for r in v] for k, v in results.items()}},
                      indent=2) + "\n"


def summarise_best_of_k(
    errors_m: np.ndarray,
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0),
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
    miss_threshold_m: float = 2.0,
) -> list[HorizonMetrics]:
    """Errors of k candidates → one row per horizon: minADE, minFDE and the miss rate of minFDE.

    At each horizon the best candidate is the one with the lowest error there (the Argoverse
    way); minADE is that candidate's ADE up to the horizon, minFDE its error at it.

    Args:
        errors_m: (W, k, F) float errors of each candidate, metres.
        horizons_s: horizons, seconds (each a whole number of frames).
        frame_rate_hz: frame rate of the windows, Hz.
        miss_threshold_m: a window whose FDE at a horizon exceeds this is a miss, metres.

    Returns:
        One :class:`HorizonMetrics` per horizon (``infer_topk_m`` None).

    Raises:
        BevappsError: ``errors_m`` not 3-dimensional, or a horizon that does not fit.
    """
    e = np.asarray(errors_m, np.float64)
    if e.ndim != 3:
        raise BevappsError(f"errors_m must be (W, k, F), got {e.shape}")
    rows = []
    for h, k in zip(horizons_s, horizon_steps(tuple(horizons_s), frame_rate_hz, e.shape[2])):
        with np.errstate(invalid="ignore"), __import__("warnings").catch_warnings():
            __import__("warnings").simplefilter("ignore", RuntimeWarning)
            final = np.where(np.isnan(e[:, :, k - 1]), np.inf, e[:, :, k - 1])
            best = np.argmin(final, axis=1) if e.size else np.zeros(0, np.int64)
            rows_w = np.arange(len(e))
            ade_w = np.nanmean(e[rows_w, best, :k], axis=1) if e.size else np.zeros(0)
            fde_w = e[rows_w, best, k - 1] if e.size else np.zeros(0)
        counted = np.isfinite(fde_w)
        miss = float((fde_w[counted] > miss_threshold_m).mean()) if counted.any() else float("nan")
        rows.append(HorizonMetrics(float(h), int(counted.sum()), _mean_windows(ade_w), _mean_windows(fde_w), miss))
    return rows


def turning_windows(
    history_xz_m: np.ndarray, future_xz_m: np.ndarray, *, min_angle_deg: float = 15.0,
    min_speed_mps: float = 1.7, frames: int = 3, frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
) -> np.ndarray:
    """Which windows turn.

    The heading at the last observed frame is the direction of its displacement over the
    last ``frames`` observed frames, the heading at the end of the future that over the
    last ``frames`` future frames; both need a speed above ``min_speed_mps`` over those
    frames, and a window turns where they differ by at least ``min_angle_deg``.

    Args:
        history_xz_m: (W, T, 2) float observed centres, metres (one camera frame).
        future_xz_m: (W, F, 2) float true future centres, metres (same frame).
        min_angle_deg: the smallest heading change of a turn, degrees.
        min_speed_mps: the slowest speed whose heading counts, m/s.
        frames: frames over which each heading is taken.
        frame_rate_hz: frame rate, Hz.

    Returns:
        (W,) bool.

    Raises:
        BevappsError: inputs not (W, T, 2) and (W, F, 2) with T, F > ``frames``.
    """
    h = np.asarray(history_xz_m, np.float64)
    f = np.asarray(future_xz_m, np.float64)
    if h.ndim != 3 or f.ndim != 3 or h.shape[0] != f.shape[0] or min(h.shape[1], f.shape[1]) <= frames:
        raise BevappsError(f"history and future must be (W, T, 2), (W, F, 2) with T, F > {frames}; "
                           f"got {h.shape}, {f.shape}")
    d0 = h[:, -1] - h[:, -1 - frames]
    d1 = f[:, -1] - f[:, -1 - frames]
    min_len = min_speed_mps * frames / frame_rate_hz
    with np.errstate(invalid="ignore"):
        fast = (np.linalg.norm(d0, axis=-1) > min_len) & (np.linalg.norm(d1, axis=-1) > min_len)
        ang = np.abs(np.angle(np.exp(1j * (np.arctan2(d1[:, 1], d1[:, 0]) - np.arctan2(d0[:, 1], d0[:, 0])))))
    return fast & (np.degrees(ang) >= min_angle_deg)
