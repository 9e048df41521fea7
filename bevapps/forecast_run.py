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
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from bevapps.forecasters import (
    FORECAST_METHODS,
    BaselineForecaster,
    ForecastBatch,
    ModelForecaster,
    make_forecaster,
)
from bevapps.kitti import KittiTracking, normalise_sequence
from bevapps.sources import rasterise_sequence
from bevapps.tracking_run import RUN_PRESETS, TRACK_SOURCES, TrackRunConfig, ego_motion, track_trails
from bevapps.viz import NullRecorder
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import check_output_file, publish, temp_file_beside
from layout.grid import BevGrid
from tracking import BlobTracker, Detections, Track, extract_blobs

__all__ = [
    "FORECAST_METHODS",
    "FORECAST_SOURCES",
    "BaselineForecaster",
    "ForecastBatch",
    "ForecastRunConfig",
    "ForecastRunResult",
    "ModelForecaster",
    "OnlineForecaster",
    "forecast_raster",
    "forecast_sequence",
    "make_forecaster",
]

FORECAST_SOURCES = TRACK_SOURCES  # labels, detections, monolayout


@dataclass(frozen=True)
class ForecastRunConfig:
    """history_frames: observed frames a target needs (1 s at 10 Hz) and the forecaster
    pre-conditions on; steps: roll-out length (30 = 3 s); every: forecast at frames
    0, K, 2K, …; decimals: rounding of the metres written (4 = 0.1 mm)."""

    history_frames: int = 10
    steps: int = 30
    every: int = 1
    decimals: int = 4

    def __post_init__(self) -> None:
        for name in ("history_frames", "steps", "every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise BevappsError(f"{name} must be a positive integer, got {v!r}")
        if self.history_frames < 2:
            raise BevappsError(f"history_frames must be >= 2, got {self.history_frames}")


# -- the online loop --------------------------------------------------------------------------------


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


class OnlineForecaster:
    """Frame-by-frame tracking and forecasting of one sequence (see the module doc).

    ``update(t, vehicle, road)`` runs the tracker on frame ``t``'s occupancy and returns
    the forecasts made at ``t`` (JSON-ready dicts) together with the tracker's output.
    poses: optional (T, 4, 4) ``frame0_T_cam``; only poses up to ``t`` are read at ``t``.
    """

    def __init__(self, forecaster: ModelForecaster | BaselineForecaster, grid: BevGrid,
                 track_config: TrackRunConfig | None = None, run: ForecastRunConfig | None = None,
                 poses: np.ndarray | None = None, sequence: str = "") -> None:
        self.forecaster = forecaster
        self.grid = grid
        self.track_config = track_config or RUN_PRESETS["default"]
        self.run = run or ForecastRunConfig(history_frames=getattr(forecaster, "history_frames", 10))
        self.poses = None if poses is None else np.asarray(poses, np.float64)
        self.sequence = sequence
        self.adapter = forecaster.adapter if self.poses is not None else replace(forecaster.adapter,
                                                                                 ego_compensation=False)
        if getattr(forecaster, "needs_channels", False) and forecaster.grid != grid:
            raise BevappsError(f"the forecaster runs on {forecaster.grid}, the tracking on {grid}")
        tcfg = self.track_config.tracker
        self.tracker = BlobTracker(tcfg if self.poses is not None else replace(tcfg, ego_motion=False), grid)
        self._vehicle: dict[int, np.ndarray] = {}
        self._road: dict[int, np.ndarray] = {}
        self._labels: dict[int, np.ndarray] = {}  # frame → the blobs' label image
        self._blob: dict[Track, dict[int, int]] = {}  # track → frame → blob label
        self.skipped_short = 0
        self.skipped_targets: set[int] = set()
        self.skipped_frames: list[int] = []
        self.model_calls = 0
        self.forecast_seconds = 0.0
        self.last_heatmaps: dict[int, np.ndarray] = {}
        self.last_trajectories: dict[int, np.ndarray] = {}
        self.want_heatmaps = False

    @property
    def ego_compensated(self) -> bool:
        return bool(self.adapter.ego_compensation and self.poses is not None)

    def update(self, t: int, vehicle: np.ndarray, road: np.ndarray | None = None) -> tuple[list[dict], Detections]:
        """Track frame ``t`` and forecast its qualifying targets (at every ``run.every``-th frame).

        A frame whose occupancy the blob extractor refuses is skipped with a warning (counted
        in ``skipped_frames``) and tracked as empty.

        Args:
            t: the frame index (0, 1, … in order; poses up to ``t`` only are read).
            vehicle: (N, N) float32 vehicle occupancy in [0, 1] of frame ``t`` on ``grid``.
            road: (N, N) float32 road layout of frame ``t``, or None for zeros.

        Returns:
            ``(records, tracked)``: the forecasts made at ``t`` (JSON-ready dicts ``frame``,
            ``track_id``, ``centre_xz_m``, ``future_xz_m`` (``steps`` × [x, z] metres in the
            camera frame of ``t``); empty between forecast frames) and the tracker's output.

        Raises:
            BevappsError: the forecaster returned another shape than (B, steps, 2) or
                non-finite positions.
        """
        h = self.run.history_frames
        try:
            dets = extract_blobs(vehicle, self.grid, self.track_config.tracker.blobs, frame=t)
        except BevappsError as exc:
            warnings.warn(f"sequence {self.sequence} frame {t}: skipped ({exc})", stacklevel=2)
            self.skipped_frames.append(t)
            dets = Detections.empty(self.grid, t)
            vehicle = np.zeros(self.grid.shape, np.float32)
        use_pose = self.poses is not None and self.tracker.config.ego_motion
        tracked = self.tracker.update(dets, ego_motion(self.poses, t) if use_pose else None)
        self.last_detections = dets
        self._vehicle[t] = vehicle
        self._road[t] = road if road is not None else np.zeros(self.grid.shape, np.float32)
        self._labels[t] = dets.label_image
        for tr in self.tracker.tracks:  # the blob each track was matched with at t
            if tr.frames and tr.frames[-1] == t:
                hit = np.flatnonzero((dets.centre_xz_m == tr.centres_xz_m[-1]).all(axis=1))
                if len(hit):
                    self._blob.setdefault(tr, {})[t] = int(hit[0]) + 1
        self._forget(t - h - 1)
        if t % self.run.every:
            return [], tracked
        return self._forecast(t, tracked), tracked

    def _forget(self, before: int) -> None:
        for d in (self._vehicle, self._road, self._labels):
            for f in [f for f in d if f < before]:
                del d[f]
        live = set(self.tracker.tracks)
        for tr in list(self._blob):
            if tr not in live:
                del self._blob[tr]
            else:
                for f in [f for f in self._blob[tr] if f < before]:
                    del self._blob[tr][f]

    def _history(self, track: Track, frames: np.ndarray) -> dict[str, np.ndarray]:
        """The track's centres (own camera frames), sizes, yaws and blob labels over ``frames``,
        gaps interpolated."""
        obs = np.asarray(track.frames[-(len(frames) + self.tracker.config.max_age + 2):], np.int64)
        k0 = len(track.frames) - len(obs)
        xz = np.asarray(track.centres_xz_m[k0:], np.float64)
        x = np.interp(frames, obs, xz[:, 0])
        z = np.interp(frames, obs, xz[:, 1])
        near = np.clip(np.searchsorted(obs, frames, side="right") - 1, 0, len(obs) - 1)
        blobs = self._blob.get(track, {})
        label = np.array([blobs.get(int(f), 0) for f in frames], np.int64)
        return {"xz": np.stack([x, z], axis=1), "size": np.asarray(track.sizes_lw_m[k0:], np.float64)[near],
                "yaw": np.asarray(track.yaws_rad[k0:], np.float64)[near], "label": label}

    def _forecast(self, t: int, tracked: Detections) -> list[dict]:
        from forecast.grids import ground_transforms, transform_points_xz
        from forecast.infer_adapter import render_channels

        h, run = self.run.history_frames, self.run
        by_id = {tr.track_id: tr for tr in self.tracker.tracks if tr.track_id > 0}
        ids, hist = [], []
        frames = np.arange(t - h + 1, t + 1)
        for tid in sorted(int(i) for i in tracked.track_id.tolist()):
            track = by_id.get(tid)
            if track is None or track.frames[0] > t - h + 1:
                self.skipped_short += 1
                self.skipped_targets.add(tid)
                continue
            ids.append(tid)
            hist.append(self._history(track, frames))
        self.last_heatmaps, self.last_trajectories = {}, {}
        if not ids:
            return []
        xz = np.stack([d["xz"] for d in hist])  # (B, H, 2) own camera frames
        T = ground_transforms(self.poses, frames, t) if self.ego_compensated else None
        cam_h = self.adapter.camera_height_m
        past = xz if T is None else transform_points_xz(T, xz.transpose(1, 0, 2), cam_h).transpose(1, 0, 2)
        channels = None
        if self.forecaster.needs_channels:
            channels = render_channels(
                np.stack([self._road[f] for f in frames.tolist()]),
                np.stack([self._vehicle[f] for f in frames.tolist()]),
                np.stack([self._labels[f] for f in frames.tolist()]),
                np.stack([d["label"] for d in hist]), xz, self.grid, self.adapter, T,
                target_box=(np.stack([d["size"] for d in hist]), np.stack([d["yaw"] for d in hist])),
            )
        t0 = time.perf_counter()
        out = self.forecaster.predict(channels, past, run.steps, want_heatmap=self.want_heatmaps)
        self.forecast_seconds += time.perf_counter() - t0
        self.model_calls += 1
        traj = out.trajectory_xz_m
        if traj.shape != (len(ids), run.steps, 2) or not np.isfinite(traj).all():
            raise BevappsError(f"sequence {self.sequence} frame {t}: the forecaster returned "
                               f"{traj.shape} (finite: {bool(np.isfinite(traj).all())}), expected "
                               f"({len(ids)}, {run.steps}, 2) finite")
        d = run.decimals
        records = []
        for i, tid in enumerate(ids):
            self.last_trajectories[tid] = traj[i]
            if out.heatmap is not None:
                self.last_heatmaps[tid] = out.heatmap[i]
            records.append({
                "frame": int(t),
                "track_id": int(tid),
                "centre_xz_m": [round(float(v), d) for v in past[i, -1]],
                "future_xz_m": [[round(float(a), d), round(float(b), d)] for a, b in traj[i]],
            })
        return records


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
        vehicle: (T, N, N) vehicle occupancy in [0, 1] on ``grid``; road: (T, N, N) or None.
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
    recorder = recorder or NullRecorder()
    online = OnlineForecaster(forecaster, grid, track_config, run, poses, sequence)
    online.want_heatmaps = recorder.enabled and forecaster.needs_channels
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
            records, tracked = online.update(t, vehicle[t], None if road is None else road[t])
            result.forecasts.extend(records)
            if writer is not None:
                for r in records:
                    writer.write(r)
            if on_frame is not None:
                on_frame(t, records)
            if recorder.enabled:
                f, ts = frame_offset + t, (frame_offset + t) / rate_hz
                empty = np.zeros(grid.shape, np.float32)
                recorder.log_layout(f, ts, empty if road is None else road[t], online._vehicle[t], grid)
                recorder.log_detections(f, ts, online.last_detections)
                recorder.log_tracks(f, ts, tracked, track_trails(online.tracker, tracked.track_id, poses, t))
                forecast_now = t % online.run.every == 0
                alive = set(int(i) for i in tracked.track_id.tolist())
                for r in records:
                    tid = r["track_id"]
                    recorder.log_forecast(f, ts, tid, online.last_trajectories[tid],
                                          heatmap=online.last_heatmaps.get(tid), grid=grid)
                    shown.add(tid)
                gone = {tid for tid in shown if tid not in alive
                        or (forecast_now and tid not in online.last_trajectories)}
                for tid in sorted(gone):
                    recorder.clear_forecast(f, ts, tid)
                shown -= gone
                recorder.log_scalar("forecast/targets", f, ts, len(records))
        result.seconds = time.perf_counter() - t_start
        if recorder.enabled and shown:  # the next sequence starts at frame_offset + T
            f = frame_offset + len(vehicle)
            for tid in sorted(shown):
                recorder.clear_forecast(f, f / rate_hz, tid)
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


def forecast_sequence(
    dataset: KittiTracking,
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

    ``"labels"`` / ``"detections"``: rasterised boxes, with the road of the root's
    ``bev/road`` layouts where it has them. ``"monolayout"``: ``model`` (a
    :class:`layout.MonoLayout`) on the sequence's images gives both the vehicle occupancy and
    the road channel, as MonoLayout's forecasting application does.

    Args:
        dataset: the KITTI tracking root (ego poses from it where it has them).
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
    from bevapps.forecast_data import read_bev_road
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
    else:
        raster = rasterise_sequence(dataset, seq, source, grid, track_config.raster)
        vehicle, num_frames = raster.vehicle, raster.num_frames
        road = read_bev_road(dataset.root, seq, num_frames, grid)
    poses = dataset.poses(seq)
    if poses is not None and len(poses) < num_frames:
        raise InputFormatError(f"sequence {seq}: {len(poses)} poses for {num_frames} frames",
                               dataset.pose_path(seq))
    if recorder is not None and recorder.enabled:
        recorder.log_text(f"sequence {seq} ({source}, forecast {getattr(forecaster, 'name', '?')}): frames "
                          f"{frame_offset}…{frame_offset + num_frames - 1}",
                          frame=frame_offset, time_s=frame_offset / track_config.tracker.frame_rate_hz)
    out_path = None if out_dir is None else Path(out_dir) / f"{seq}.jsonl"
    return forecast_raster(vehicle, grid, forecaster, sequence=seq, poses=poses, road=road,
                           track_config=track_config, run=run, out_path=out_path, recorder=recorder,
                           frame_offset=frame_offset,
                           progress=f"forecast {seq} ({source})" if progress else None)
