"""Multi-object tracking of vehicle blobs by maximum-IoU association.

The per-frame contract (norfair, supervision): ``tracker = BlobTracker(config)``, then
``tracked = tracker.update(detections)`` every frame, also with zero detections, and
``tracker.reset()`` between sequences. Track ids are numbered per tracker instance, from 1,
when a track is confirmed.

The settings and presets live in :mod:`tracking.config`, the per-frame record and the
:class:`~tracking.history.Track` / :class:`~tracking.history.TrackHistory` views built from
it in :mod:`tracking.history`; both are re-exported here.

The live tracks are held as stacked arrays (one row per track: Kalman state and
covariance, centre, counters, class votes; one array of all mask cells with their owner),
so that a frame costs a fixed number of array operations whatever the number of tracks.
:attr:`BlobTracker.tracks` and :meth:`BlobTracker.confirmed_tracks` give per-track
:class:`Track` views, built on demand from the per-frame history. With ``reidentify``, the
confirmed tracks that end go to :class:`tracking.reid.LostTracks`, and a track confirmed
where one of them is predicted takes its id (and its class votes).
"""

from __future__ import annotations


import numpy as np

from bevcore.errors import BevappsError
from layout.grid import BevGrid
from tracking.associate import distance_assign, get_association
from tracking.classes import VEHICLE_CLASSES
from tracking.config import MOTION_MODELS, PRESETS, TrackerConfig, preset
from tracking.history import Track, TrackHistory, TrackLog, TrackState
from tracking.kalman import ConstantVelocityModel, check_rigid_motion
from tracking.reid import LostTracks
from tracking.types import Detections

__all__ = ["MOTION_MODELS", "PRESETS", "BlobTracker", "Track", "TrackHistory", "TrackState", "TrackerConfig", "preset"]


# the columns of the per-track float array (one row per live track)
_STATE = slice(0, 4)  # x, z, vx, vz (m, m/s), current ego frame
_COV = slice(4, 7)  # Kalman covariance (a, b, c), see tracking.kalman
_MASK_AT = slice(7, 9)  # the centre the track's mask belongs to (last observation, or the prediction)
_HITS, _SCORE = 9, 10  # matched frames, sum of the matched blobs' scores
_VOTES = slice(11, 11 + len(VEHICLE_CLASSES))  # matched blobs per footprint class
_SEEN = _VOTES.stop  # the update() call of the last match
_SHIFT = slice(_SEEN + 1, _SEEN + 3)  # scratch: the mask's shift in this frame's predict, (d col, d row) cells
_COLUMNS = _SHIFT.stop
_UID, _TID, _CONFIRMED_AT = 0, 1, 2  # the int64 per-track array: internal serial, id (0 = tentative)


class BlobTracker:
    """Track vehicle blobs over time by mask IoU (optionally Kalman-predicted, ego-compensated).

    Args:
        config: the settings (default ``TrackerConfig()``; see :func:`preset`).
        grid: the BEV grid the detections are on (default ``BevGrid()``, 128² over 40 m).
    """

    def __init__(self, config: TrackerConfig | None = None, grid: BevGrid | None = None):
        self.config = config or TrackerConfig()
        self.grid = grid or BevGrid()
        cfg = self.config
        self._associate = get_association(cfg.association)
        self._kalman = (ConstantVelocityModel(1.0 / cfg.frame_rate_hz, cfg.process_noise, cfg.measurement_noise_m)
                        if cfg.motion == "kalman" else None)
        # the whole predict step is one affine map of the rows, x @ B + b: the motion model
        # (state and covariance), the mask's centre moving to the predicted position and that
        # move in cells (the _SHIFT columns), the counters unchanged; the entries that hold
        # the ego rotation are rewritten per frame when the ego moves (see _predict)
        self._dt = 1.0 / cfg.frame_rate_hz
        self._to_cells = np.array([1.0, -1.0]) / self.grid.res_m  # (dx, dz) m → (d col, d row) cells
        B = np.eye(_COLUMNS)
        b = np.zeros(_COLUMNS)
        if self._kalman is not None:
            B[:7, :7], b[:7] = self._kalman.predict_map()
        B[:, _MASK_AT] = B[:, 0:2]
        b[_MASK_AT] = b[0:2]
        B[:, _SHIFT] = (B[:, _MASK_AT] - np.eye(_COLUMNS)[:, _MASK_AT]) * self._to_cells
        b[_SHIFT] = b[_MASK_AT] * self._to_cells
        self._B, self._b = B, b
        mx, mz, sx, sz = _MASK_AT.start, _MASK_AT.start + 1, _SHIFT.start, _SHIFT.start + 1
        # where the rotation goes in B: rows 0–3 (x, z, vx, vz) of columns x, z, mask x, mask z,
        # shift x, shift z and (rows 2–3) vx, vz; the values in _predict follow this order
        self._warp_index = np.array([r * _COLUMNS + c for r in range(4) for c in (0, 1, mx, mz, sx, sz)]
                                    + [2 * _COLUMNS + 2, 2 * _COLUMNS + 3, 3 * _COLUMNS + 2, 3 * _COLUMNS + 3])
        self._offset_index = np.array([0, 1, mx, mz, sx, sz])  # where the ego offset goes in b
        # the map of a frame with ego motion: every entry the warp sets is rewritten each
        # time, so one pair of work arrays serves all frames
        self._B_warp, self._b_warp = B.copy(), b.copy()
        self._cx, self._cz = self._to_cells.tolist()
        # masks are flat indices into the grid padded by _margin cells on every side, so that
        # a shifted mask needs no bounds check: a mask moves at most _max_shift cells (5 m) a
        # frame, an implausible relative motion in 0.1 s, for at most max_age + 1 frames
        n = self.grid.size
        self._max_shift = max(1, int(5.0 / self.grid.res_m))
        self._margin = self._max_shift * (cfg.max_age + 1)
        self._stride = n + 2 * self._margin
        # this frame's label image, centred (int32 as the blobs' own: a plain copy, no cast)
        self._padded = np.zeros((self._stride, self._stride), np.int32)
        self._padded_flat = self._padded.reshape(-1)  # a view
        self._flat_offset = self._margin * (self._stride + 1)
        self._flat_step = np.array([1.0, float(self._stride)])  # (d col, d row) → flat index step
        k = len(VEHICLE_CLASSES)
        # what one matched blob adds to (hits, score sum, votes), by class (the score is filled in)
        self._increment = np.concatenate([np.ones((k, 1)), np.zeros((k, 1)), np.eye(k)], axis=1)
        # the same as whole rows, for one contiguous addition in _observe: −0.0 (the exact
        # identity of IEEE addition, also for −0.0) in the columns that are not counters
        self._increment_row = np.full((k, _COLUMNS), -0.0)
        self._increment_row[:, _HITS:_SEEN] = self._increment
        self._classes = cfg.blobs.vehicle_class != "none"
        self._no_track = np.zeros((1, 3), np.int64)  # the row that owner −1 (no track) picks
        self._lost = LostTracks(self._dt, self.grid) if cfg.reidentify else None  # ended confirmed tracks (tracking.reid)
        self.reset()

    def reset(self) -> None:
        """Forget all tracks and the history (call between sequences); ids restart at 1."""
        self._kf = np.zeros((0, _COLUMNS))  # see the column slices above
        self._I = np.zeros((0, 3), np.int64)  # uid, track id (0 = tentative), confirmed at
        self._cells = np.zeros(0, np.int64)  # every live track's mask cell, flat index into _padded
        self._owner = np.zeros(0, np.int64)  # the track (row) each cell belongs to
        self._area = np.zeros(0, np.int64)  # cells per track
        self._step = 0  # update() calls so far: a track's misses are _step − its _SEEN
        self._tentative = 0
        self._next_uid = 1
        self._next_id = 1
        self._log = TrackLog()  # every frame's blobs and their tracks; the views and history
        self._last_frame: int | None = None  # update() refuses frames out of order
        if self._lost is not None:
            self._lost.reset()

    # -- public API -------------------------------------------------------------------

    def update(self, detections: Detections, cur_T_prev: np.ndarray | None = None) -> Detections:
        """Associate one frame's detections with the tracks (call every frame, also with none).

        Args:
            detections: this frame's blobs (K instances) on the tracker's grid; ``frame``
                must increase from call to call.
            cur_T_prev: optional (4, 4) rigid transform from the previous frame's camera
                frame to this frame's (ego motion, metres), used when ``config.ego_motion``
                is on.

        Returns:
            The detections of confirmed tracks reported this frame (M ≤ K), with
            ``track_id`` (M,) and the track's ``class_id`` (M,) filled in.

        Raises:
            BevappsError: not :class:`Detections`, another grid, a frame not after the
                previous one, or a ``cur_T_prev`` that is no finite rigid (4, 4) transform.
        """
        cfg = self.config  # the ego motion first: a refused call changes nothing (the frame is not seen)
        warp = self._warp(cur_T_prev) if cfg.ego_motion and cur_T_prev is not None else None
        self._check_input(detections)
        dets = detections
        if cfg.sigma_l > 0 and (detections.score < cfg.sigma_l).any():
            dets = detections[detections.score >= cfg.sigma_l]
        if self._lost is not None:
            self._lost.advance(warp)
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
            new = np.arange(num_dets) if cfg.sigma_high <= 0 else (dets.score >= cfg.sigma_high).nonzero()[0]

        # update the matched tracks (the others coast), start new ones, rebuild the masks
        owned = len(d_idx) + len(new) == num_dets  # every blob has a track
        owner_of_det = np.empty(num_dets, np.int64)  # the track (row) of each blob, −1 = none
        if not owned:
            owner_of_det.fill(-1)
        if len(t_idx):
            owner_of_det[d_idx] = t_idx
            self._observe(t_idx, d_idx, dets)
        if len(new):
            owner_of_det[new] = np.arange(num_tracks, num_tracks + len(new))
            self._start(dets, new)
        self._rebuild_masks(dets, owner_of_det, owned, num_tracks - len(t_idx), t_idx)
        if self._tentative:
            self._confirm(dets.frame)

        rows = (self._I if owned else np.concatenate([self._I, self._no_track])).take(owner_of_det, 0)
        ids = rows[:, _TID]
        self._log.record(dets.frame, rows[:, _UID], dets)
        if self._classes and len(self._kf):  # the tracks' classes (owner −1 picks the last row, never reported)
            cls = self._kf[:, _VOTES].take(owner_of_det, 0).argmax(axis=1)
        else:
            cls = dets.class_id
        if len(t_idx) < num_tracks and _min(self._kf[:, _SEEN]) < self._step - cfg.max_age:
            self._prune()  # only a track that coasted this frame can have grown too old

        if owned and not self._tentative and cfg.sigma_report <= 0:  # every blob's track is confirmed
            return dets.tracked(ids, cls)
        report = ids > 0
        if cfg.sigma_report > 0:
            report &= dets.score >= cfg.sigma_report
        if _all(report):
            return dets.tracked(ids, cls)
        keep = report.nonzero()[0]
        return dets.tracked_subset(keep, ids[keep], cls[keep])

    @property
    def tracks(self) -> list[Track]:
        """The live tracks (tentative, confirmed and coasting), as :class:`Track` views."""
        views = self._views()
        return [views[u] for u in self._I[:, _UID].tolist()]

    def confirmed_tracks(self) -> list[Track]:
        """Every track confirmed so far (ended and live), in order of their ids; a vehicle
        that was re-identified (``reidentify``) has one view per piece, with the same id."""
        out = [v for v in self._views().values() if v.track_id > 0]
        return sorted(out, key=lambda t: t.track_id)

    @property
    def motion_model(self) -> ConstantVelocityModel | None:
        """The Kalman filter's model (``None`` with ``motion = "none"``)."""
        return self._kalman

    def kalman_states(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """The Kalman filter of each live confirmed track (for inspection and tests).

        Returns:
            ``{track id: (state (4,) = (x, z, vx, vz) in m and m/s, covariance (4, 4))}``,
            in this frame's camera frame; empty without the Kalman filter.
        """
        if self._kalman is None:
            return {}
        live = self._I[:, _TID] > 0
        covariances = self._kalman.full_covariance(self._kf[live, _COV])
        return {int(i): (s.copy(), c) for i, s, c in zip(self._I[live, _TID], self._kf[live, _STATE], covariances)}

    def history(self) -> TrackHistory:
        """Every recorded observation of the tracks confirmed so far (:class:`TrackHistory`)."""
        live = self._I[:, _TID] > 0
        kf = self._kf[live]
        info = np.stack([self._I[live, _TID], self._I[live, _CONFIRMED_AT], kf[:, _VOTES].argmax(axis=1),
                         kf[:, _SCORE] / kf[:, _HITS]], axis=1)
        return self._log.history(self._I[live, _UID], info)

    # -- one frame, in steps ----------------------------------------------------------

    def _check_input(self, detections) -> None:
        """update()'s argument: Detections on this grid, after the previous frame."""
        if not isinstance(detections, Detections):
            raise BevappsError(f"update() expects Detections, got {type(detections).__name__}")
        if detections.grid is not self.grid and detections.grid != self.grid:
            raise BevappsError(f"detections are on {detections.grid}, the tracker on {self.grid}")
        if self._last_frame is not None and detections.frame <= self._last_frame:
            raise BevappsError(f"update(): frame {detections.frame} after frame {self._last_frame}: frames must be "
                               "given in increasing order (call reset() between sequences)")
        self._last_frame = int(detections.frame)

    def _warp(self, cur_T_prev) -> tuple[float, ...]:
        """The ego motion on the ground plane as Python floats (r00, r01, r10, r11, ox, oz):
        a ground point (x, z) of the previous frame lands at R (x, z) + o in this one."""
        (r00, r01, r02, t0), _, (r20, r21, r22, t2), _ = check_rigid_motion(cur_T_prev)
        h = self.config.camera_height_m
        # a ground point (x, h, z) maps to R (x, h, z) + t; keep the x and z rows
        return r00, r02, r20, r22, r01 * h + t0, r21 * h + t2

    def _predict(self, warp) -> None:
        """Move every track into this frame (ego motion, then the motion model) and shift
        its mask by the predicted displacement of its centre."""
        if warp is not None:
            # state' = F J state + (o, 0), J = diag(R, R): the transpose of [[R, dt R], [0, R]]
            # (tracking.kalman.ConstantVelocityModel.predict_map, written out for speed;
            # without the Kalman filter, F = I and only the position moves); the mask follows
            # the position, and the shift columns hold that move in cells
            r00, r01, r10, r11, ox, oz = warp
            dt = self._dt if self._kalman is not None else 0.0
            cx, cz = self._cx, self._cz
            B, b = self._B_warp, self._b_warp
            B.flat[self._warp_index] = (
                r00, r10, r00, r10, r00 * cx, r10 * cz,
                r01, r11, r01, r11, r01 * cx, r11 * cz,
                dt * r00, dt * r10, dt * r00, dt * r10, dt * r00 * cx, dt * r10 * cz,
                dt * r01, dt * r11, dt * r01, dt * r11, dt * r01 * cx, dt * r11 * cz,
                r00, r10, r01, r11)
            b[self._offset_index] = (ox, oz, ox, oz, ox * cx, oz * cz)
        elif self._kalman is None:
            return
        else:
            B, b = self._B, self._b
        kf = np.dot(self._kf, B)  # (the same product as kf @ B, with less call overhead)
        kf += b
        self._kf = kf
        shift = kf.take(_SHIFT_COLUMNS, 1)  # (d col, d row) cells, a contiguous copy
        np.rint(shift, out=shift)
        m = float(self._max_shift)
        np.minimum(np.maximum(shift, -m, out=shift), m, out=shift)
        self._cells += np.dot(shift, self._flat_step).astype(np.int64)[self._owner]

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
            hi = high.nonzero()[0]
            t_idx, d_idx = self._match(iou.take(hi, 1), centre_pred, dets.centre_xz_m.take(hi, 0), None, hi)
            if len(t_idx) < num_tracks:  # second pass: the low-score blobs, the tracks left over
                lo = (~high).nonzero()[0]
                free = _complement(t_idx, num_tracks)
                t2, d2 = self._match(iou.take(free, 0).take(lo, 1), centre_pred.take(free, 0),
                                     dets.centre_xz_m.take(lo, 0), free, lo)
                if len(t2):
                    t_idx, d_idx = np.concatenate([t_idx, t2]), np.concatenate([d_idx, d2])
            unmatched = high.copy()
        unmatched[d_idx] = False
        return t_idx, d_idx, unmatched.nonzero()[0]

    def _iou(self, num_dets: int, det_area: np.ndarray) -> np.ndarray:
        """(T, K) mask IoU of the (predicted) track masks with this frame's blobs, by
        counting (as :func:`tracking.associate.mask_iou`, on flat indices)."""
        num_tracks = len(self._kf)
        pair = self._owner * (num_dets + 1)  # (track, label) → track · (K + 1) + label
        pair += self._padded_flat.take(self._cells)
        joint = np.bincount(pair, minlength=num_tracks * (num_dets + 1))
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
            t2, d2 = distance_assign(centre_pred.take(free_t, 0), det_xz.take(free_d, 0), gate)
            if len(t2):
                t, d = np.concatenate([t, free_t[t2]]), np.concatenate([d, free_d[d2]])
        return (t if track_rows is None else track_rows[t]), (d if det_rows is None else det_rows[d])

    def _observe(self, t_idx: np.ndarray, d_idx: np.ndarray, dets: Detections) -> None:
        """Kalman update and counters of the matched tracks (the others coast on their
        prediction): one gather, the update of the gathered rows, one scatter."""
        G = self._kf.take(t_idx, 0)
        z = dets.centre_xz_m.take(d_idx, 0)
        if self._kalman is not None:
            self._kalman.update(G, z)
        else:
            G[:, 0:2] = z
        inc = self._increment_row.take(dets.class_id, 0)  # (K, columns): hits, score, votes; −0.0 elsewhere
        inc[:, _SCORE] = dets.score
        G += inc.take(d_idx, 0)
        G[:, _MASK_AT] = z
        G[:, _SEEN] = self._step
        self._kf[t_idx] = G

    def _counts(self, dets: Detections) -> np.ndarray:
        """(K, 2 + classes): what one observation adds to hits, score sum and class votes."""
        inc = self._increment.take(dets.class_id, 0)  # (1, 0, one-hot class), a copy
        inc[:, 1] = dets.score
        return inc

    def _start(self, dets: Detections, new: np.ndarray) -> None:
        k = len(new)
        rows = np.zeros((k, _COLUMNS))
        centre = dets.centre_xz_m.take(new, 0)
        rows[:, 0:2] = centre
        rows[:, _MASK_AT] = centre
        if self._kalman is not None:
            rows[:, :7] = self._kalman.initial(centre)
        rows[:, _HITS:_SEEN] = self._counts(dets).take(new, 0)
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
        counts = dets.instance_counts()
        cells = det_cells[:, 0] * self._stride + det_cells[:, 1] + self._flat_offset
        cell_owner = owner_of_det.repeat(counts)
        # cells per track: a matched or new track has its blob's, a coasting one keeps its own
        area = np.empty(len(self._kf), np.int64)
        if num_coasting:
            area[:len(self._area)] = self._area
        if not owned:
            sel = cell_owner >= 0
            cells, cell_owner = cells[sel], cell_owner[sel]
            sel = owner_of_det >= 0
            owner_of_det, counts = owner_of_det[sel], counts[sel]
        area[owner_of_det] = counts
        if num_coasting:  # coasting tracks keep their masks
            coast = np.ones(len(t_idx) + num_coasting, bool)
            coast[t_idx] = False
            sel = coast[self._owner]
            cells = np.concatenate([cells, self._cells[sel]])
            cell_owner = np.concatenate([cell_owner, self._owner[sel]])
        self._cells, self._owner, self._area = cells, cell_owner, area

    def _confirm(self, frame: int) -> None:
        """Give ids to the tentative tracks that now qualify (in row order); with
        re-identification, one that lies where a lost track is predicted takes its id."""
        cfg = self.config
        step, min_hits, sigma_h = self._step, cfg.min_hits, cfg.sigma_h
        tentative = (self._I[:, _TID] == 0).nonzero()[0]  # a few rows: their counters in plain floats
        counters = self._kf.take(tentative, 0).take(_CONFIRM_COLUMNS, 1).tolist()
        rows = [r for r, (seen, hits, score) in zip(tentative.tolist(), counters)
                if seen == step and hits >= min_hits and score >= sigma_h * hits]
        if not rows:
            return
        rows = np.array(rows, np.int64)
        if self._lost is not None and len(self._lost):
            rows = self._reidentify(rows)
        if len(rows):
            self._I[rows, _TID] = np.arange(self._next_id, self._next_id + len(rows))
            self._I[rows, _CONFIRMED_AT] = frame
            self._next_id += len(rows)
            self._tentative -= len(rows)

    def _reidentify(self, rows: np.ndarray) -> np.ndarray:
        """The lost tracks that the tentative ``rows`` continue give them their ids and
        class votes (tracking.reid; each piece keeps its own mean score, for the final
        confirmation); returns the rows left to number."""
        kf = self._kf
        sub = kf.take(rows, 0)
        new, lost_rows, lost_ints = self._lost.claim(sub[:, 0:4], sub[:, 4:7], sub[:, _VOTES].argmax(axis=1))
        if len(new) == 0:
            return rows
        taken = rows[new]
        kf[taken, _VOTES] += lost_rows[:, _VOTES]  # one vehicle: its class from its whole life
        self._I[taken, _TID] = lost_ints[:, _TID]
        self._I[taken, _CONFIRMED_AT] = lost_ints[:, _CONFIRMED_AT]
        for old, cur in zip(lost_ints[:, _UID].tolist(), self._I[taken, _UID].tolist()):
            self._log.continued(old, cur)
        self._tentative -= len(taken)
        return np.delete(rows, new)

    def _prune(self) -> None:
        kf, I = self._kf, self._I
        dead = kf[:, _SEEN] < self._step - self.config.max_age
        ended, classes = [], []  # the confirmed tracks that end, and their classes
        for r in dead.nonzero()[0].tolist():
            if I[r, _TID] > 0:
                classes.append(int(kf[r, _VOTES].argmax()))
                self._log.end(int(I[r, _UID]), int(I[r, _TID]), int(I[r, _CONFIRMED_AT]), classes[-1],
                              float(kf[r, _SCORE] / kf[r, _HITS]))
                ended.append(r)
            else:
                self._tentative -= 1
        if ended and self._lost is not None:
            self._lost.add(kf.take(ended, 0), I.take(ended, 0), np.array(classes))
        keep = ~dead
        remap = np.cumsum(keep) - 1
        cell_keep = keep[self._owner]
        self._cells = self._cells[cell_keep]
        self._owner = remap[self._owner[cell_keep]]
        self._kf, self._I, self._area = kf[keep], I[keep], self._area[keep]

    # -- Track views ------------------------------------------------------------------

    def _views(self) -> dict[int, Track]:
        misses = (self._step - self._kf[:, _SEEN]).astype(np.int64).tolist()
        return self._log.views(self._I.tolist(), misses, self._kf[:, _VOTES].argmax(axis=1).tolist(),
                               self.config.max_age)


_EMPTY = np.zeros(0, np.int64)
_CONFIRM_COLUMNS = np.array([_SEEN, _HITS, _SCORE])
_SHIFT_COLUMNS = np.arange(_SHIFT.start, _SHIFT.stop)
_min, _max, _all = np.minimum.reduce, np.maximum.reduce, np.logical_and.reduce


def _complement(idx: np.ndarray, n: int) -> np.ndarray:
    """0…n−1 without ``idx``."""
    keep = np.ones(n, bool)
    keep[idx] = False
    return keep.nonzero()[0]
