"""Multi-object tracking of vehicle blobs by maximum-IoU association.

The per-frame contract (norfair, supervision): ``tracker = BlobTracker(config)``, then
``tracked = tracker.update(detections)`` every frame, also with zero detections, and
``tracker.reset()`` between sequences. Track ids are numbered per tracker instance, from 1,
when a track is confirmed.

Knob names follow the IoU tracker (Bochinski et al. 2017: ``sigma_l``, ``sigma_h``,
``sigma_iou``), SORT (``max_age``, ``min_hits``) and ByteTrack (a second association pass
for low-score blobs) where they mean the same.

The live tracks are held as stacked arrays (one row per track: Kalman state and
covariance, centre, counters, class votes; one array of all mask cells with their owner),
so that a frame costs a fixed number of array operations whatever the number of tracks.
:attr:`BlobTracker.tracks` and :meth:`BlobTracker.confirmed_tracks` give per-track
:class:`Track` views, built on demand from the per-frame history.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from layout.errors import BevappsError
from layout.grid import BevGrid
from tracking.associate import ASSOCIATIONS, distance_assign, get_association
from tracking.blobs import BlobConfig
from tracking.classes import VEHICLE_CLASSES
from tracking.kalman import ConstantVelocityModel
from tracking.types import Detections

__all__ = ["MOTION_MODELS", "PRESETS", "BlobTracker", "Track", "TrackHistory", "TrackState", "TrackerConfig", "preset"]

MOTION_MODELS = ("none", "kalman")


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (see ``configs/tracking.toml`` for a documented file).

    association: ``"greedy-iou"`` (the paper's maximum-overlap association) or
    ``"hungarian-iou"``. sigma_iou: minimum mask IoU of a match. sigma_l: blobs whose
    score is below it are ignored. sigma_high: blobs scoring at least this are associated
    first and may start tracks; blobs between sigma_l and sigma_high are only matched to
    the tracks that the first pass left, in a second pass (ByteTrack's low-score recovery),
    and never start a track (0: one pass over every blob). sigma_h: a track is confirmed
    only when its mean blob score reaches it (track-level confidence). sigma_report: a
    confirmed track's box is reported in a frame only when its blob scores at least this
    (the low-score blobs below it still keep the track alive). min_hits: matched frames
    before a track is confirmed. max_age: frames a track survives without a match
    (coasting on its prediction; not reported). motion: ``"none"`` (the previous mask as
    it was) or ``"kalman"`` (a constant-velocity Kalman filter shifts the mask to the
    predicted centre). ego_motion: warp previous masks and states into the current frame
    when the caller passes the ego motion. frame_rate_hz: for the Kalman filter's time
    step. process_noise / measurement_noise_m: Kalman filter noise (acceleration spectral
    density in m²/s³, position noise standard deviation in m). camera_height_m: height of
    the camera above the road, for ego-motion warping. distance_gate_m: a second stage of
    each pass matches what IoU left by predicted-centre distance up to this (0 = off).
    """

    association: str = "hungarian-iou"
    sigma_iou: float = 0.05
    sigma_l: float = 0.0
    sigma_high: float = 0.0
    sigma_h: float = 0.0
    sigma_report: float = 0.0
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
        for name in ("sigma_l", "sigma_high", "sigma_h", "sigma_report"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise BevappsError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.min_hits < 1 or self.max_age < 0:
            raise BevappsError(f"need min_hits >= 1 and max_age >= 0, got {self.min_hits}, {self.max_age}")
        if self.distance_gate_m < 0:
            raise BevappsError(f"distance_gate_m must be >= 0, got {self.distance_gate_m}")
        if self.frame_rate_hz <= 0 or self.process_noise <= 0 or self.measurement_noise_m <= 0:
            raise BevappsError("frame_rate_hz, process_noise and measurement_noise_m must be positive")


#: Named configurations. ``paper``: MonoLayout's method and nothing else — connected
#: components and greedy max-IoU between consecutive frames. ``default``: see docs/tracking.md
#: for what each option adds and the measurements behind the choice.
PRESETS: dict[str, TrackerConfig] = {
    "paper": TrackerConfig(association="greedy-iou", sigma_iou=1e-9, min_hits=1, max_age=0),
    "default": TrackerConfig(
        association="hungarian-iou",
        sigma_iou=0.05,
        sigma_h=0.797,  # the occupancy of a raw PointRCNN score of 4 (bevapps.sources.score_to_occupancy)
        sigma_high=0.797,  # blobs below the confirmation score only extend tracks (second pass)
        min_hits=3,
        max_age=3,
        motion="kalman",
        ego_motion=True,
        distance_gate_m=2.5,
        blobs=BlobConfig(split="size-prior", edge_completion=True, score="peak", vehicle_class="footprint",
                         footprint="moments"),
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
    """One vehicle's track (a view built from the tracker's history).

    ``frames`` and the per-frame lists hold every matched observation (tentative ones
    included, so that offline writers can report a track from its first frame), each in
    the camera frame of its own frame. ``class_name``: the track's vehicle class, the
    majority of its blobs' footprint classes so far.
    """

    track_id: int  # 0 until confirmed
    state: TrackState
    frames: list[int] = field(default_factory=list)
    centres_xz_m: list[np.ndarray] = field(default_factory=list)
    sizes_lw_m: list[np.ndarray] = field(default_factory=list)
    yaws_rad: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    misses: int = 0
    confirmed_at: int | None = None
    class_name: str = "Car"

    @property
    def hits(self) -> int:
        return len(self.frames)

    @property
    def mean_score(self) -> float:
        return float(np.mean(self.scores)) if self.scores else 0.0


@dataclass(frozen=True, eq=False)
class TrackHistory:
    """Every recorded observation of the confirmed tracks, one array per field (length N),
    ordered by track id then frame: frame, track_id, centre_xz_m (N, 2), size_lw_m (N, 2),
    yaw_rad, score (the blob's), confirmed_at (the track's confirmation frame),
    class_id (the track's final class) and mean_score (the track's mean blob score)."""

    frame: np.ndarray
    track_id: np.ndarray
    centre_xz_m: np.ndarray
    size_lw_m: np.ndarray
    yaw_rad: np.ndarray
    score: np.ndarray
    confirmed_at: np.ndarray
    class_id: np.ndarray
    mean_score: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)


# the columns of the per-track float array (one row per live track)
_STATE = slice(0, 4)  # x, z, vx, vz (m, m/s), current ego frame
_COV = slice(4, 7)  # Kalman covariance (a, b, c), see tracking.kalman
_MASK_AT = slice(7, 9)  # the centre the track's mask belongs to (last observation, or the prediction)
_HITS, _SCORE = 9, 10  # matched frames, sum of the matched blobs' scores
_VOTES = slice(11, 11 + len(VEHICLE_CLASSES))  # matched blobs per footprint class
_SEEN = _VOTES.stop  # the update() call of the last match
_COLUMNS = _SEEN + 1
_UID, _TID, _CONFIRMED_AT = 0, 1, 2  # the int64 per-track array: internal serial, id (0 = tentative)


class BlobTracker:
    """Track vehicle blobs over time by mask IoU (optionally Kalman-predicted, ego-compensated)."""

    def __init__(self, config: TrackerConfig | None = None, grid: BevGrid | None = None):
        self.config = config or TrackerConfig()
        self.grid = grid or BevGrid()
        cfg = self.config
        self._associate = get_association(cfg.association)
        self._kalman = (ConstantVelocityModel(1.0 / cfg.frame_rate_hz, cfg.process_noise, cfg.measurement_noise_m)
                        if cfg.motion == "kalman" else None)
        # the whole predict step is one affine map of the rows, x @ B + b: the motion model
        # (state and covariance), the mask's centre moving to the predicted position, the
        # counters unchanged; the state block is rebuilt per frame when the ego moves
        B = np.eye(_COLUMNS)
        b = np.zeros(_COLUMNS)
        if self._kalman is not None:
            B[:7, :7], b[:7] = self._kalman.predict_map()
        B[:, _MASK_AT] = B[:, 0:2]
        b[_MASK_AT] = b[0:2]
        self._B, self._b = B, b
        self._dt = 1.0 / cfg.frame_rate_hz
        # where the rotation goes in B: rows 0–3 of columns x, z, (mask x, mask z) and vx, vz
        self._warp_index = np.array([r * _COLUMNS + c for r, c in (
            (0, 0), (0, 1), (0, 7), (0, 8), (1, 0), (1, 1), (1, 7), (1, 8),
            (2, 0), (2, 1), (2, 7), (2, 8), (2, 2), (2, 3), (3, 0), (3, 1), (3, 7), (3, 8), (3, 2), (3, 3))])
        self._to_cells = np.array([1.0, -1.0]) / self.grid.res_m  # (dx, dz) m → (d col, d row) cells
        # masks are flat indices into the grid padded by _margin cells on every side, so that
        # a shifted mask needs no bounds check: a mask moves at most _max_shift cells (5 m) a
        # frame, an implausible relative motion in 0.1 s, for at most max_age + 1 frames
        n = self.grid.size
        self._max_shift = max(1, int(5.0 / self.grid.res_m))
        self._margin = self._max_shift * (cfg.max_age + 1)
        self._stride = n + 2 * self._margin
        # this frame's label image, centred (int16 while every label fits: a smaller buffer)
        label_type = np.int16 if n * n // 2 + 1 < np.iinfo(np.int16).max else np.int32
        self._padded = np.zeros((self._stride, self._stride), label_type)
        self._flat_offset = self._margin * (self._stride + 1)
        self._flat_step = np.array([1.0, float(self._stride)])  # (d col, d row) → flat index step
        k = len(VEHICLE_CLASSES)
        # what one matched blob adds to (hits, score sum, votes), by class (the score is filled in)
        self._increment = np.concatenate([np.ones((k, 1)), np.zeros((k, 1)), np.eye(k)], axis=1)
        self._classes = cfg.blobs.vehicle_class != "none"
        self._no_track = np.zeros((1, 3), np.int64)  # the row that owner −1 (no track) picks
        self.reset()

    def reset(self) -> None:
        """Forget all tracks (call between sequences); ids restart at 1."""
        self._kf = np.zeros((0, _COLUMNS))  # see the column slices above
        self._I = np.zeros((0, 3), np.int64)  # uid, track id (0 = tentative), confirmed at
        self._cells = np.zeros(0, np.int64)  # every live track's mask cell, flat index into _padded
        self._owner = np.zeros(0, np.int64)  # the track (row) each cell belongs to
        self._area = np.zeros(0, np.int64)  # cells per track
        self._step = 0  # update() calls so far: a track's misses are _step − its _SEEN
        self._tentative = 0
        self._next_uid = 1
        self._next_id = 1
        # history: per frame (frame, uid per detection (0 = not kept), the detections' arrays)
        self._log: list[tuple] = []
        self._ended: dict[int, tuple[int, int, int, float]] = {}  # uid → (id, confirmed_at, class, mean score)
        self._views: dict[int, Track] = {}
        self._synced = 0
        self._last_frame: int | None = None  # update() refuses frames out of order

    # -- public API -------------------------------------------------------------------

    def update(self, detections: Detections, cur_T_prev: np.ndarray | None = None) -> Detections:
        """Associate one frame's detections; returns those of confirmed tracks, with
        ``track_id`` and the track's ``class_id``.

        cur_T_prev: optional (4, 4) rigid transform from the previous frame's camera frame
        to this frame's (ego motion), used when ``config.ego_motion`` is on.
        """
        if not isinstance(detections, Detections):
            raise BevappsError(f"update() expects Detections, got {type(detections).__name__}")
        if detections.grid is not self.grid and detections.grid != self.grid:
            raise BevappsError(f"detections are on {detections.grid}, the tracker on {self.grid}")
        if self._last_frame is not None and detections.frame <= self._last_frame:
            raise BevappsError(f"update(): frame {detections.frame} after frame {self._last_frame}: frames must be "
                               "given in increasing order (call reset() between sequences)")
        self._last_frame = int(detections.frame)
        cfg = self.config
        dets = detections
        if cfg.sigma_l > 0 and (detections.score < cfg.sigma_l).any():
            dets = detections[detections.score >= cfg.sigma_l]
        warp = self._warp(cur_T_prev) if cfg.ego_motion and cur_T_prev is not None else None
        num_tracks, num_dets = len(self._kf), len(dets)
        if num_tracks == 0 and num_dets == 0:
            return dets
        self._step += 1
        if num_tracks:
            self._predict(warp)

        # associate: the high-score blobs first, then the low-score ones with what is left
        if num_tracks and num_dets:
            n, m = self.grid.size, self._margin
            self._padded[m:m + n, m:m + n] = dets.label_image
            t_idx, d_idx, new = self._associate_frame(dets)
        else:
            t_idx = d_idx = _EMPTY
            new = np.arange(num_dets) if cfg.sigma_high <= 0 else np.flatnonzero(dets.score >= cfg.sigma_high)

        # update the matched tracks (the others coast), start new ones, rebuild the masks
        owner_of_det = np.full(num_dets, -1, np.int64)
        if len(t_idx):
            owner_of_det[d_idx] = t_idx
            self._observe(t_idx, d_idx, dets)
        if len(new):
            owner_of_det[new] = np.arange(num_tracks, num_tracks + len(new))
            self._start(dets, new)
        owned = len(d_idx) + len(new) == num_dets  # every blob has a track
        self._rebuild_masks(dets, owner_of_det, owned, num_tracks - len(t_idx), t_idx)
        if self._tentative:
            self._confirm(dets.frame)

        rows = (self._I if owned else np.concatenate([self._I, self._no_track]))[owner_of_det]
        ids = rows[:, _TID]
        self._log.append((dets.frame, rows[:, _UID], dets.centre_xz_m, dets.size_lw_m, dets.yaw_rad, dets.score))
        if self._classes and len(self._kf):  # the tracks' classes (owner −1 picks the last row, never reported)
            cls = self._kf[owner_of_det, _VOTES].argmax(axis=1)
        else:
            cls = dets.class_id
        if len(t_idx) < num_tracks and _min(self._kf[:, _SEEN]) < self._step - cfg.max_age:
            self._prune()  # only a track that coasted this frame can have grown too old

        if owned and not self._tentative and cfg.sigma_report <= 0:  # every blob's track is confirmed
            return dets._with_tracks(ids, cls)
        report = ids > 0
        if cfg.sigma_report > 0:
            report &= dets.score >= cfg.sigma_report
        if _all(report):
            return dets._with_tracks(ids, cls)
        keep = report.nonzero()[0]
        return dets._subset_tracked(keep, ids[keep], cls[keep])

    @property
    def tracks(self) -> list[Track]:
        """The live tracks (tentative, confirmed and coasting), as :class:`Track` views."""
        self._sync_views()
        return [self._views[u] for u in self._I[:, _UID].tolist()]

    def confirmed_tracks(self) -> list[Track]:
        """Every track confirmed so far (ended and live), in order of their ids."""
        self._sync_views()
        out = [v for v in self._views.values() if v.track_id > 0]
        return sorted(out, key=lambda t: t.track_id)

    def kalman_states(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """``{track id: (state (4,) = (x, z, vx, vz), covariance (4, 4))}`` of the live
        confirmed tracks (for inspection and tests; empty without the Kalman filter)."""
        if self._kalman is None:
            return {}
        live = self._I[:, _TID] > 0
        covariances = self._kalman.full_covariance(self._kf[live, _COV])
        return {int(i): (s.copy(), c) for i, s, c in zip(self._I[live, _TID], self._kf[live, _STATE], covariances)}

    def history(self) -> TrackHistory:
        """Every recorded observation of the tracks confirmed so far (:class:`TrackHistory`)."""
        live = self._I[:, _TID] > 0
        uid_table = np.concatenate([np.fromiter(self._ended.keys(), np.int64, len(self._ended)),
                                    self._I[live, _UID]])
        info = np.array(list(self._ended.values()), np.float64).reshape(-1, 4)
        if live.any():
            kf = self._kf[live]
            info = np.concatenate([info, np.stack([self._I[live, _TID], self._I[live, _CONFIRMED_AT],
                                                   kf[:, _VOTES].argmax(axis=1), kf[:, _SCORE] / kf[:, _HITS]],
                                                  axis=1)])
        if not self._log or len(uid_table) == 0:
            z = np.zeros(0)
            zi = z.astype(np.int64)
            return TrackHistory(zi, zi, np.zeros((0, 2)), np.zeros((0, 2)), z, z, zi, zi, z)
        order = np.argsort(uid_table)
        uid_table, info = uid_table[order], info[order]
        frames = np.concatenate([np.full(len(r[1]), r[0], np.int64) for r in self._log])
        uid = np.concatenate([r[1] for r in self._log])
        pos = np.clip(np.searchsorted(uid_table, uid), 0, len(uid_table) - 1)
        keep = np.flatnonzero(uid_table[pos] == uid)
        pos = pos[keep]
        order = np.lexsort((frames[keep], info[pos, 0]))
        pick, pos = keep[order], pos[order]

        def column(i: int) -> np.ndarray:
            return np.concatenate([r[i] for r in self._log])[pick]

        return TrackHistory(
            frame=frames[pick], track_id=info[pos, 0].astype(np.int64), centre_xz_m=column(2),
            size_lw_m=column(3), yaw_rad=column(4), score=column(5), confirmed_at=info[pos, 1].astype(np.int64),
            class_id=info[pos, 2].astype(np.int64), mean_score=info[pos, 3],
        )

    # -- one frame, in steps ----------------------------------------------------------

    def _warp(self, cur_T_prev) -> tuple[float, ...]:
        """The ego motion on the ground plane as Python floats (r00, r01, r10, r11, ox, oz):
        a ground point (x, z) of the previous frame lands at R (x, z) + o in this one."""
        m = np.asarray(cur_T_prev, dtype=np.float64)
        if m.shape != (4, 4):
            raise BevappsError(f"cur_T_prev must be a finite (4, 4) transform, got shape {m.shape}")
        rows = m.tolist()
        if not math.isfinite(sum(rows[0]) + sum(rows[1]) + sum(rows[2]) + sum(rows[3])):  # NaN and inf spread
            raise BevappsError("cur_T_prev must be a finite (4, 4) transform, got non-finite values")
        (r00, r01, r02, t0), _, (r20, r21, r22, t2), _ = rows
        h = self.config.camera_height_m
        # a ground point (x, h, z) maps to R (x, h, z) + t; keep the x and z rows
        return r00, r02, r20, r22, r01 * h + t0, r21 * h + t2

    def _predict(self, warp) -> None:
        """Move every track into this frame (ego motion, then the motion model) and shift
        its mask by the predicted displacement of its centre."""
        B, b = self._B, self._b
        if warp is not None:
            # state' = F J state + (o, 0), J = diag(R, R): the transpose of [[R, dt R], [0, R]]
            # (tracking.kalman.ConstantVelocityModel.predict_map, written out for speed;
            # without the Kalman filter, F = I and only the position moves)
            r00, r01, r10, r11, ox, oz = warp
            dt = self._dt if self._kalman is not None else 0.0
            B, b = B.copy(), b.copy()
            B.flat[self._warp_index] = (r00, r10, r00, r10, r01, r11, r01, r11,
                                        dt * r00, dt * r10, dt * r00, dt * r10, r00, r10,
                                        dt * r01, dt * r11, dt * r01, dt * r11, r01, r11)
            b[0], b[1], b[7], b[8] = ox, oz, ox, oz
        elif self._kalman is None:
            return
        old = self._kf
        self._kf = old @ B + b
        shift = np.rint((self._kf[:, _MASK_AT] - old[:, _MASK_AT]) * self._to_cells)  # (d col, d row)
        np.minimum(np.maximum(shift, -self._max_shift, out=shift), self._max_shift, out=shift)
        self._cells = self._cells + (shift @ self._flat_step).astype(np.int64)[self._owner]

    def _associate_frame(self, dets: Detections):
        """Matched (track, detection) index pairs and the detections that start tracks."""
        cfg = self.config
        num_tracks, num_dets = len(self._kf), len(dets)
        iou = self._iou(num_dets, dets.instance_counts())
        centre_pred = self._kf[:, 0:2]
        high = dets.score >= cfg.sigma_high if cfg.sigma_high > 0 else None
        if high is None or _all(high):
            t_idx, d_idx = self._match(iou, centre_pred, dets.centre_xz_m, None, None)
            if len(d_idx) == num_dets:
                return t_idx, d_idx, _EMPTY
            unmatched = np.ones(num_dets, bool)
        else:
            hi = np.flatnonzero(high)
            t_idx, d_idx = self._match(iou[:, hi], centre_pred, dets.centre_xz_m[hi], None, hi)
            if len(t_idx) < num_tracks:  # second pass: the low-score blobs, the tracks left over
                lo = np.flatnonzero(~high)
                free = _complement(t_idx, num_tracks)
                t2, d2 = self._match(iou[np.ix_(free, lo)], centre_pred[free], dets.centre_xz_m[lo], free, lo)
                if len(t2):
                    t_idx, d_idx = np.concatenate([t_idx, t2]), np.concatenate([d_idx, d2])
            unmatched = high.copy()
        unmatched[d_idx] = False
        return t_idx, d_idx, unmatched.nonzero()[0]

    def _iou(self, num_dets: int, det_area: np.ndarray) -> np.ndarray:
        """(T, K) mask IoU of the (predicted) track masks with this frame's blobs, by
        counting (as :func:`tracking.associate.mask_iou`, on flat indices)."""
        num_tracks = len(self._kf)
        det = self._padded.ravel()[self._cells]
        joint = np.bincount(self._owner * (num_dets + 1) + det, minlength=num_tracks * (num_dets + 1))
        inter = joint.reshape(num_tracks, num_dets + 1)[:, 1:]
        return inter / (self._area[:, None] + det_area - inter)  # the union is at least the blob's area ≥ 1

    def _match(self, iou, centre_pred, det_xz, track_rows, det_rows):
        """One pass: IoU association, then centre distance for what it left. ``iou``,
        ``centre_pred`` and ``det_xz`` are restricted to the candidates; returns indices
        mapped through ``track_rows`` and ``det_rows`` (None: identity)."""
        t, d = self._associate(iou, self.config.sigma_iou)
        gate = self.config.distance_gate_m
        if gate > 0 and len(t) < min(iou.shape):
            free_t, free_d = _complement(t, iou.shape[0]), _complement(d, iou.shape[1])
            t2, d2 = distance_assign(centre_pred[free_t], det_xz[free_d], gate)
            if len(t2):
                t, d = np.concatenate([t, free_t[t2]]), np.concatenate([d, free_d[d2]])
        return (t if track_rows is None else track_rows[t]), (d if det_rows is None else det_rows[d])

    def _observe(self, t_idx: np.ndarray, d_idx: np.ndarray, dets: Detections) -> None:
        """Kalman update and counters of the matched tracks (the others coast on their
        prediction): one gather, the update of the gathered rows, one scatter."""
        G = self._kf[t_idx]
        z = dets.centre_xz_m[d_idx]
        if self._kalman is not None:
            self._kalman.update(G, z)
        else:
            G[:, 0:2] = z
        G[:, _MASK_AT] = z
        G[:, _HITS:_SEEN] += self._counts(dets)[d_idx]
        G[:, _SEEN] = self._step
        self._kf[t_idx] = G

    def _counts(self, dets: Detections) -> np.ndarray:
        """(K, 2 + classes): what one observation adds to hits, score sum and class votes."""
        inc = self._increment[dets.class_id]  # (1, 0, one-hot class), a copy
        inc[:, 1] = dets.score
        return inc

    def _start(self, dets: Detections, new: np.ndarray) -> None:
        k = len(new)
        rows = np.zeros((k, _COLUMNS))
        centre = dets.centre_xz_m[new]
        rows[:, 0:2] = centre
        rows[:, _MASK_AT] = centre
        if self._kalman is not None:
            rows[:, :7] = self._kalman.initial(centre)
        rows[:, _HITS:_SEEN] = self._counts(dets)[new]
        rows[:, _SEEN] = self._step
        ints = np.zeros((k, 3), np.int64)
        ints[:, _UID] = np.arange(self._next_uid, self._next_uid + k)
        ints[:, _CONFIRMED_AT] = -1
        self._next_uid += k
        self._tentative += k
        self._kf = np.concatenate([self._kf, rows])
        self._I = np.concatenate([self._I, ints])

    def _rebuild_masks(self, dets: Detections, owner_of_det, owned: bool, num_coasting: int,
                       t_idx: np.ndarray) -> None:
        """Masks of this frame: each matched or new track takes its blob's cells; a coasting
        track keeps its (shifted) mask."""
        det_cells = dets.instance_cells()[0]
        cells = det_cells[:, 0] * self._stride + det_cells[:, 1] + self._flat_offset
        cell_owner = owner_of_det.repeat(dets.instance_counts())
        if not owned:
            sel = cell_owner >= 0
            cells, cell_owner = cells[sel], cell_owner[sel]
        if num_coasting:  # coasting tracks keep their masks
            coast = np.ones(len(t_idx) + num_coasting, bool)
            coast[t_idx] = False
            sel = coast[self._owner]
            cells = np.concatenate([cells, self._cells[sel]])
            cell_owner = np.concatenate([cell_owner, self._owner[sel]])
        self._cells, self._owner = cells, cell_owner
        self._area = np.bincount(cell_owner, minlength=len(self._kf))

    def _confirm(self, frame: int) -> None:
        """Give ids to the tentative tracks that now qualify (in row order)."""
        cfg = self.config
        kf = self._kf
        ok = (self._I[:, _TID] == 0) & (kf[:, _SEEN] == self._step) & (kf[:, _HITS] >= cfg.min_hits)
        ok &= kf[:, _SCORE] >= cfg.sigma_h * kf[:, _HITS]
        rows = np.flatnonzero(ok)
        if len(rows):
            self._I[rows, _TID] = np.arange(self._next_id, self._next_id + len(rows))
            self._I[rows, _CONFIRMED_AT] = frame
            self._next_id += len(rows)
            self._tentative -= len(rows)

    def _prune(self) -> None:
        kf, I = self._kf, self._I
        dead = kf[:, _SEEN] < self._step - self.config.max_age
        for r in np.flatnonzero(dead).tolist():
            if I[r, _TID] > 0:
                self._ended[int(I[r, _UID])] = (int(I[r, _TID]), int(I[r, _CONFIRMED_AT]),
                                                int(kf[r, _VOTES].argmax()), float(kf[r, _SCORE] / kf[r, _HITS]))
            else:
                self._tentative -= 1
        keep = ~dead
        remap = np.cumsum(keep) - 1
        cell_keep = keep[self._owner]
        self._cells = self._cells[cell_keep]
        self._owner = remap[self._owner[cell_keep]]
        self._kf, self._I, self._area = kf[keep], I[keep], self._area[keep]

    # -- Track views ------------------------------------------------------------------

    def _sync_views(self) -> None:
        views = self._views
        for frame, uid, centre, size, yaw, score in self._log[self._synced:]:
            for k in np.flatnonzero(uid > 0).tolist():
                u = int(uid[k])
                view = views.get(u)
                if view is None:
                    view = views[u] = Track(track_id=0, state=TrackState.TENTATIVE)
                view.frames.append(frame)
                view.centres_xz_m.append(centre[k])
                view.sizes_lw_m.append(size[k])
                view.yaws_rad.append(float(yaw[k]))
                view.scores.append(float(score[k]))
        self._synced = len(self._log)
        live = set(self._I[:, _UID].tolist())
        for u in [u for u in views if u not in live]:
            ended = self._ended.get(u)
            if ended is None:
                del views[u]  # never confirmed: gone for good
            else:
                v = views[u]
                v.track_id, v.confirmed_at, v.class_name = ended[0], ended[1], VEHICLE_CLASSES[ended[2]]
                v.state = TrackState.LOST
                v.misses = self.config.max_age + 1
        cls = self._kf[:, _VOTES].argmax(axis=1).tolist()
        for (u, tid, at), seen, c in zip(self._I.tolist(), self._kf[:, _SEEN].tolist(), cls):
            misses = self._step - int(seen)
            v = views[u]
            v.track_id, v.misses, v.class_name = tid, int(misses), VEHICLE_CLASSES[c]
            v.confirmed_at = at if tid > 0 else None
            v.state = TrackState.TENTATIVE if tid == 0 else TrackState.CONFIRMED if misses == 0 else TrackState.LOST


_EMPTY = np.zeros(0, np.int64)
_min, _all = np.minimum.reduce, np.logical_and.reduce


def _complement(idx: np.ndarray, n: int) -> np.ndarray:
    """0…n−1 without ``idx``."""
    keep = np.ones(n, bool)
    keep[idx] = False
    return keep.nonzero()[0]
