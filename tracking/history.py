"""What a tracker recorded: per-frame observations, the :class:`Track` views built from
them, and the :class:`TrackHistory` table of the confirmed tracks.

:class:`TrackLog` keeps one entry per ``update()`` call (the frame, which track each blob
went to, the blobs' arrays) and the final state of each confirmed track that ended; the
tracker hands it the state of its live tracks when a view or the history is asked for.
Nothing here costs anything per frame beyond appending one tuple.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from tracking.classes import VEHICLE_CLASSES

__all__ = ["Track", "TrackHistory", "TrackLog", "TrackState", "refine_edge_centres"]


class TrackState(Enum):
    """A track's state: tentative (not yet confirmed), confirmed (matched in the last
    frame), lost (coasting on its prediction, or ended)."""

    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"
    LOST = "lost"


@dataclass(eq=False)
class Track:
    """One vehicle's track (a view built from the tracker's history).

    ``frames`` and the per-frame lists hold every matched observation (tentative ones
    included, so that offline writers can report a track from its first frame), each in
    the camera frame of its own frame: ``centres_xz_m`` (2,) m, ``sizes_lw_m`` (2,) length
    and width m, ``yaws_rad`` (KITTI ``rotation_y``), ``scores`` (the blobs' scores in
    [0, 1]). ``misses``: frames since the last match. ``class_name``: the track's vehicle
    class, the majority of its blobs' footprint classes so far.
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
        """Matched frames so far."""
        return len(self.frames)

    @property
    def mean_score(self) -> float:
        """The mean of the matched blobs' scores (0 before any)."""
        return float(np.mean(self.scores)) if self.scores else 0.0


@dataclass(frozen=True, eq=False)
class TrackHistory:
    """Every recorded observation of the confirmed tracks, one array per field (length N),
    ordered by track id then frame: frame (N,) int64, track_id (N,) int64, centre_xz_m
    (N, 2) m, size_lw_m (N, 2) m, yaw_rad (N,), score (N,) (the blob's), confirmed_at (N,)
    int64 (the track's confirmation frame), class_id (N,) int64 (the track's final class,
    an index into :data:`tracking.classes.VEHICLE_CLASSES`), mean_score (N,) (the track's
    mean blob score), and edge_shift_m / edge_extent_m (N, 2) m, what edge completion did to
    each blob (:class:`tracking.types.Detections`; zeros without it)."""

    frame: np.ndarray
    track_id: np.ndarray
    centre_xz_m: np.ndarray
    size_lw_m: np.ndarray
    yaw_rad: np.ndarray
    score: np.ndarray
    confirmed_at: np.ndarray
    class_id: np.ndarray
    mean_score: np.ndarray
    edge_shift_m: np.ndarray
    edge_extent_m: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    @classmethod
    def empty(cls) -> "TrackHistory":
        z, zi, z2 = np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 2))
        return cls(zi, zi, z2, z2, z, z, zi, zi, z, z2, z2)


class TrackLog:
    """A tracker's record, keyed by internal track serials (``uid`` ≥ 1, never reused)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget everything."""
        # (frame, uid per blob (0 = no track), centre, size, yaw, score, edge shift, edge prior)
        self._frames: list[tuple] = []
        self._ended: dict[int, tuple[int, int, int, float]] = {}  # uid → (id, confirmed at, class, mean score)
        self._views: dict[int, Track] = {}
        self._synced = 0
        self._continued: dict[int, int] = {}  # uid of a lost track → uid of the track that re-identified it

    def record(self, frame: int, uid: np.ndarray, dets) -> None:
        """Record one frame's detections and the track each was given.

        Args:
            frame: the frame index.
            uid: (K,) int64, the track serial of each of the ``dets`` (0 = none).
            dets: the frame's K :class:`~tracking.types.Detections` (centres and sizes in
                metres, yaw in radians, scores, edge shift and extent in metres are kept).
        """
        self._frames.append((frame, uid, dets.centre_xz_m, dets.size_lw_m, dets.yaw_rad, dets.score,
                             dets.edge_shift_m, dets.edge_extent_m))

    def end(self, uid: int, track_id: int, confirmed_at: int, class_id: int, mean_score: float) -> None:
        """Record that a confirmed track ended.

        Args:
            uid: the track's internal serial (≥ 1).
            track_id: its final (reported) id.
            confirmed_at: the frame it was confirmed at.
            class_id: its class, an index into :data:`~tracking.classes.VEHICLE_CLASSES`.
            mean_score: its detections' mean score.
        """
        self._ended[uid] = (track_id, confirmed_at, class_id, mean_score)

    def continued(self, old_uid: int, new_uid: int) -> None:
        """Record that a track re-identified a lost one (it has taken the lost track's id).

        Args:
            old_uid: the lost track's serial.
            new_uid: the serial of the track that continues it.
        """
        self._continued[old_uid] = new_uid

    def history(self, live_uid: np.ndarray, live_info: np.ndarray) -> TrackHistory:
        """Every observation of the ended confirmed tracks and of the live confirmed ones.

        Args:
            live_uid: (L,) int64 serials of the live confirmed tracks.
            live_info: (L, 4) float64 their (id, confirmation frame, class id, mean score).

        Returns:
            The :class:`TrackHistory`, ordered by track id then frame.
        """
        uid_table = np.concatenate([np.fromiter(self._ended.keys(), np.int64, len(self._ended)), live_uid])
        info = np.concatenate([np.array(list(self._ended.values()), np.float64).reshape(-1, 4),
                               np.asarray(live_info, np.float64).reshape(-1, 4)])
        if not self._frames or len(uid_table) == 0:
            return TrackHistory.empty()
        order = np.argsort(uid_table)
        uid_table, info = uid_table[order], info[order]
        if self._continued:  # a re-identified vehicle: every piece gets its last piece's class (its whole life's)
            row = {u: i for i, u in enumerate(uid_table.tolist())}
            for old in self._continued:
                last = old
                while last in self._continued:
                    last = self._continued[last]
                if old in row and last in row:
                    info[row[old], 2] = info[row[last], 2]
        log = self._frames
        frames = np.concatenate([np.full(len(r[1]), r[0], np.int64) for r in log])
        uid = np.concatenate([r[1] for r in log])
        pos = np.clip(np.searchsorted(uid_table, uid), 0, len(uid_table) - 1)
        keep = np.flatnonzero(uid_table[pos] == uid)
        pos = pos[keep]
        order = np.lexsort((frames[keep], info[pos, 0]))
        pick, pos = keep[order], pos[order]

        def column(i: int) -> np.ndarray:
            return np.concatenate([r[i] for r in log])[pick]

        def edge_column(i: int) -> np.ndarray:  # None (no edge completion) → zeros
            return np.concatenate([np.zeros((len(r[1]), 2)) if r[i] is None else r[i] for r in log])[pick]

        return TrackHistory(
            frame=frames[pick], track_id=info[pos, 0].astype(np.int64), centre_xz_m=column(2),
            size_lw_m=column(3), yaw_rad=column(4), score=column(5), confirmed_at=info[pos, 1].astype(np.int64),
            class_id=info[pos, 2].astype(np.int64), mean_score=info[pos, 3], edge_shift_m=edge_column(6),
            edge_extent_m=edge_column(7),
        )

    def views(self, live: list[tuple[int, int, int]], misses: list[int], class_id: list[int],
              max_age: int) -> dict[int, Track]:
        """Bring the :class:`Track` views up to date and return them, ``{uid: Track}``.

        Args:
            live: ``(uid, track id (0 = tentative), confirmation frame)`` of each live track.
            misses: frames since each live track's last match.
            class_id: each live track's class (index into ``VEHICLE_CLASSES``).
            max_age: the tracker's ``max_age`` (an ended track has missed ``max_age + 1``).

        Returns:
            The views of the live tracks and of the ended confirmed ones (tentative tracks
            that ended are dropped).
        """
        views = self._views
        for frame, uid, centre, size, yaw, score, *_ in self._frames[self._synced:]:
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
        self._synced = len(self._frames)
        live_uids = {u for u, _, _ in live}
        for u in [u for u in views if u not in live_uids]:
            ended = self._ended.get(u)
            if ended is None:
                del views[u]  # never confirmed: gone for good
            else:
                v = views[u]
                v.track_id, v.confirmed_at, v.class_name = ended[0], ended[1], VEHICLE_CLASSES[ended[2]]
                v.state = TrackState.LOST
                v.misses = max_age + 1
        for (u, tid, at), miss, c in zip(live, misses, class_id):
            v = views[u]
            v.track_id, v.misses, v.class_name = tid, int(miss), VEHICLE_CLASSES[c]
            v.confirmed_at = at if tid > 0 else None
            v.state = TrackState.TENTATIVE if tid == 0 else TrackState.CONFIRMED if miss == 0 else TrackState.LOST
        return views


def refine_edge_centres(history: TrackHistory) -> np.ndarray:
    """Redo edge completion with each track's own size (offline: the whole track is known).

    Edge completion moves the centre of a blob that the grid's border cuts as if a vehicle of
    the prior size went on beyond the border. A vehicle's size does not change, so where the
    track was also seen whole (no blob of it touching the border), the median extent of its
    whole footprints along x and along z (the bounding extent of the length × width
    rectangle at each blob's heading) replaces the prior: the centre is the visible part's
    centroid moved, away from the border, by half of what that extent adds to the visible
    extent (not at all where the visible part is already as long).

    Args:
        history: a tracker's :class:`TrackHistory` (with ``edge_shift_m`` and
            ``edge_extent_m`` from blobs extracted with edge completion).

    Returns:
        (N, 2) ``(x, z)`` centres, m: ``history.centre_xz_m`` with the cut blobs of the tracks
        that were also seen whole moved; the rest unchanged.
    """
    centre = history.centre_xz_m.copy()
    extent = history.edge_extent_m
    cut = extent != 0
    whole = ~cut.any(axis=1)
    if not cut.any() or not whole.any():
        return centre
    length, width = history.size_lw_m[whole, 0], history.size_lw_m[whole, 1]
    cos, sin = np.abs(np.cos(history.yaw_rad[whole])), np.abs(np.sin(history.yaw_rad[whole]))
    tid = history.track_id[whole]
    ids, along_x = _median_by_group(tid, length * cos + width * sin)
    _, along_z = _median_by_group(tid, length * sin + width * cos)
    pos = np.clip(np.searchsorted(ids, history.track_id), 0, len(ids) - 1)
    seen_whole = ids[pos] == history.track_id
    for axis, whole_extent in ((0, along_x[pos]), (1, along_z[pos])):
        e = extent[:, axis]
        visible_centre = centre[:, axis] - history.edge_shift_m[:, axis]
        completed = visible_centre + np.sign(e) * np.maximum(whole_extent - np.abs(e), 0.0) / 2
        centre[:, axis] = np.where(cut[:, axis] & seen_whole, completed, centre[:, axis])
    return centre


def _median_by_group(group: np.ndarray, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique groups (G,) and the median of ``value`` in each (G,)."""
    order = np.lexsort((value, group))
    g, v = group[order], value[order]
    ids, start, count = np.unique(g, return_index=True, return_counts=True)
    return ids, (v[start + (count - 1) // 2] + v[start + count // 2]) / 2
