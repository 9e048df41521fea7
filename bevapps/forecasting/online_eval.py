"""The online forecasts scored where users are (``bevapps eval-forecast --online SOURCE``).

:func:`evaluate_online` runs the path of ``bevapps forecast``
(:func:`bevapps.forecasting.run.forecast_sequence`, a forecast at every frame) on each sequence,
once per forecaster: the tracker is deterministic, so every method forecasts the same tracks.
Each forecast made at frame ``t`` is tied to a ground-truth vehicle (``Car``, ``Van``,
``Truck``) of frame ``t``: an optimal assignment (``scipy.optimize.linear_sum_assignment``)
of the reported track centres to the labelled centres, gated at ``gate_m`` (2 m). The truth
of a tie is that vehicle's labelled centres at ``t − 9 … t + 30``, moved into the camera frame
of ``t`` with the ego poses (:func:`forecast.inputs.grids.ground_transforms`,
:func:`forecast.inputs.grids.transform_points_xz`), as the forecasts are; a root without poses is not
compensated (each label stays in its own camera frame, as the forecasts' history does then).

A window ``(sequence, t, gt id)`` counts only where the vehicle is labelled at every one of
the 40 frames and stays on the grid (:meth:`layout.grid.BevGrid.contains`) over all of them,
and only where every method made a forecast tied to it: the methods are scored on the same
windows. Kinds come from the truth: ``stationary`` (speed over the observed second,
``|p_t − p_{t−9}| / 0.9 s``, below 0.5 m/s), ``turning``
(:func:`forecast.evaluation.metrics.turning_windows`: a heading change of 15° or more) and ``straight``
(the rest).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from bevapps.choices import FORECAST_SOURCES
from bevapps.forecasting.run import ForecastRunConfig, forecast_sequence
from bevapps.kitti import normalise_sequence
from bevapps.sequence_source import SequenceSource
from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError
from forecast.inputs.grids import ground_transforms, transform_points_xz
from forecast.evaluation.metrics import (HorizonMetrics, displacement_errors, summarise_errors,
                              turning_windows)
from layout.grid import BevGrid
from tracking.classes import VEHICLE_CLASSES

__all__ = [
    "KINDS",
    "ONLINE_BASELINES",
    "OnlineEvalConfig",
    "OnlineEvalResult",
    "evaluate_online",
    "ground_truth_centres",
    "online_forecasters",
    "tie_records",
    "window_truth",
]

#: The baselines ``eval-forecast --online`` runs beside the model (:data:`bevapps.forecasting.forecasters.FORECAST_METHODS`).
ONLINE_BASELINES = ("ctrv", "cv-least-squares", "constant-velocity")
#: The kinds of window, from the ground truth; they partition the windows.
KINDS = ("stationary", "straight", "turning")


@dataclass(frozen=True)
class OnlineEvalConfig:
    """history_frames / future_frames: a window's observed and forecast frames (1 s + 3 s at
    10 Hz); gate_m: the farthest a forecast's centre may lie from its ground-truth vehicle's
    at frame t, metres; stationary_mps: below this speed over the observed second a window is
    stationary, m/s; frame_rate_hz: the sequences' frame rate; horizons_s: the metric
    horizons, seconds; vehicle_types: the KITTI types a forecast can be tied to; every: forecast
    at frames 0, K, 2K, … (1: every frame, the default; the demo forecasts once a second);
    observed_only: a window needs its vehicle on the grid over the observed frames only, not
    over the future too (``eval-forecast --online --leaving-grid``; :func:`window_truth`)."""

    history_frames: int = 10
    future_frames: int = 30
    gate_m: float = 2.0
    stationary_mps: float = 0.5
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0)
    vehicle_types: tuple[str, ...] = VEHICLE_CLASSES
    every: int = 1
    observed_only: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.every, bool) or not isinstance(self.every, (int, np.integer)) or self.every < 1:
            raise BevappsError(f"every must be a positive integer, got {self.every!r}")
        for name in ("history_frames", "future_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2:
                raise BevappsError(f"{name} must be an integer >= 2, got {v!r}")
        for name in ("gate_m", "stationary_mps", "frame_rate_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise BevappsError(f"{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True, eq=False)
class OnlineEvalResult:
    """The scored windows of :func:`evaluate_online` (W windows, H observed, F future frames).

    keys: W ``(sequence, frame t, gt id)``, ordered by sequence, frame, id; kind: (W,) str,
    one of :data:`KINDS`; gt_history_xz_m: (W, H, 2) the vehicle's true centres at
    ``t − H + 1 … t`` and gt_future_xz_m: (W, F, 2) at ``t + 1 … t + F``, metres in the
    camera frame of ``t``; predictions_xz_m: ``{method: (W, F, 2)}`` metres, same frame (the
    most likely future); track_ids: ``{method: (W,) int64}`` the track each forecast came from;
    centres_xz_m: ``{method: (W, 2)}`` the tracked centre at ``t``; modes: ``{method: ((W, K, F,
    2) trajectories, (W, K) probabilities)}`` (K = 1 for a method with one future). Counts:
    forecasts and unmatched (tied to no vehicle) ``{method: int}``; over the distinct
    ``(sequence, t, gt id)`` any method tied: dropped_missing (the vehicle unlabelled at a
    frame of ``t − H + 1 … t + F``, or those frames past the sequence), dropped_off_grid
    (off the grid at one of them), dropped_not_common (valid, but not every method tied a
    forecast to it). ego_compensated: ``{sequence: bool}``; seconds: ``{method: float}``,
    the online runs' time.
    """

    source: str
    sequences: tuple[str, ...]
    methods: tuple[str, ...]
    config: OnlineEvalConfig
    keys: list[tuple[str, int, int]]
    kind: np.ndarray
    gt_history_xz_m: np.ndarray
    gt_future_xz_m: np.ndarray
    predictions_xz_m: dict[str, np.ndarray]
    track_ids: dict[str, np.ndarray]
    centres_xz_m: dict[str, np.ndarray] = field(default_factory=dict)
    modes: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    forecasts: dict[str, int] = field(default_factory=dict)
    unmatched: dict[str, int] = field(default_factory=dict)
    dropped_missing: int = 0
    dropped_off_grid: int = 0
    dropped_not_common: int = 0
    ego_compensated: dict[str, bool] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def num_windows(self) -> int:
        return len(self.keys)

    def subsets(self) -> dict[str, np.ndarray]:
        """``{"all", "stationary", "straight", "turning"}`` → (n,) int64 window indices."""
        out = {"all": np.arange(self.num_windows)}
        out.update({k: np.flatnonzero(self.kind == k) for k in KINDS})
        return out

    def metrics(self, windows: np.ndarray | None = None,
                miss_threshold_m: float = 2.0) -> dict[str, list[HorizonMetrics]]:
        """ADE / FDE / miss rate per method and horizon on some windows.

        Args:
            windows: (n,) int indices into the windows; None = all.
            miss_threshold_m: a window whose FDE at a horizon exceeds this is a miss, metres.

        Returns:
            ``{method: [HorizonMetrics per horizon]}`` (:func:`forecast.evaluation.metrics.summarise_errors`).
        """
        idx = np.arange(self.num_windows) if windows is None else np.asarray(windows, np.int64)
        truth = self.gt_future_xz_m[idx]
        return {m: summarise_errors(displacement_errors(self.predictions_xz_m[m][idx], truth),
                                    self.config.horizons_s, self.config.frame_rate_hz, miss_threshold_m)
                for m in self.methods}

    def mode_metrics(self, windows: np.ndarray | None = None,
                     miss_threshold_m: float = 2.0) -> dict[str, dict[str, float]]:
        """The K-mode figures at the last horizon of every method with more than one mode.

        Args:
            windows: (n,) int indices into the windows; None = all.
            miss_threshold_m: a window whose best mode ends farther than this is a miss, metres.

        Returns:
            ``{method: {"k", "windows", "ade_m", "fde_m", "miss_rate", "min_ade_m", "min_fde_m",
            "min_miss_rate", "brier_min_fde_m"}}``: the most likely future's ADE, FDE and miss
            rate beside the best mode's (:func:`forecast.evaluation.modes.mode_errors`, the Argoverse way),
            and brier-minFDE (minFDE + (1 − p)²).
        """
        from forecast.evaluation.modes import mode_errors

        idx = np.arange(self.num_windows) if windows is None else np.asarray(windows, np.int64)
        truth = self.gt_future_xz_m[idx]
        out = {}
        for m in self.methods:
            paths, probs = self.modes.get(m, (np.zeros((0, 1)), np.zeros((0, 1))))
            if paths.ndim != 4 or paths.shape[1] < 2 or not len(idx):
                continue
            e = mode_errors(paths[idx], probs[idx], truth)
            top = np.linalg.norm(self.predictions_xz_m[m][idx] - truth, axis=-1)
            out[m] = {"k": int(paths.shape[1]), "windows": int(len(idx)), "ade_m": float(top.mean()),
                      "fde_m": float(top[:, -1].mean()), "miss_rate": float((top[:, -1] > miss_threshold_m).mean()),
                      "min_ade_m": float(e["min_ade_m"].mean()), "min_fde_m": float(e["min_fde_m"].mean()),
                      "min_miss_rate": float((e["min_fde_m"] > miss_threshold_m).mean()),
                      "brier_min_fde_m": float((e["min_fde_m"] + (1 - e["p_best"]) ** 2).mean())}
        return out


def online_forecasters(checkpoint: Any = None, device: str = "cpu") -> dict[str, Any]:
    """The model and :data:`ONLINE_BASELINES`, by name (:func:`bevapps.forecasting.forecasters.make_forecaster`).

    Args:
        checkpoint: the model's weights file; None = the packaged weights.
        device: the torch device of the model.

    Returns:
        ``{"model": ModelForecaster, "ctrv": …, "cv-least-squares": …, "constant-velocity": …}``.
    """
    from bevapps.forecasting.forecasters import make_forecaster

    return {"model": make_forecaster("model", checkpoint, device),
            **{name: make_forecaster(name) for name in ONLINE_BASELINES}}


# -- ground truth and ties ------------------------------------------------------------------------


def ground_truth_centres(dataset: SequenceSource, seq: str, num_frames: int,
                  types: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The labelled vehicles' centres of a sequence, frame by frame.

    Args:
        dataset: the root with the sequence's labels.
        seq: the sequence.
        num_frames: frames of the sequence (T).
        types: the KITTI types kept.

    Returns:
        ``(ids, xz)``: (G,) int64 ids and (G, T, 2) float64 centres, metres (NaN = unlabelled).
    """
    labels = dataset.labels(seq).of_types(types)
    labels = labels[labels.frame < num_frames]
    ids = np.unique(labels.track_id)
    xz = np.full((len(ids), num_frames, 2), np.nan)
    xz[np.searchsorted(ids, labels.track_id), labels.frame] = labels.centre_xz_m
    return ids, xz


def tie_records(records: list[dict], gt_xz: np.ndarray, gate_m: float) -> tuple[dict[tuple[int, int], dict], int]:
    """Each forecast record tied to a labelled vehicle by an optimal assignment per frame.

    Args:
        records: the online path's records (``"frame"``, ``"centre_xz_m"``).
        gt_xz: (G, T, 2) labelled centres (:func:`ground_truth_centres`).
        gate_m: the farthest a tie may be, metres.

    Returns:
        ``({(frame, gt row): record}, untied count)``.
    """
    by_frame: dict[int, list[dict]] = {}
    for r in records:
        by_frame.setdefault(int(r["frame"]), []).append(r)
    tied, unmatched = {}, 0
    for t, recs in by_frame.items():
        rows = np.flatnonzero(np.isfinite(gt_xz[:, t, 0])) if t < gt_xz.shape[1] else np.zeros(0, np.int64)
        if not len(rows):
            unmatched += len(recs)
            continue
        centres = np.array([r["centre_xz_m"] for r in recs], np.float64)
        d = np.linalg.norm(centres[:, None] - gt_xz[rows, t][None], axis=-1)
        ri, gi = linear_sum_assignment(np.where(d <= gate_m, d, 1e9))
        ok = d[ri, gi] <= gate_m
        tied.update({(t, int(rows[g])): recs[r] for r, g in zip(ri[ok], gi[ok])})
        unmatched += len(recs) - int(ok.sum())
    return tied, unmatched


def window_truth(gt_xz: np.ndarray, row: int, t: int, poses: np.ndarray | None, cfg: OnlineEvalConfig,
                  grid: BevGrid, camera_height_m: float, observed_only: bool = False) -> tuple[str, np.ndarray | None]:
    """A window's labelled centres in the camera frame of ``t``, if the window counts.

    Args:
        gt_xz: (G, T, 2) labelled centres (:func:`ground_truth_centres`).
        row: the vehicle's row.
        t: the forecast frame.
        poses: (T, 4, 4) ego poses, or None (no compensation).
        cfg: the window lengths.
        grid: the BEV grid every centre must lie on.
        camera_height_m: the ground plane below the camera, metres.
        observed_only: the grid rule over the observed frames only (the training windows of
            the online path: a car that drives off the grid within 3 s is forecast for users
            too) instead of over all of them (the scored windows).

    Returns:
        ``("ok", (H + F, 2) centres in the camera frame of t)``, or ``("missing" | "off-grid", None)``.
    """
    frames = np.arange(t - cfg.history_frames + 1, t + cfg.future_frames + 1)
    if frames[0] < 0 or frames[-1] >= gt_xz.shape[1] or np.isnan(gt_xz[row, frames]).any():
        return "missing", None
    xz = gt_xz[row, frames]
    if poses is not None:
        xz = transform_points_xz(ground_transforms(poses, frames, t), xz[:, None, :], camera_height_m)[:, 0]
    if not grid.contains(xz[:cfg.history_frames] if observed_only else xz).all():
        return "off-grid", None
    return "ok", xz


def _common(name: str, values: dict[str, Any]) -> Any:
    """The one value every forecaster shares, or an error naming them."""
    if len(set(values.values())) != 1:
        raise BevappsError(f"the forecasters differ in {name} ({values}); every method must see the same tracks")
    return next(iter(values.values()))


# -- the evaluation -------------------------------------------------------------------------------


def _run_methods(dataset: SequenceSource, seq: str, source: str, forecasters: dict[str, Any], track_config: Any,
                 run: ForecastRunConfig, layouts: Any, progress: bool, seconds: dict[str, float],
                 given: Mapping[str, Any]) -> dict[str, Any]:
    """``{method: ForecastRunResult}`` of one sequence (``given`` ones as they are); adds each
    run's time to ``seconds``."""
    out = {}
    for name, forecaster in forecasters.items():
        if name in given:
            out[name] = given[name]
            seconds[name] = seconds.get(name, 0.0) + given[name].seconds
            continue
        t0 = time.perf_counter()
        out[name] = forecast_sequence(dataset, seq, source, forecaster, track_config=track_config, run=run,
                                      layouts=layouts, progress=progress)
        seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
    return out


@dataclass
class _Windows:
    """What :func:`evaluate_online` gathers over the sequences."""

    methods: tuple[str, ...]
    keys: list[tuple[str, int, int]] = field(default_factory=list)
    truth: list[np.ndarray] = field(default_factory=list)
    pred: dict[str, list[np.ndarray]] = field(default_factory=dict)
    ids: dict[str, list[int]] = field(default_factory=dict)
    centres: dict[str, list[np.ndarray]] = field(default_factory=dict)
    modes: dict[str, list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    forecasts: dict[str, int] = field(default_factory=dict)
    unmatched: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=lambda: {"missing": 0, "off-grid": 0, "not-common": 0})

    def add_sequence(self, seq: str, runs: dict[str, Any], gt_ids: np.ndarray, gt_xz: np.ndarray,
                     poses: np.ndarray | None, cfg: OnlineEvalConfig, grid: BevGrid, camera_height_m: float) -> None:
        """Tie one sequence's forecasts (``runs``: ``{method: ForecastRunResult}``) and keep its windows."""
        ties = {}
        for m, r in runs.items():
            ties[m], unmatched = tie_records(r.forecasts, gt_xz, cfg.gate_m)
            self.forecasts[m] = self.forecasts.get(m, 0) + len(r.forecasts)
            self.unmatched[m] = self.unmatched.get(m, 0) + unmatched
        for t, row in sorted(set().union(*(set(v) for v in ties.values()))):
            status, xz = window_truth(gt_xz, row, t, poses, cfg, grid, camera_height_m, cfg.observed_only)
            if status == "ok" and not all((t, row) in ties[m] for m in self.methods):
                status = "not-common"
            if status != "ok":
                self.dropped[status] += 1
                continue
            self.keys.append((seq, int(t), int(gt_ids[row])))
            self.truth.append(xz)
            for m in self.methods:
                rec = ties[m][(t, row)]
                self.pred.setdefault(m, []).append(np.asarray(rec["future_xz_m"], np.float64))
                self.ids.setdefault(m, []).append(int(rec["track_id"]))
                self.centres.setdefault(m, []).append(np.asarray(rec["centre_xz_m"], np.float64))
                self.modes.setdefault(m, []).append(_record_modes(rec))


def _record_modes(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """A record's ``((K, F, 2) trajectories, (K,) probabilities)``; one mode without ``"modes"``."""
    modes = record.get("modes")
    if not modes:
        return np.asarray(record["future_xz_m"], np.float64)[None], np.ones(1)
    return (np.asarray([m["future_xz_m"] for m in modes], np.float64),
            np.asarray([m["p"] for m in modes], np.float64))


def _stack_modes(modes: list[tuple[np.ndarray, np.ndarray]], f: int) -> tuple[np.ndarray, np.ndarray]:
    """(W, K, F, 2) and (W, K) of one method's windows (K the most any has; fewer repeat mode 0 at p 0)."""
    if not modes:
        return np.zeros((0, 1, f, 2)), np.zeros((0, 1))
    k = max(len(p) for _, p in modes)
    paths = np.stack([np.concatenate([m, np.repeat(m[:1], k - len(m), 0)]) for m, _ in modes])
    probs = np.stack([np.concatenate([p, np.zeros(k - len(p))]) for _, p in modes])
    return paths, probs


def _kinds(hist: np.ndarray, fut: np.ndarray, cfg: OnlineEvalConfig) -> np.ndarray:
    """(W,) str kind of each window from its true (W, H, 2) history and (W, F, 2) future."""
    speed = np.linalg.norm(hist[:, -1] - hist[:, 0], axis=-1) * cfg.frame_rate_hz / (cfg.history_frames - 1)
    stationary = speed < cfg.stationary_mps
    turning = turning_windows(hist, fut, frame_rate_hz=cfg.frame_rate_hz) & ~stationary if len(hist) \
        else np.zeros(0, bool)
    return np.where(stationary, "stationary", np.where(turning, "turning", "straight")).astype(str)


def _checked_forecasters(forecasters: dict[str, Any], cfg: OnlineEvalConfig) -> tuple[BevGrid, float]:
    """The grid and camera height every forecaster shares."""
    if not forecasters:
        raise BevappsError("forecasters is empty: give at least one method")
    grid = _common("grid", {m: getattr(f, "grid", None) or BevGrid() for m, f in forecasters.items()})
    cam_h = _common("camera height", {m: float(f.adapter.camera_height_m) for m, f in forecasters.items()})
    history = _common("history", {m: int(getattr(f, "history_frames", 10)) for m, f in forecasters.items()})
    if history != cfg.history_frames:
        raise BevappsError(f"the forecasters observe {history} frames, history_frames is {cfg.history_frames}")
    return grid, cam_h


def evaluate_online(
    dataset: SequenceSource,
    seqs: list[str] | tuple[str, ...],
    source: str,
    forecasters: dict[str, Any],
    *,
    track_config: Any = None,
    layout_model: Any = None,
    config: OnlineEvalConfig | None = None,
    progress: bool = False,
    given: Mapping[str, Mapping[str, Any]] | None = None,
) -> OnlineEvalResult:
    """Run every forecaster online on ``seqs`` and score them on the same ground-truth windows.

    Args:
        dataset: a KITTI root or any :class:`~bevapps.sequence_source.SequenceSource` (labels and, where
            it has them, ego poses).
        seqs: the sequences (``"0"`` or ``"0000"`` …), each at most once.
        source: ``"labels"``, ``"detections"`` or ``"monolayout"`` (:data:`bevapps.choices.FORECAST_SOURCES`).
        forecasters: ``{method name: forecaster}`` (:func:`online_forecasters`,
            :func:`bevapps.forecasting.forecasters.make_forecaster`); one run of each per sequence.
        track_config: the tracking preset (a ``TrackRunConfig``); None = ``"monolayout"``'s for
            that source, else ``"default"``'s (as :func:`bevapps.forecasting.run.forecast_sequence`).
        layout_model: the layout network for ``"monolayout"``: its layouts are predicted once per
            sequence and given to every method.
        config: windows, gate and kinds (:class:`OnlineEvalConfig`); None = the defaults.
        progress: progress bars (sequences, and each run's frames).
        given: ``{sequence: {method: ForecastRunResult}}`` runs already made (e.g. the demo's own,
            logged ones), with this ``source``, preset and ``config.every``: used instead of a new run.

    Returns:
        The :class:`OnlineEvalResult`: per-window truth, every method's forecasts, kinds and counts.

    Raises:
        BevappsError: an unknown ``source``, no forecasters, a sequence given twice,
            ``"monolayout"`` without a layout model or on another grid, or forecasters that
            differ in history, grid, camera height or ego compensation.
        InputFormatError: unreadable labels, poses or inputs (as ``forecast_sequence``).
    """
    from bevapps.tracking_run import layouts_from_images

    cfg = config or OnlineEvalConfig()
    if source not in FORECAST_SOURCES:
        raise BevappsError(f"unknown source {source!r}; valid sources: {', '.join(FORECAST_SOURCES)}")
    seqs = [normalise_sequence(s) for s in seqs]
    if len(set(seqs)) != len(seqs):
        raise BevappsError(f"seqs: a sequence is given twice ({', '.join(seqs)})")
    grid, cam_h = _checked_forecasters(forecasters, cfg)
    if source == "monolayout":
        if layout_model is None:
            raise BevappsError("source 'monolayout' needs a layout model (layout_model)")
        if layout_model.grid != grid:
            raise BevappsError(f"the layout model's grid {layout_model.grid} differs from the forecasters' {grid}")
    run = ForecastRunConfig(history_frames=cfg.history_frames, steps=cfg.future_frames, every=cfg.every)
    given = {normalise_sequence(k): v for k, v in (given or {}).items()}
    names = tuple(forecasters)
    acc = _Windows(names)
    seconds: dict[str, float] = {}
    ego: dict[str, bool] = {}
    for seq in tqdm(seqs, desc="eval-forecast --online", unit="seq", disable=not progress or None):
        layouts = layouts_from_images(dataset, seq, layout_model, progress=progress) if source == "monolayout" \
            else None
        runs = _run_methods(dataset, seq, source, forecasters, track_config, run, layouts, progress, seconds,
                            given.get(seq, {}))
        ego[seq] = _common(f"ego compensation on {seq}", {m: r.ego_compensated for m, r in runs.items()})
        gt_ids, gt_xz = ground_truth_centres(dataset, seq, next(iter(runs.values())).num_frames, cfg.vehicle_types)
        acc.add_sequence(seq, runs, gt_ids, gt_xz, dataset.poses(seq) if ego[seq] else None, cfg, grid, cam_h)
    h, f = cfg.history_frames, cfg.future_frames
    truth = np.stack(acc.truth) if acc.truth else np.zeros((0, h + f, 2))
    return OnlineEvalResult(
        source=source, sequences=tuple(seqs), methods=names, config=cfg, keys=acc.keys,
        kind=_kinds(truth[:, :h], truth[:, h:], cfg), gt_history_xz_m=truth[:, :h], gt_future_xz_m=truth[:, h:],
        predictions_xz_m={m: np.stack(acc.pred[m]) if acc.pred.get(m) else np.zeros((0, f, 2)) for m in names},
        centres_xz_m={m: np.stack(acc.centres[m]) if acc.centres.get(m) else np.zeros((0, 2)) for m in names},
        modes={m: _stack_modes(acc.modes.get(m, []), f) for m in names},
        track_ids={m: np.asarray(acc.ids.get(m, []), np.int64) for m in names},
        forecasts={m: acc.forecasts.get(m, 0) for m in names}, unmatched={m: acc.unmatched.get(m, 0) for m in names},
        dropped_missing=acc.dropped["missing"], dropped_off_grid=acc.dropped["off-grid"],
        dropped_not_common=acc.dropped["not-common"], ego_compensated=ego, seconds=seconds)
