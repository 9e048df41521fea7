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

__all__ = ["Track", "TrackHistory", "TrackLog", "TrackState"]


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
    an index into :data:`tracking.classes.VEHICLE_CLASSES`) and mean_score (N,) (the track's
    mean blob score)."""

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

    @classmethod
    def empty(cls) -> "TrackHistory":
        z, zi = np.zeros(0), np.zeros(0, np.int64)
        return cls(zi, zi, np.zeros((0, 2)), np.zeros((0, 2)), z, z, zi, zi, z)


class TrackLog:
    """A tracker's record, keyed by internal track serials (``uid`` ≥ 1, never reused)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget everything."""
        self._frames: list[tuple] = []  # (frame, uid per blob (0 = no track), centre, size, yaw, score)
        self._ended: dict[int, tuple[int, int, int, float]] = {}  # uid → (id, confirmed at, class, mean score)
        self._views: dict[int, Track] = {}
        self._synced = 0

    def record(self, frame: int, uid: np.ndarray, dets) -> None:
        """One frame: uid (K,) int64, the track serial of each of the ``dets`` (0 = none)."""
        self._frames.append((frame, uid, dets.centre_xz_m, dets.size_lw_m, dets.yaw_rad, dets.score))

    def end(self, uid: int, track_id: int, confirmed_at: int, class_id: int, mean_score: float) -> None:
        """A confirmed track ended (its final id, confirmation frame, class and mean score)."""
        self._ended[uid] = (track_id, confirmed_at, class_id, mean_score)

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

        return TrackHistory(
            frame=frames[pick], track_id=info[pos, 0].astype(np.int64), centre_xz_m=column(2),
            size_lw_m=column(3), yaw_rad=column(4), score=column(5), confirmed_at=info[pos, 1].astype(np.int64),
            class_id=info[pos, 2].astype(np.int64), mean_score=info[pos, 3],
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
        for frame, uid, centre, size, yaw, score in self._frames[self._synced:]:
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
