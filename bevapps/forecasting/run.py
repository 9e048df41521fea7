"""Online forecasting: KITTI sequence → occupancy → tracks → adapter → forecaster → JSONL.

:func:`forecast_sequence` (what ``bevapps forecast`` runs) rasterises one sequence (or runs
the layout network on its images), tracks it frame by frame, and at every ``every``-th frame
forecasts 3 s for every confirmed track with at least 1 s of history, causally: the forecast
made at frame ``t`` uses frames ``t − 9 … t`` only, ego-compensated into frame ``t`` when the
root has poses. The history rule, the frames, the methods and the JSONL output
(``OUT/NNNN.jsonl``, one object per forecast, written through a temporary file and a rename)
are described in docs/forecasting.md ("Forecasting command").
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from bevapps.choices import FORECAST_SOURCES
from bevapps.forecasting.forecasters import (
    FORECAST_METHODS,
    BaselineForecaster,
    ForecastBatch,
    ModelForecaster,
    make_forecaster,
)
from bevapps.kitti import KittiTracking, normalise_sequence
from bevapps.forecasting.online import ForecastRunConfig, OnlineForecaster, TargetHistory
from bevapps.sequence_source import SequenceSource
from bevapps.sources import rasterise_sequence
from bevapps.tracking_run import RUN_PRESETS, TrackRunConfig, track_trails
from bevapps.viz import NullRecorder
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import check_output_file, publish, temp_file_beside
from layout.grid import BevGrid

__all__ = [
    "FORECAST_METHODS",
    "FORECAST_SOURCES",
    "BaselineForecaster",
    "ForecastBatch",
    "ForecastRunConfig",
    "ForecastRunResult",
    "ModelForecaster",
    "OnlineForecaster",
    "TargetHistory",
    "forecast_raster",
    "forecast_sequence",
    "make_forecaster",
]


@dataclass
class ForecastRunResult:
    """What one sequence gave. forecasts: the JSON records (dicts) in file order;
    skipped_short: (frame, track) pairs skipped for too little history, and
    skipped_targets the distinct ids among them; model_calls / forecast_seconds: batched
    forecaster calls and their total time; seconds: the whole loop (rasterisation and
    writing excluded)."""

    sequence: str
    num_frames: int
    forecasts: list[dict] = field(default_factory=list)
    skipped_short: int = 0
    skipped_targets: set[int] = field(default_factory=set)
    model_calls: int = 0
    forecast_seconds: float = 0.0
    seconds: float = 0.0
    ego_compensated: bool = False
    skipped_frames: list[int] = field(default_factory=list)
    path: Path | None = None

    @property
    def targets(self) -> int:
        return len({r["track_id"] for r in self.forecasts})

    @property
    def frames_per_s(self) -> float:
        return self.num_frames / max(self.seconds, 1e-9)


class _JsonlWriter:
    """Lines to ``path`` through a temporary file in the same folder, renamed on :meth:`commit`."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        check_output_file(self.path)  # not a folder, a link or a special file; its folder writable
        try:
            self.tmp = temp_file_beside(self.path)
        except OSError as exc:
            raise InputFormatError(f"cannot write the forecasts ({exc.strerror or exc})", self.path) from None
        self._f = open(self.tmp, "w", encoding="ascii", newline="\n")

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record, separators=(", ", ": ")) + "\n")

    def commit(self) -> Path:
        self._f.close()
        publish(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._f.close()
        self.tmp.unlink(missing_ok=True)


def forecast_raster(
    vehicle: np.ndarray,
    grid: BevGrid,
    forecaster: ModelForecaster | BaselineForecaster,
    *,
    sequence: str = "0000",
    poses: np.ndarray | None = None,
    road: np.ndarray | None = None,
    lane: np.ndarray | None = None,
    obstacles: np.ndarray | None = None,
    track_config: TrackRunConfig | None = None,
    run: ForecastRunConfig | None = None,
    out_path: str | os.PathLike | None = None,
    recorder: NullRecorder | None = None,
    frame_offset: int = 0,
    progress: str | None = None,
    on_frame: Callable[[int, list[dict]], None] | None = None,
) -> ForecastRunResult:
    """Track and forecast (T, N, N) occupancy online, frame by frame, as a live system would.

    Args:
        vehicle: (T, N, N) vehicle occupancy in [0, 1] on ``grid``; road, lane, obstacles:
            (T, N, N) layouts of the INFER channels, or None (zeros).
        grid, forecaster, sequence: the BEV grid, the forecaster, the sequence name in records.
        poses: (T, 4, 4) ``frame0_T_cam`` ego poses (ego compensation) or None.
        track_config, run: tracking and forecasting settings (defaults: ``default`` preset, every frame).
        out_path: write the forecasts there as JSONL (atomically, at the end) if given.
        recorder: log layouts, blobs, tracks (with trails) and forecasts at ``frame_offset + t``.
        progress: a progress-bar label, or None; on_frame: called as ``on_frame(t, records)``.

    Returns:
        The :class:`ForecastRunResult`: every forecast record, timings and skip counts.

    Raises:
        BevappsError: ``vehicle`` is not (T, N, N) on ``grid``.
    """
    vehicle = np.asarray(vehicle)
    if vehicle.ndim != 3 or vehicle.shape[1:] != grid.shape:
        raise BevappsError(f"vehicle occupancy must be (T, {grid.size}, {grid.size}), got {vehicle.shape}")
    for name, layer in (("road", road), ("lane", lane), ("obstacles", obstacles)):
        if layer is not None and np.shape(layer) != vehicle.shape:
            raise BevappsError(f"{name} layouts must be {vehicle.shape} like the vehicle occupancy, got "
                               f"{np.shape(layer)}")
    recorder = recorder or NullRecorder()
    online = OnlineForecaster(forecaster, grid, track_config, run, poses, sequence)
    result = ForecastRunResult(sequence, len(vehicle), ego_compensated=online.ego_compensated)
    writer = _JsonlWriter(Path(out_path)) if out_path is not None else None
    rate_hz = online.track_config.tracker.frame_rate_hz
    shown: set[int] = set()
    frames = range(len(vehicle))
    if progress:
        frames = tqdm(frames, desc=progress, unit="frame", leave=False, disable=None)
    t_start = time.perf_counter()
    try:
        for t in frames:
            records, tracked = online.update(t, vehicle[t], None if road is None else road[t],
                                             lane=None if lane is None else lane[t],
                                             obstacles=None if obstacles is None else obstacles[t])
            result.forecasts.extend(records)
            if writer is not None:
                for r in records:
                    writer.write(r)
            if on_frame is not None:
                on_frame(t, records)
            if recorder.enabled:
                f, ts = frame_offset + t, (frame_offset + t) / rate_hz
                if t == 0:  # a new sequence: an earlier one's forecasts go (within this one's frames)
                    recorder.clear_forecasts(f, ts)
                empty = np.zeros(grid.shape, np.float32)
                recorder.log_layout(f, ts, empty if road is None else road[t], online._layers[t]["vehicle"], grid)
                recorder.log_detections(f, ts, online.last_detections)
                recorder.log_tracks(f, ts, tracked, track_trails(online.tracker, tracked.track_id, poses, t))
                forecast_now = t % online.run.every == 0
                alive = set(int(i) for i in tracked.track_id.tolist())
                for r in records:
                    tid = r["track_id"]
                    recorder.log_forecast(f, ts, tid, online.last_trajectories[tid],
                                          modes=online.last_modes.get(tid), grid=grid)
                    shown.add(tid)
                gone = {tid for tid in shown if tid not in alive
                        or (forecast_now and tid not in online.last_trajectories)}
                for tid in sorted(gone):
                    recorder.clear_forecast(f, ts, tid)
                shown -= gone
                recorder.log_scalar("forecast/targets", f, ts, len(records))
        result.seconds = time.perf_counter() - t_start
        if writer is not None:
            result.path = writer.commit()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    result.skipped_short = online.skipped_short
    result.skipped_targets = online.skipped_targets
    result.model_calls = online.model_calls
    result.forecast_seconds = online.forecast_seconds
    result.skipped_frames = online.skipped_frames
    return result


def _bev_layers(dataset: SequenceSource, seq: str, num_frames: int, grid: BevGrid) -> tuple:
    """``(road, lane, obstacles)`` of a KITTI-format root's ``bev/`` (:func:`bevapps.forecasting.data.read_bev_layers`,
    each None where it has none); other sources have none."""
    from bevapps.forecasting.data import read_bev_layers

    if not isinstance(dataset, KittiTracking):
        return None, None, None
    return read_bev_layers(dataset.root, seq, num_frames, grid)


def forecast_sequence(
    dataset: SequenceSource,
    seq: str,
    source: str,
    forecaster: ModelForecaster | BaselineForecaster,
    *,
    out_dir: str | os.PathLike | None = None,
    track_config: TrackRunConfig | None = None,
    run: ForecastRunConfig | None = None,
    grid: BevGrid | None = None,
    recorder: NullRecorder | None = None,
    frame_offset: int = 0,
    progress: bool = False,
    model: Any = None,
    layouts: tuple[np.ndarray, np.ndarray] | None = None,
) -> ForecastRunResult:
    """Track and forecast ``source`` of ``seq`` online (see the module doc).

    ``"labels"`` / ``"detections"``: rasterised boxes, with the road, lane and obstacle layouts of
    a KITTI root's ``bev/`` where it has them (:func:`bevapps.forecasting.data.read_bev_layers`; other sources
    have none). ``"monolayout"``: ``model`` (a :class:`layout.MonoLayout`) on the sequence's images
    gives both the vehicle occupancy and the road channel, as MonoLayout's forecasting application does.

    Args:
        dataset: a :class:`~bevapps.sequence_source.SequenceSource` (a KITTI root …); ego poses where known.
        seq: the sequence (``"0"`` or ``"0000"``).
        source: ``"labels"``, ``"detections"`` or ``"monolayout"`` (:data:`FORECAST_SOURCES`).
        forecaster: the model or a baseline (:func:`make_forecaster`).
        out_dir: writes ``out_dir/NNNN.jsonl`` when given.
        track_config: the tracking preset; None = ``"monolayout"``'s or ``"default"``'s.
        run: history, steps and cadence; None = the defaults.
        grid: the BEV grid; None = the forecaster's, else ``BevGrid()``.
        recorder: logs the run (see :func:`forecast_raster`); None = nothing logged.
        frame_offset: the recorder's timeline frame of the sequence's frame 0.
        progress: show a progress bar (also for the layout model).
        model: the layout model, for ``"monolayout"``.
        layouts: ``(road, vehicle)``, each (T, N, N) float32, already predicted: skips the model.

    Returns:
        The :class:`ForecastRunResult` (forecasts, counts, seconds, the JSONL path).

    Raises:
        BevappsError: unknown ``source``, ``"monolayout"`` without a model, or its grid differs.
        InputFormatError: fewer poses than frames (naming the poses file), or unreadable inputs.
    """
    from bevapps.tracking_run import layouts_from_images

    if source not in FORECAST_SOURCES:
        raise BevappsError(f"unknown source {source!r}; valid sources: {', '.join(FORECAST_SOURCES)}")
    seq = normalise_sequence(seq)
    track_config = track_config or RUN_PRESETS["monolayout" if source == "monolayout" else "default"]
    grid = grid or getattr(forecaster, "grid", None) or BevGrid()
    if source == "monolayout":
        if layouts is None:
            if model is None:
                raise BevappsError("--source monolayout needs a layout model")
            if model.grid != grid:
                raise BevappsError(f"the layout model's grid {model.grid} differs from the forecaster's {grid}")
            layouts = layouts_from_images(dataset, seq, model, progress=progress)
        road, vehicle = layouts
        num_frames = len(vehicle)
        lane = obstacles = None  # the network predicts road and vehicles only
    else:
        raster = rasterise_sequence(dataset, seq, source, grid, track_config.raster)
        vehicle, num_frames = raster.vehicle, raster.num_frames
        road, lane, obstacles = _bev_layers(dataset, seq, num_frames, grid)
    poses = dataset.poses(seq)
    if poses is not None and len(poses) < num_frames:
        raise InputFormatError(f"sequence {seq}: {len(poses)} poses for {num_frames} frames",
                               dataset.pose_path(seq) if isinstance(dataset, KittiTracking) else None)
    if recorder is not None and recorder.enabled:
        recorder.log_text(f"sequence {seq} ({source}, forecast {getattr(forecaster, 'name', '?')}): frames "
                          f"{frame_offset}…{frame_offset + num_frames - 1}",
                          frame=frame_offset, time_s=frame_offset / track_config.tracker.frame_rate_hz)
    out_path = None if out_dir is None else Path(out_dir) / f"{seq}.jsonl"
    return forecast_raster(vehicle, grid, forecaster, sequence=seq, poses=poses, road=road, lane=lane,
                           obstacles=obstacles, track_config=track_config, run=run, out_path=out_path,
                           recorder=recorder, frame_offset=frame_offset,
                           progress=f"forecast {seq} ({source})" if progress else None)
