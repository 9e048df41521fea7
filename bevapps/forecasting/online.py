"""The online forecaster: one sequence, frame by frame, tracked and forecast causally.

:class:`OnlineForecaster` is what ``bevapps forecast``, the demo and
:func:`bevapps.forecasting.run.forecast_raster` run at every frame: the blob tracker on the frame's
vehicle occupancy (:meth:`OnlineForecaster.update`), the frame's layouts kept for the next
second (:meth:`OnlineForecaster.observe`), and at every ``every``-th frame each confirmed
track's 1 s history through :func:`forecast.inputs.adapter.observed_inputs` (the same inputs that
the forecasting windows of training and ``eval-forecast`` get) to the forecaster
(:meth:`OnlineForecaster.forecast_targets`).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, replace

import numpy as np

from bevapps.forecasting.forecasters import BaselineForecaster, ModelForecaster
from bevapps.tracking_run import RUN_PRESETS, TrackRunConfig, ego_motion
from bevcore.errors import BevappsError
from layout.grid import BevGrid
from tracking import BlobTracker, Detections, Track, extract_blobs

__all__ = ["ForecastRunConfig", "OnlineForecaster", "TargetHistory"]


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


@dataclass(frozen=True)
class TargetHistory:
    """One target's observed frames, oldest first, each in its own frame's camera frame:
    xz_m (H, 2) centres, metres; size_lw_m (H, 2) footprint length and width, metres;
    yaw_rad (H,) KITTI ``rotation_y``; label (H,) int64, its blob in each frame's label image
    (0: none, e.g. a gap the tracker bridged)."""

    xz_m: np.ndarray
    size_lw_m: np.ndarray
    yaw_rad: np.ndarray
    label: np.ndarray


class OnlineForecaster:
    """Frame-by-frame tracking and forecasting of one sequence (see the module doc).

    ``update(t, vehicle, road, lane, obstacles)`` runs the tracker on frame ``t``'s occupancy
    and returns the forecasts made at ``t`` (JSON-ready dicts) together with the tracker's
    output. It is :meth:`observe` (the frame's layouts) then :meth:`forecast_targets` (the
    tracked targets' histories → forecaster), the two halves that a caller with its own
    tracks (ground truth, another tracker) can drive directly.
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
        # frame → that frame's layouts: vehicle, road, lane, obstacles (N, N) float32, label image (N, N)
        self._layers: dict[int, dict[str, np.ndarray]] = {}
        self._blob: dict[Track, dict[int, int]] = {}  # track → frame → blob label
        self.skipped_short = 0
        self.skipped_targets: set[int] = set()
        self.skipped_frames: list[int] = []
        self.model_calls = 0
        self.forecast_seconds = 0.0
        self.last_trajectories: dict[int, np.ndarray] = {}
        #: track id → its last forecast's modes: ((K, steps, 2) metres, (K,) probabilities)
        self.last_modes: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def ego_compensated(self) -> bool:
        return bool(self.adapter.ego_compensation and self.poses is not None)

    def update(self, t: int, vehicle: np.ndarray, road: np.ndarray | None = None, *,
               lane: np.ndarray | None = None, obstacles: np.ndarray | None = None) -> tuple[list[dict], Detections]:
        """Track frame ``t`` and forecast its qualifying targets (at every ``run.every``-th frame).

        A frame whose occupancy the blob extractor refuses is skipped with a warning (counted
        in ``skipped_frames``) and tracked as empty.

        Args:
            t: the frame index (0, 1, … in order; poses up to ``t`` only are read).
            vehicle: (N, N) float32 vehicle occupancy in [0, 1] of frame ``t`` on ``grid``.
            road, lane, obstacles: (N, N) float32 layouts of frame ``t`` (the INFER channels), or
                None for zeros.

        Returns:
            ``(records, tracked)``: the forecasts made at ``t`` (JSON-ready dicts ``frame``,
            ``track_id``, ``centre_xz_m``, ``future_xz_m`` (``steps`` × [x, z] metres in the
            camera frame of ``t``: the most likely future), ``modes`` (``[{"p", "future_xz_m"}, …]``,
            most likely first, the first being ``future_xz_m``; one of p = 1 for a baseline);
            empty between forecast frames) and the tracker's output.

        Raises:
            BevappsError: the forecaster returned another shape than (B, steps, 2) or
                non-finite positions.
        """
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
        self.observe(t, vehicle, dets.label_image, road, lane=lane, obstacles=obstacles)
        for tr in self.tracker.tracks:  # the blob each track was matched with at t
            if tr.frames and tr.frames[-1] == t:
                hit = np.flatnonzero((dets.centre_xz_m == tr.centres_xz_m[-1]).all(axis=1))
                if len(hit):
                    self._blob.setdefault(tr, {})[t] = int(hit[0]) + 1
        self._forget_tracks(t - self.run.history_frames - 1)
        if t % self.run.every:
            return [], tracked
        return self.forecast_targets(t, self._tracked_histories(t, tracked)), tracked

    def observe(self, t: int, vehicle: np.ndarray, label_image: np.ndarray, road: np.ndarray | None = None, *,
                lane: np.ndarray | None = None, obstacles: np.ndarray | None = None) -> None:
        """Keep frame ``t``'s layouts for the forecasts of the next ``history_frames`` frames.

        Args:
            t: the frame index.
            vehicle: (N, N) float32 vehicle occupancy; label_image: (N, N) its instance labels
                (0 = none, k = the blob a target's ``label`` names).
            road, lane, obstacles: (N, N) float32 layouts, or None for zeros.
        """
        zeros = np.zeros(self.grid.shape, np.float32)
        self._layers[t] = {"vehicle": vehicle, "label_image": label_image,
                           "road": zeros if road is None else road, "lane": zeros if lane is None else lane,
                           "obstacles": zeros if obstacles is None else obstacles}
        for f in [f for f in self._layers if f < t - self.run.history_frames]:
            del self._layers[f]

    def _forget_tracks(self, before: int) -> None:
        live = set(self.tracker.tracks)
        for tr in list(self._blob):
            if tr not in live:
                del self._blob[tr]
            else:
                for f in [f for f in self._blob[tr] if f < before]:
                    del self._blob[tr][f]

    def _tracked_histories(self, t: int, tracked: Detections) -> dict[int, TargetHistory]:
        """The history of every track reported at ``t`` that has one of ``history_frames``
        frames (the others are counted as skipped)."""
        h = self.run.history_frames
        by_id = {tr.track_id: tr for tr in self.tracker.tracks if tr.track_id > 0}
        frames = np.arange(t - h + 1, t + 1)
        out: dict[int, TargetHistory] = {}
        for tid in sorted(int(i) for i in tracked.track_id.tolist()):
            track = by_id.get(tid)
            if track is None or track.frames[0] > t - h + 1:
                self.skipped_short += 1
                self.skipped_targets.add(tid)
                continue
            out[tid] = self._history(track, frames)
        return out

    def _history(self, track: Track, frames: np.ndarray) -> TargetHistory:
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
        return TargetHistory(np.stack([x, z], axis=1), np.asarray(track.sizes_lw_m[k0:], np.float64)[near],
                             np.asarray(track.yaws_rad[k0:], np.float64)[near], label)

    def forecast_targets(self, t: int, histories: dict[int, TargetHistory]) -> list[dict]:
        """Forecast every target of ``histories`` from frame ``t``, in one forecaster call.

        The model's inputs come from :func:`forecast.inputs.adapter.observed_inputs` on the
        layouts :meth:`observe` kept, as the forecasting windows of training and
        ``eval-forecast`` make theirs.

        Args:
            t: the frame forecast from; frames ``t − history_frames + 1 … t`` must be observed.
            histories: track id → its :class:`TargetHistory` over those frames.

        Returns:
            The JSON-ready records, by track id (see :meth:`update`).

        Raises:
            BevappsError: a frame of the history was not observed, a history of another length,
                or the forecaster returned another shape than (B, steps, 2) or non-finite positions.
        """
        from forecast.inputs.grids import ground_transforms
        from forecast.inputs.adapter import observed_inputs

        h, run = self.run.history_frames, self.run
        frames = np.arange(t - h + 1, t + 1)
        self.last_modes, self.last_trajectories = {}, {}
        if not histories:
            return []
        missing = [int(f) for f in frames if int(f) not in self._layers]
        if missing:
            raise BevappsError(f"sequence {self.sequence} frame {t}: frame(s) {missing} of the history were not "
                               "observed")
        ids = sorted(histories)
        hist = [histories[i] for i in ids]
        for tid, d in zip(ids, hist):
            if d.xz_m.shape != (h, 2) or d.label.shape != (h,):
                raise BevappsError(f"sequence {self.sequence} frame {t}: the history of target {tid} must have "
                                   f"{h} frames, got centres {d.xz_m.shape} and labels {d.label.shape}")
        xz = np.stack([d.xz_m for d in hist])  # (B, H, 2) own camera frames
        T = ground_transforms(self.poses, frames, t) if self.ego_compensated else None
        layers = {k: np.stack([self._layers[int(f)][k] for f in frames])
                  for k in ("road", "vehicle", "label_image", "lane", "obstacles")}
        channels, past = observed_inputs(
            layers["road"], layers["vehicle"], layers["label_image"], np.stack([d.label for d in hist]), xz,
            self.grid, self.adapter, T, layers["lane"], layers["obstacles"],
            (np.stack([d.size_lw_m for d in hist]), np.stack([d.yaw_rad for d in hist])),
            render=self.forecaster.needs_channels)
        t0 = time.perf_counter()
        out = self.forecaster.predict(channels, past, run.steps)
        self.forecast_seconds += time.perf_counter() - t0
        self.model_calls += 1
        traj = out.trajectory_xz_m
        if traj.shape != (len(ids), run.steps, 2) or not np.isfinite(traj).all():
            raise BevappsError(f"sequence {self.sequence} frame {t}: the forecaster returned "
                               f"{traj.shape} (finite: {bool(np.isfinite(traj).all())}), expected "
                               f"({len(ids)}, {run.steps}, 2) finite")
        if out.modes is None:  # one future
            modes, probs = traj[:, None], np.ones((len(ids), 1))
        else:
            modes, probs = out.modes.trajectories_xz_m, out.modes.probabilities
        d = run.decimals

        def points(xz: np.ndarray) -> list[list[float]]:
            return [[round(float(a), d), round(float(b), d)] for a, b in xz]

        records = []
        for i, tid in enumerate(ids):
            self.last_trajectories[tid] = traj[i]
            self.last_modes[tid] = (modes[i], probs[i])
            records.append({
                "frame": int(t),
                "track_id": int(tid),
                "centre_xz_m": [round(float(v), d) for v in past[i, -1]],
                "future_xz_m": points(traj[i]),
                "modes": [{"p": round(float(p), d), "future_xz_m": points(m)} for p, m in zip(probs[i], modes[i])],
            })
        return records
