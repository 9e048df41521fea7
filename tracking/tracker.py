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
from filterpy.kalman import predict as kalman_predict
from filterpy.kalman import update as kalman_update
from scipy.optimize import linear_sum_assignment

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
    distance_gate_m: float = 0.0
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
        if self.distance_gate_m < 0:
            raise BevappsError(f"distance_gate_m must be >= 0, got {self.distance_gate_m}")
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
        sigma_h=0.797,  # the occupancy of a raw PointRCNN score of 4 (bevapps.sources.score_to_occupancy)
        min_hits=2,
        max_age=3,
        motion="kalman",
        ego_motion=True,
        distance_gate_m=2.5,
        blobs=BlobConfig(split="size-prior", edge_completion=True, score="peak"),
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
    the latest update. ``x`` (4,) = ``(x, z, vx, vz)`` and ``P`` (4, 4) are the Kalman
    state and covariance (``None`` without motion model).
    """

    track_id: int  # 0 until confirmed
    state: TrackState
    cells: np.ndarray
    centre_xz_m: np.ndarray  # (2,) last observed (or coasted) centre, current ego frame
    x: np.ndarray | None = None
    P: np.ndarray | None = None
    frames: list[int] = field(default_factory=list)
    centres_xz_m: list[np.ndarray] = field(default_factory=list)
    sizes_lw_m: list[np.ndarray] = field(default_factory=list)
    yaws_rad: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    misses: int = 0
    confirmed_at: int | None = None
    score_sum: float = 0.0

    @property
    def hits(self) -> int:
        return len(self.frames)

    @property
    def mean_score(self) -> float:
        return self.score_sum / len(self.scores) if self.scores else 0.0


class BlobTracker:
    """Track vehicle blobs over time by mask IoU (optionally Kalman-predicted, ego-compensated)."""

    def __init__(self, config: TrackerConfig | None = None, grid: BevGrid | None = None):
        self.config = config or TrackerConfig()
        self.grid = grid or BevGrid()
        self._associate = get_association(self.config.association)
        self._kalman = self._kalman_matrices() if self.config.motion == "kalman" else None
        self.reset()

    def reset(self) -> None:
        """Forget all tracks (call between sequences); ids restart at 1."""
        self.tracks: list[Track] = []
        self.finished: list[Track] = []  # confirmed tracks that were deleted
        self._next_id = 1
        self._last_frame: int | None = None  # update() refuses frames out of order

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
        if self._last_frame is not None and detections.frame <= self._last_frame:
            raise BevappsError(f"update(): frame {detections.frame} after frame {self._last_frame}: frames must be "
                               "given in increasing order (call reset() between sequences)")
        self._last_frame = int(detections.frame)
        cfg = self.config
        dets = detections
        if cfg.sigma_l > 0 and (detections.score < cfg.sigma_l).any():
            dets = detections[detections.score >= cfg.sigma_l]
        frame = dets.frame

        if cfg.ego_motion and cur_T_prev is not None:
            self._apply_ego_motion(np.asarray(cur_T_prev, dtype=np.float64))
        predicted = [self._predicted(t) for t in self.tracks]
        cells, starts = dets.instance_cells()
        ends = np.append(starts[1:], len(cells))
        iou = self._iou([p[0] for p in predicted], dets, ends - starts)
        t_idx, d_idx = self._associate(iou, cfg.sigma_iou)
        if cfg.distance_gate_m > 0 and len(t_idx) < min(len(self.tracks), len(dets)):
            t_idx, d_idx = self._second_stage(t_idx, d_idx, predicted, dets)

        owner: list[Track | None] = [None] * len(dets)
        for t, d in zip(t_idx.tolist(), d_idx.tolist()):
            owner[d] = self.tracks[t]
            self._observe(self.tracks[t], dets, d, cells[starts[d] : ends[d]], frame, predicted[t])
        matched = np.zeros(len(self.tracks), bool)
        matched[t_idx] = True
        for i in np.flatnonzero(~matched).tolist():
            track = self.tracks[i]
            track.misses += 1
            if track.state is TrackState.CONFIRMED:
                track.state = TrackState.LOST
            if track.x is not None:  # coast: move the mask with the prediction
                track.cells, track.x, track.P = predicted[i]
                track.centre_xz_m = track.x[:2].copy()
        for d in range(len(dets)):
            if owner[d] is None:
                owner[d] = self._new_track(dets, d, cells[starts[d] : ends[d]], frame)
                self.tracks.append(owner[d])
        self._prune()

        confirmed = np.array([o.state is TrackState.CONFIRMED for o in owner], bool)
        ids = np.array([o.track_id for o in owner], np.int64)
        if confirmed.all():
            return dets.with_track_ids(ids)
        return dets[confirmed].with_track_ids(ids[confirmed])

    def confirmed_tracks(self) -> list[Track]:
        """Every track confirmed so far (finished and live), in order of their ids."""
        live = [t for t in self.tracks if t.track_id > 0]
        return sorted(self.finished + live, key=lambda t: t.track_id)

    # -- internals --------------------------------------------------------------------

    def _second_stage(self, t_idx, d_idx, predicted, dets: Detections):
        free_t = np.setdiff1d(np.arange(len(self.tracks)), t_idx)
        free_d = np.setdiff1d(np.arange(len(dets)), d_idx)
        centres = np.stack([self.tracks[i].centre_xz_m if predicted[i][1] is None else predicted[i][1][:2]
                            for i in free_t.tolist()])
        dist = np.linalg.norm(centres[:, None, :] - dets.centre_xz_m[free_d][None, :, :], axis=-1)
        rows, cols = linear_sum_assignment(np.where(dist <= self.config.distance_gate_m, dist, 1e9))
        ok = dist[rows, cols] <= self.config.distance_gate_m
        return np.concatenate([t_idx, free_t[rows[ok]]]), np.concatenate([d_idx, free_d[cols[ok]]])

    def _iou(self, predicted: list[np.ndarray], dets: Detections, det_area: np.ndarray) -> np.ndarray:
        if not self.tracks or len(dets) == 0:
            return np.zeros((len(self.tracks), len(dets)))
        cells = np.concatenate(predicted)
        index = np.repeat(np.arange(len(predicted)), [len(p) for p in predicted])
        return mask_iou(cells, index, len(predicted), dets.label_image, len(dets), det_area)

    def _predicted(self, track: Track):
        """The track's mask where it is expected now, with the predicted Kalman state."""
        if track.x is None:
            return track.cells, None, None
        F, Q = self._kalman[0], self._kalman[1]
        x, P = kalman_predict(track.x, track.P, F, Q)
        shift_m = x[:2] - track.centre_xz_m
        # +x → more columns, +z → fewer rows
        shift_rc = np.round(np.array([-shift_m[1], shift_m[0]]) / self.grid.res_m).astype(np.int64)
        return track.cells + shift_rc, x, P

    def _kalman_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """F, Q, H, R of the constant-velocity model on ``(x, z, vx, vz)``."""
        cfg = self.config
        dt = 1.0 / cfg.frame_rate_hz
        F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
        H = np.array([[1, 0, 0, 0], [0, 1, 0, 0]], dtype=float)
        # white-noise acceleration model, per axis
        block = cfg.process_noise * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        Q = np.zeros((4, 4))
        Q[np.ix_([0, 2], [0, 2])] = block
        Q[np.ix_([1, 3], [1, 3])] = block
        R = np.eye(2) * cfg.measurement_noise_m**2
        return F, Q, H, R

    def _new_track(self, dets: Detections, d: int, cells: np.ndarray, frame: int) -> Track:
        track = Track(track_id=0, state=TrackState.TENTATIVE, cells=cells, centre_xz_m=dets.centre_xz_m[d].copy())
        if self._kalman is not None:
            sd = self.config.measurement_noise_m
            track.x = np.array([dets.centre_xz_m[d, 0], dets.centre_xz_m[d, 1], 0.0, 0.0])
            track.P = np.diag([sd**2, sd**2, 10.0**2, 10.0**2])
        self._record(track, dets, d, cells, frame)
        return track

    def _observe(self, track: Track, dets: Detections, d: int, cells: np.ndarray, frame: int, predicted) -> None:
        if track.x is not None:
            _, x, P = predicted
            _, _, H, R = self._kalman
            track.x, track.P = kalman_update(x, P, dets.centre_xz_m[d], R, H)
        self._record(track, dets, d, cells, frame)

    def _record(self, track: Track, dets: Detections, d: int, cells: np.ndarray, frame: int) -> None:
        cfg = self.config
        track.cells = cells
        track.centre_xz_m = dets.centre_xz_m[d].copy()
        track.misses = 0
        track.frames.append(frame)
        track.centres_xz_m.append(track.centre_xz_m)
        track.sizes_lw_m.append(dets.size_lw_m[d].copy())
        track.yaws_rad.append(float(dets.yaw_rad[d]))
        score = float(dets.score[d])
        track.scores.append(score)
        track.score_sum += score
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
        # a ground point (x, h, z) maps to R (x, h, z) + t; keep the x and z rows
        R_xz = R[np.ix_([0, 2], [0, 2])]
        offset = R[[0, 2], 1] * self.config.camera_height_m + t[[0, 2]]
        centres = np.stack([tr.centre_xz_m for tr in self.tracks])
        warped = centres @ R_xz.T + offset
        # move each mask rigidly with its centre; its own rotation over one frame is negligible
        shift = np.round(np.stack([-(warped[:, 1] - centres[:, 1]), warped[:, 0] - centres[:, 0]], axis=1)
                         / self.grid.res_m).astype(np.int64)
        J = np.zeros((4, 4))
        J[:2, :2] = R_xz
        J[2:, 2:] = R_xz
        for i, track in enumerate(self.tracks):
            track.cells = track.cells + shift[i]
            track.centre_xz_m = warped[i]
            if track.x is not None:
                track.x = np.concatenate([track.x[:2] @ R_xz.T + offset, R_xz @ track.x[2:]])
                track.P = J @ track.P @ J.T
