"""Forecasting windows as the online path delivers them, for training on the tracker's output.

The packaged forecaster learned from windows of ground-truth tracks; users forecast from the
tracker's (``bevapps forecast``, the demo). :func:`online_window_cache` makes training windows
of what users get: it runs the online path (:func:`bevapps.forecasting.run.forecast_sequence`:
source → tracker preset → forecaster inputs at every ``every``-th frame) with a forecaster that
keeps the model's inputs of every tracked target, ties each target to its labelled vehicle as
``eval-forecast --online`` does (:mod:`bevapps.forecasting.online_eval`: an optimal assignment at
2 m, the vehicle labelled over all 40 frames and on the grid over all of them as scored, or over
the observed ones, the training rule) and keeps a window of the
tracker's channels and history with the **labelled** future (moved into the camera frame of
the forecast frame with the ego poses). The result is a
:class:`forecast.train.cached.WindowCache`, what ``train-forecast-residual`` trains on.

:func:`conditioned_windows` then gives the network's view of those windows under a
:class:`forecast.network.conditioning.HistoryConditioning`: the fitted history, and only the windows the
network forecasts (the stationary gate hands the others to the least-squares line).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bevapps.choices import FORECAST_SOURCES
from bevapps.forecasting.online_eval import OnlineEvalConfig, ground_truth_centres, tie_records, window_truth
from bevapps.forecasting.run import ForecastRunConfig, forecast_sequence
from bevapps.forecasting.forecasters import ForecastBatch, ModelForecaster
from bevapps.kitti import KittiTracking, normalise_sequence
from bevapps.sequence_source import SequenceSource
from bevcore.errors import BevappsError
from forecast.network.steps import prepare

__all__ = ["OnlineWindows", "conditioned_windows", "online_split_cache", "online_window_cache"]


class _InputRecorder:
    """A forecaster that keeps the model's prepared inputs of every call and forecasts the
    least-squares line (the tracker does not depend on the forecasts)."""

    needs_channels = True
    name = "input-recorder"

    def __init__(self, forecaster: ModelForecaster) -> None:
        self.model = forecaster.model
        self.adapter = forecaster.adapter
        self.history_frames = forecaster.history_frames
        self.grid = forecaster.grid
        self.prepared: list[Any] = []
        self.past: list[np.ndarray] = []

    def predict(self, channels: np.ndarray | None, past_xz_m: np.ndarray, steps: int) -> ForecastBatch:
        import torch

        from forecast.baselines import least_squares_velocity

        if channels is None:
            raise BevappsError("the input recorder needs the adapter's channels")
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(channels, np.float32))
            b, t = x.shape[:2]
            self.prepared.append(prepare(self.model, x.flatten(0, 1)).unflatten(0, (b, t)).to(torch.float16))
        self.past.append(np.asarray(past_xz_m, np.float64))
        return ForecastBatch(np.asarray(least_squares_velocity(past_xz_m, steps), np.float64))


@dataclass(frozen=True, eq=False)
class OnlineWindows:
    """The windows of :func:`online_window_cache`: ``cache`` (a
    :class:`forecast.train.cached.WindowCache`: prepared channels, the tracker's observed centres,
    the labelled future), ``keys`` ``(sequence, frame t, gt id)`` per window, ``forecasts`` the
    targets forecast and ``tied`` those tied to a labelled vehicle (before the window rules)."""

    cache: Any
    keys: list[tuple[str, int, int]]
    forecasts: int
    tied: int


def online_window_cache(dataset: SequenceSource, seqs: list[str] | tuple[str, ...], source: str,
                        forecaster: ModelForecaster, *, track_config: Any = None, layout_model: Any = None,
                        config: OnlineEvalConfig | None = None, progress: bool = False) -> OnlineWindows:
    """The online path's windows of ``seqs``, tied to their labelled vehicles (module doc).

    Args:
        dataset: a KITTI root or any :class:`~bevapps.sequence_source.SequenceSource`, with labels (and
            ego poses where it has them).
        seqs: the sequences.
        source: ``"labels"``, ``"detections"`` or ``"monolayout"``.
        forecaster: the model forecaster whose ``prepare`` makes the cached frames (its grid,
            adapter and history length are the windows').
        track_config: the tracker preset; None = the source's default (as ``bevapps forecast``).
        layout_model: the layout network, for ``"monolayout"``.
        config: the window rules and cadence (``every``: a window every K frames;
            ``observed_only``: the vehicle on the grid over the observed frames only, the
            training rule, since a car that drives off the grid within the 3 s is forecast for
            users too; default: over all 40 frames, the rule of ``eval-forecast --online``).
        progress: progress bars.

    Returns:
        The :class:`OnlineWindows` (its cache may hold no window).

    Raises:
        BevappsError: an unknown source, ``"monolayout"`` without a layout model, or a forecaster
            that is not the model.
    """
    import torch

    from bevapps.tracking_run import layouts_from_images
    from forecast.train.cached import WindowCache

    cfg = config or OnlineEvalConfig()
    if source not in FORECAST_SOURCES:
        raise BevappsError(f"unknown source {source!r}; valid sources: {', '.join(FORECAST_SOURCES)}")
    if not isinstance(forecaster, ModelForecaster):
        raise BevappsError("online_window_cache needs the model forecaster (its inputs are what is cached)")
    if source == "monolayout" and layout_model is None:
        raise BevappsError("source 'monolayout' needs a layout model (layout_model)")
    run = ForecastRunConfig(history_frames=cfg.history_frames, steps=cfg.future_frames, every=cfg.every)
    cam_h = float(forecaster.adapter.camera_height_m)
    prepared, past, fut, names, keys = [], [], [], [], []
    n_forecasts = n_tied = 0
    for seq in (normalise_sequence(s) for s in seqs):
        rec = _InputRecorder(forecaster)
        layouts = layouts_from_images(dataset, seq, layout_model, progress=progress) if source == "monolayout" \
            else None
        result = forecast_sequence(dataset, seq, source, rec, track_config=track_config, run=run, layouts=layouts,
                                   progress=progress)
        if not result.forecasts:
            continue
        rows_prepared, rows_past = torch.cat(rec.prepared), np.concatenate(rec.past)
        if len(rows_past) != len(result.forecasts):
            raise BevappsError(f"sequence {seq}: {len(rows_past)} recorded inputs for {len(result.forecasts)} forecasts")
        for i, r in enumerate(result.forecasts):
            r["_row"] = i
        gt_ids, gt_xz = ground_truth_centres(dataset, seq, result.num_frames, cfg.vehicle_types)
        ties, untied = tie_records(result.forecasts, gt_xz, cfg.gate_m)
        n_forecasts += len(result.forecasts)
        n_tied += len(result.forecasts) - untied
        poses = dataset.poses(seq) if result.ego_compensated else None
        for (t, row), r in sorted(ties.items()):
            status, xz = window_truth(gt_xz, row, t, poses, cfg, forecaster.grid, cam_h, cfg.observed_only)
            if status != "ok":
                continue
            prepared.append(rows_prepared[r["_row"]])
            past.append(rows_past[r["_row"]])
            fut.append(xz[cfg.history_frames:])
            names.append(seq)
            keys.append((seq, int(t), int(gt_ids[row])))
    h, f = cfg.history_frames, cfg.future_frames
    if prepared:
        cache = WindowCache(torch.stack(prepared), torch.from_numpy(np.stack(past)).float(),
                            torch.from_numpy(np.stack(fut)).float(), names)
    else:
        n = forecaster.model.config.grid_size // forecaster.model.config.input_pool
        cache = WindowCache(torch.zeros((0, h, 5, n, n), dtype=torch.float16), torch.zeros((0, h, 2)),
                            torch.zeros((0, f, 2)), [])
    return OnlineWindows(cache, keys, n_forecasts, n_tied)


def conditioned_windows(cache: Any, conditioning: Any, frame_rate_hz: float) -> Any:
    """The windows the network forecasts under ``conditioning``, with the history it is given.

    Args:
        cache: a :class:`forecast.train.cached.WindowCache` of observed (tracker) histories.
        conditioning: a :class:`forecast.network.conditioning.HistoryConditioning`.
        frame_rate_hz: the windows' frame rate, Hz.

    Returns:
        A :class:`~forecast.train.cached.WindowCache` of the windows at or above the stationary
        gate's speed, their history replaced by the fitted one (``fit_order``; None keeps it).
    """
    import torch

    from forecast.network.conditioning import fitted_history, least_squares_speed_mps
    from forecast.train.cached import WindowCache

    hist = cache.history_xz_m.numpy().astype(np.float64)
    if not len(hist):
        return cache
    keep = np.flatnonzero(least_squares_speed_mps(hist, frame_rate_hz) >= conditioning.stationary_mps)
    fitted = hist if conditioning.fit_order is None else fitted_history(hist, conditioning.fit_order)
    idx = torch.from_numpy(keep)
    return WindowCache(cache.prepared[idx], torch.from_numpy(fitted[keep]).float(), cache.future_xz_m[idx],
                       [cache.sequence[i] for i in keep])


def online_split_cache(dataset: KittiTracking, seqs: list[str] | tuple[str, ...], sources: tuple[str, ...],
                       forecaster: ModelForecaster, every: int = 1, observed_only: bool = True,
                       progress: bool = False) -> Any:
    """One split's online windows of every source the root has, in one cache (``cache-forecast --online``).

    Args:
        dataset: the split's root.
        seqs: its sequences.
        sources: ``"labels"`` and / or ``"detections"``; a source the root has no files of is skipped
            (a synthetic root has no detections).
        forecaster: the model forecaster whose inputs are cached.
        every: a window at every ``every``-th frame.
        observed_only: the grid rule of the training windows (:func:`online_window_cache`; default).
        progress: progress bars.

    Returns:
        The :class:`forecast.train.cached.WindowCache` of the sources' windows, one after the other.

    Raises:
        BevappsError: the root has none of ``sources``.
    """
    import torch

    from forecast.train.cached import WindowCache

    have = [s for s in sources if s != "detections" or all(dataset.detections_path(q).is_file() for q in seqs)]
    if not have:
        raise BevappsError(f"{dataset.base}: has no files of the source(s) {', '.join(sources)}")
    config = OnlineEvalConfig(history_frames=forecaster.history_frames, every=every, observed_only=observed_only)
    parts = [online_window_cache(dataset, seqs, s, forecaster, config=config, progress=progress).cache for s in have]
    for s, c in zip(have, parts):
        print(f"{dataset.base}: {s}: {len(c)} online windows", flush=True)
    return WindowCache(torch.cat([c.prepared for c in parts]), torch.cat([c.history_xz_m for c in parts]),
                       torch.cat([c.future_xz_m for c in parts]), [q for c in parts for q in c.sequence])
