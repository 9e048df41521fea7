"""Multi-object tracking of vehicle blobs by maximum-IoU association.

The per-frame contract (norfair, supervision): ``tracker = BlobTracker(config)``, then
``tracked = tracker.update(detections)`` every frame, also with zero detections, and
``tracker.reset()`` between sequences. Track ids are numbered per tracker instance, from 1,
when a track is confirmed.

Knob names follow the IoU tracker (Bochinski et al. 2017: ``sigma_l``, ``sigma_h``,
``sigma_iou``) and SORT (``max_age``, ``min_hits``) where they mean the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from filterpy.kalman import KalmanFilter

from layout.errors import BevappsError
from layout.grid import BevGrid
from tracking.associate import ASSOCIATIONS, get_association, mask_iou
from tracking.blobs import BlobConfig
from tracking.types import Detections

__all__ = ["MOTION_MODELS", "PRESETS", "BlobTracker", "Track", "TrackState", "TrackerConfig", "preset"]

MOTION_MODELS = ("none", "kalman")


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (see ``configs/tracking.toml`` for a documented file).

    association: ``"greedy-iou"`` (the paper's maximum-overlap association) or
    ``"hungarian-iou"``. sigma_iou: minimum mask IoU of a match. sigma_l: detections whose
    score (mean occupancy) is below it are ignored. sigma_h: a track is confirmed only when
    its mean detection score reaches it (track-level confidence). min_hits: matched frames
    before a track is confirmed. max_age: frames a track survives without a match
    (coasting). motion: ``"none"`` (the previous mask as it was) or ``"kalman"`` (a
    constant-velocity Kalman filter shifts the mask to the predicted centre).
    ego_motion: warp previous masks and states into the current frame when the caller
    passes the ego motion. frame_rate_hz: for the Kalman filter's time step.
    process_noise / measurement_noise_m: Kalman filter noise (acceleration spectral density
    in m²/s³, position noise standard deviation in m).
    camera_height_m: height of the camera above the road, for ego-motion warping.
    """

    association: str = "hungarian-iou"
    sigma_iou: float = 0.05
    sigma_l: float = 0.0
    sigma_h: float = 0.0
    min_hits: int = 1
    max_age: int = 0
    motion: str = "none"
    ego_motion: bool = False
    frame_rate_hz: float = 10.0
    process_noise: float = 4.0
    measurement_noise_m: float = 0.15
    camera_height_m: float = 1.65
    blobs: BlobConfig = field(default_factory=BlobConfig)

    def __post_init__(self) -> None:
        if self.association not in ASSOCIATIONS:
            raise BevappsError(f"unknown association {self.association!r}; valid: {', '.join(ASSOCIATIONS)}")
        if self.motion not in MOTION_MODELS:
            raise BevappsError(f"unknown motion model {self.motion!r}; valid: {', '.join(MOTION_MODELS)}")
        if not 0.0 <= self.sigma_iou <= 1.0:
            raise BevappsError(f"sigma_iou must be in [0, 1], got {self.sigma_iou}")
        if self.min_hits < 1 or self.max_age < 0:
            raise BevappsError(f"need min_hits >= 1 and max_age >= 0, got {self.min_hits}, {self.max_age}")
        if self.frame_rate_hz <= 0 or self.process_noise <= 0 or self.measurement_noise_m <= 0:
            raise BevappsError("frame_rate_hz, process_noise and measurement_noise_m must be positive")


#: Named configurations. ``paper``: MonoLayout's method and nothing else — connected
#: components and greedy max-IoU between consecutive frames. ``default``: see the README
#: for what each option adds and the measurements behind the choice.
PRESETS: dict[str, TrackerConfig] = {
    "paper": TrackerConfig(association="greedy-iou", sigma_iou=1e-9, min_hits=1, max_age=0),
    "default": TrackerConfig(
        association="hungarian-iou",
        sigma_iou=0.05,
        min_hits=2,
        max_age=3,
        motion="kalman",
        ego_motion=True,
        blobs=BlobConfig(split="size-prior"),
    ),
}


def preset(name: str) -> TrackerConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise BevappsError(f"unknown tracker preset {name!r}; valid: {', '.join(PRESETS)}") from None


class TrackState(Enum):
    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"
    LOST = "lost"


@dataclass(eq=False)
class Track:
    """One vehicle's track.

    ``frames`` and the per-frame lists hold every matched observation (tentative ones
    included, so that offline writers can report a track from its first frame);
    ``cells`` is the (P, 2) ``(row, col)`` mask of the last observation, in the frame of
    the latest update.
    """

    track_id: int  # 0 until confirmed
    state: TrackState
    cells: np.ndarray
    centre_xz_m: np.ndarray  # (2,) last observed centre, current ego frame
    kf: KalmanFilter | None
    frames: list[int] = field(default_factory=list)
    centres_xz_m: list[np.ndarray] = field(default_factory=list)
    sizes_lw_m: list[np.ndarray] = field(default_factory=list)
    yaws_rad: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    misses: int = 0
    confirmed_at: int | None = None

    @property
    def hits(self) -> int:
        return len(self.frames)

    @property
    def mean_score(self) -> float:
        return float(np.mean(self.scores)) if self.scores else 0.0


class BlobTracker:
    """Track vehicle blobs over time by mask IoU (optionally Kalman-predicted, ego-compensated)."""

    def __init__(self, config: TrackerConfig | None = None, grid: BevGrid | None = None):
        self.config = config or TrackerConfig()
        self.grid = grid or BevGrid()
        self._associate = get_association(self.config.association)
        self.reset()

    def reset(self) -> None:
        """Forget all tracks (call between sequences); ids restart at 1."""
        self.tracks: list[Track] = []
        self.finished: list[Track] = []  # confirmed tracks that were deleted
        self._next_id = 1

    # -- public API -------------------------------------------------------------------

    def update(self, detections: Detections, cur_T_prev: np.ndarray | None = None) -> Detections:
        """Associate one frame's detections; returns those of confirmed tracks, with ``track_id``.

        cur_T_prev: optional (4, 4) rigid transform from the previous frame's camera frame
        to this frame's (ego motion), used when ``config.ego_motion`` is on.
        """
        if not isinstance(detections, Detections):
            raise BevappsError(f"update() expects Detections, got {type(detections).__name__}")
        if detections.grid != self.grid:
            raise BevappsError(f"detections are on {detections.grid}, the tracker on {self.grid}")
        cfg = self.config
        dets = detections[detections.score >= cfg.sigma_l] if cfg.sigma_l > 0 else detections
        frame = dets.frame

        if cfg.ego_motion and cur_T_prev is not None:
            self._apply_ego_motion(np.asarray(cur_T_prev, dtype=np.float64))
        predicted = [self._predicted_cells(t) for t in self.tracks]
        iou = self._iou(predicted, dets)
        t_idx, d_idx = self._associate(iou, cfg.sigma_iou)

        det_cells = self._cells_by_label(dets)
        owner: list[Track | None] = [None] * len(dets)
        for t, d in zip(t_idx.tolist(), d_idx.tolist()):
            owner[d] = self.tracks[t]
            self._observe(self.tracks[t], dets, d, det_cells[d], frame)
        matched_tracks = set(t_idx.tolist())
        for i, track in enumerate(self.tracks):
            if i in matched_tracks:
                continue
            track.misses += 1
            if track.state is TrackState.CONFIRMED:
                track.state = TrackState.LOST
            if track.kf is not None:  # coast: move the mask with the prediction
                track.kf.predict()
                track.cells = predicted[i]
                track.centre_xz_m = track.kf.x[:2, 0].copy()
        for d in range(len(dets)):
            if owner[d] is None:
                owner[d] = self._new_track(dets, d, det_cells[d])
                self._observe(owner[d], dets, d, det_cells[d], frame, first=True)
                self.tracks.append(owner[d])
        self._prune()

        out = [d for d in range(len(dets)) if owner[d].state is TrackState.CONFIRMED]
        tracked = dets[np.asarray(out, np.int64)]
        return tracked.with_track_ids(np.asarray([owner[d].track_id for d in out], np.int64))

    def confirmed_tracks(self) -> list[Track]:
        """Every track confirmed so far (finished and live), in order of their ids."""
        live = [t for t in self.tracks if t.track_id > 0]
        return sorted(self.finished + live, key=lambda t: t.track_id)

    # -- internals --------------------------------------------------------------------

    def _iou(self, predicted: list[np.ndarray], dets: Detections) -> np.ndarray:
        if not self.tracks or len(dets) == 0:
            return np.zeros((len(self.tracks), len(dets)))
        cells = np.concatenate(predicted)
        index = np.repeat(np.arange(len(predicted)), [len(p) for p in predicted])
        return mask_iou(cells, index, len(predicted), dets.label_image, len(dets))

    @staticmethod
    def _cells_by_label(dets: Detections) -> list[np.ndarray]:
        if len(dets) == 0:
            return []
        rows, cols = np.nonzero(dets.label_image)
        lab = dets.label_image[rows, cols]
        order = np.argsort(lab, kind="stable")
        rc = np.stack([rows[order], cols[order]], axis=1)
        bounds = np.searchsorted(lab[order], np.arange(1, len(dets) + 2))
        return [rc[bounds[k] : bounds[k + 1]] for k in range(len(dets))]

    def _predicted_cells(self, track: Track) -> np.ndarray:
        """The track's mask where it is expected now (shifted by the Kalman prediction)."""
        if track.kf is None:
            return track.cells
        x = track.kf.x
        F = track.kf.F
        predicted_xz = (F @ x)[:2, 0]
        shift_m = predicted_xz - track.centre_xz_m
        # +x → more columns, +z → fewer rows
        shift_rc = np.round(np.array([-shift_m[1], shift_m[0]]) / self.grid.res_m).astype(np.int64)
        return track.cells + shift_rc

    def _new_track(self, dets: Detections, d: int, cells: np.ndarray) -> Track:
        kf = None
        if self.config.motion == "kalman":
            kf = self._make_kalman(dets.centre_xz_m[d])
        return Track(track_id=0, state=TrackState.TENTATIVE, cells=cells, centre_xz_m=dets.centre_xz_m[d].copy(), kf=kf)

    def _make_kalman(self, xz: np.ndarray) -> KalmanFilter:
        cfg = self.config
        dt = 1.0 / cfg.frame_rate_hz
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
        kf.H = np.array([[1, 0, 0, 0], [0, 1, 0, 0]], dtype=float)
        q = cfg.process_noise
        # white-noise acceleration model, per axis
        block = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        kf.Q = np.zeros((4, 4))
        kf.Q[np.ix_([0, 2], [0, 2])] = block
        kf.Q[np.ix_([1, 3], [1, 3])] = block
        kf.R = np.eye(2) * cfg.measurement_noise_m**2
        kf.x = np.array([[xz[0]], [xz[1]], [0.0], [0.0]])
        kf.P = np.diag([cfg.measurement_noise_m**2] * 2 + [10.0**2] * 2)
        return kf

    def _observe(self, track: Track, dets: Detections, d: int, cells: np.ndarray, frame: int, first: bool = False):
        cfg = self.config
        if track.kf is not None and not first:
            track.kf.predict()
            track.kf.update(dets.centre_xz_m[d].reshape(2, 1))
        track.cells = cells
        track.centre_xz_m = dets.centre_xz_m[d].copy()
        track.misses = 0
        track.frames.append(frame)
        track.centres_xz_m.append(dets.centre_xz_m[d].copy())
        track.sizes_lw_m.append(dets.size_lw_m[d].copy())
        track.yaws_rad.append(float(dets.yaw_rad[d]))
        track.scores.append(float(dets.score[d]))
        if track.track_id == 0 and track.hits >= cfg.min_hits and track.mean_score >= cfg.sigma_h:
            track.track_id = self._next_id
            self._next_id += 1
            track.confirmed_at = frame
        if track.track_id > 0:
            track.state = TrackState.CONFIRMED

    def _prune(self) -> None:
        keep = []
        for t in self.tracks:
            if t.misses > self.config.max_age:
                if t.track_id > 0:
                    self.finished.append(t)
            else:
                keep.append(t)
        self.tracks = keep

    def _apply_ego_motion(self, cur_T_prev: np.ndarray) -> None:
        """Express every track's mask, centre and Kalman state in the current camera frame."""
        if cur_T_prev.shape != (4, 4) or not np.isfinite(cur_T_prev).all():
            raise BevappsError(f"cur_T_prev must be a finite (4, 4) transform, got shape {cur_T_prev.shape}")
        if not self.tracks:
            return
        R, t = cur_T_prev[:3, :3], cur_T_prev[:3, 3]
        R_xz = R[np.ix_([0, 2], [0, 2])]

        def warp(xz: np.ndarray) -> np.ndarray:
            p = np.stack([xz[:, 0], np.full(len(xz), self.config.camera_height_m), xz[:, 1]], axis=1)
            q = p @ R.T + t
            return q[:, [0, 2]]

        for track in self.tracks:
            centre = warp(track.centre_xz_m[None])[0]
            # move the mask rigidly with its centre; its own rotation over one frame is negligible
            shift = self.grid.metres_to_continuous(centre) - self.grid.metres_to_continuous(track.centre_xz_m)
            track.cells = track.cells + np.round(shift).astype(np.int64)
            track.centre_xz_m = centre
            if track.kf is not None:
                x = track.kf.x[:, 0]
                pos = warp(x[None, :2])[0]
                vel = R_xz @ x[2:4]
                track.kf.x = np.array([[pos[0]], [pos[1]], [vel[0]], [vel[1]]])
                J = np.zeros((4, 4))
                J[:2, :2] = R_xz
                J[2:, 2:] = R_xz
                track.kf.P = J @ track.kf.P @ J.T
