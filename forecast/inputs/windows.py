"""Forecasting windows: which frames of which track make a window (1 s observed + 3 s future).

A :class:`SceneSequence` holds what the adapter needs of one sequence (per-frame road and
vehicle occupancy, the instance label image, every track's per-frame observations and,
optionally, the ego poses); :func:`find_windows` lists the windows (:class:`WindowSpec`) of
a sequence under a :class:`WindowConfig`; :func:`window_for` the window of one track ending
its observation at a given frame. Rendering a window into tensors is
:func:`forecast.inputs.dataset.build_sample`.

Window rule (``WindowConfig``): a window is ``history_frames + future_frames`` consecutive
frames (default 10 + 30 = 1 s + 3 s at 10 Hz) of one target track of ``target_classes``
whose centre lies on the grid, in each frame's own camera frame, at every frame. Gaps in a
track of at most ``max_gap_frames`` frames (default 0: none allowed) are bridged by
linear interpolation between the neighbouring observations (the track's constant-velocity
prediction) and flagged ``predicted``. Within a run of valid frames, windows start at the
run's first frame and every ``stride_frames`` frames after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevcore.checks import check_shape
from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges
from layout.grid import BevGrid
from layout.types import Layout
from tracking.types import Detections

__all__ = ["SceneSequence", "WindowConfig", "WindowSpec", "find_windows", "window_for"]


@dataclass(frozen=True)
class WindowConfig:
    """Which windows a sequence yields (``[windows]`` of ``configs/forecast.toml``).

    history_frames: observed frames (pre-conditioning, 10 = 1 s at 10 Hz);
    future_frames: frames of ground truth after them (30 = 3 s); stride_frames: frames
    between the starts of consecutive windows of one track; target_classes: object types
    that can be targets; max_gap_frames: longest bridged gap in a track.
    """

    history_frames: int = 10
    future_frames: int = 30
    stride_frames: int = 10
    target_classes: tuple[str, ...] = ("Car", "Van")
    max_gap_frames: int = 0

    def __post_init__(self) -> None:
        for name in ("history_frames", "future_frames", "stride_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise BevappsError(f"windows.{name} must be a positive integer, got {v!r}")
        if self.max_gap_frames < 0:
            raise BevappsError(f"windows.max_gap_frames must be >= 0, got {self.max_gap_frames}")
        if not self.target_classes:
            raise BevappsError("windows.target_classes must name at least one object type")
        check_ranges("WindowConfig", self, {"history_frames": (2, 1000, "frames"), "future_frames": (1, 1000, "frames"),
                                            "stride_frames": (1, 10_000, "frames"), "max_gap_frames": (0, 100, "frames")})

    @property
    def length(self) -> int:
        return self.history_frames + self.future_frames


@dataclass(frozen=True, eq=False)
class SceneSequence:
    """One sequence as the adapter sees it.

    road, vehicle: (T, N, N) float32 in [0, 1]; label_image: (T, N, N) int32 instance
    labels (0 = none); obs_*: one row per (frame, track) observation, length K —
    obs_frame (K,) int64, obs_track_id (K,) int64, obs_type (K,) str, obs_centre_xz_m
    (K, 2), obs_size_lw_m (K, 2), obs_yaw_rad (K,), obs_label (K,) int64 = the value of
    the observation's blob in ``label_image[obs_frame]`` (0 = no blob cells: occluded or
    off the grid); frame0_T_cam: optional (T, 4, 4) ego poses; lane, obstacles: optional
    (T, N, N) (zeros when absent). Road is zeros for real KITTI here (no images).
    """

    name: str
    grid: BevGrid
    road: np.ndarray
    vehicle: np.ndarray
    label_image: np.ndarray
    obs_frame: np.ndarray
    obs_track_id: np.ndarray
    obs_type: np.ndarray
    obs_centre_xz_m: np.ndarray
    obs_size_lw_m: np.ndarray
    obs_yaw_rad: np.ndarray
    obs_label: np.ndarray
    frame0_T_cam: np.ndarray | None = None
    lane: np.ndarray | None = None
    obstacles: np.ndarray | None = None
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ

    def __post_init__(self) -> None:
        t, n = len(self.vehicle), self.grid.size
        where = f"sequence {self.name}"
        for name in ("road", "vehicle", "lane", "obstacles"):
            a = getattr(self, name)
            if a is None:
                continue
            if not isinstance(a, np.ndarray) or a.shape != (t, n, n) or a.dtype != np.float32:
                raise BevappsError(
                    f"{where}: {name} must be float32 ({t}, {n}, {n}), got "
                    f"{getattr(a, 'dtype', type(a))} {getattr(a, 'shape', '')}"
                )
            if t and not (np.isfinite(a).all() and a.min() >= 0 and a.max() <= 1):
                raise BevappsError(f"{where}: {name} must be finite and in [0, 1]")
        if self.label_image.shape != (t, n, n) or self.label_image.dtype != np.int32:
            raise BevappsError(
                f"{where}: label_image must be int32 ({t}, {n}, {n}), got "
                f"{self.label_image.dtype} {self.label_image.shape}"
            )
        k = len(self.obs_frame)
        for name, shape in (
            ("obs_track_id", (k,)),
            ("obs_type", (k,)),
            ("obs_centre_xz_m", (k, 2)),
            ("obs_size_lw_m", (k, 2)),
            ("obs_yaw_rad", (k,)),
            ("obs_label", (k,)),
        ):
            if getattr(self, name).shape != shape:
                raise BevappsError(
                    f"{where}: {name} must have shape {shape}, got {getattr(self, name).shape}"
                )
        if k and (self.obs_frame.min() < 0 or self.obs_frame.max() >= t):
            raise BevappsError(
                f"{where}: observation frames must lie in [0, {t}), got "
                f"[{self.obs_frame.min()}, {self.obs_frame.max()}]"
            )
        if not np.isfinite(self.obs_centre_xz_m).all():
            bad = int(np.argmax(~np.isfinite(self.obs_centre_xz_m).all(axis=1)))
            raise BevappsError(
                f"{where} frame {self.obs_frame[bad]} id {self.obs_track_id[bad]}: non-finite centre"
            )
        if self.frame0_T_cam is not None:
            p = self.frame0_T_cam
            if p.shape != (t, 4, 4) or not np.isfinite(p).all():
                raise BevappsError(f"{where}: frame0_T_cam must be finite ({t}, 4, 4), got {p.shape}")

    @property
    def num_frames(self) -> int:
        return len(self.vehicle)

    @classmethod
    def from_layouts(
        cls,
        name: str,
        layouts: list[Layout],
        detections: list[Detections],
        frame0_T_cam: np.ndarray | None = None,
        obs_type: str = "Car",
    ) -> "SceneSequence":
        """From per-frame layouts and the tracker's per-frame output (``track_id`` filled in).

        Frame t of both lists must be frame t of the sequence; the grids must agree.
        Detections with ``track_id < 0`` are context only (vehicles channel), not targets.

        Args:
            name: the sequence name (errors and windows name it).
            layouts: T per-frame layouts (road, vehicle (N, N) float32 in [0, 1]).
            detections: T per-frame detections on the same grid (label image, centres metres,
                sizes metres, yaw radians, track ids).
            frame0_T_cam: (T, 4, 4) float poses for ego compensation, metres; ``None`` = none.
            obs_type: the class given to every observation (``"Car"``).

        Returns:
            The :class:`SceneSequence`.

        Raises:
            BevappsError: lists of different lengths, no frames, a grid mismatch (naming the
                frame), or the container's own checks (shapes, ranges, finite centres and poses).
        """
        if len(layouts) != len(detections):
            raise BevappsError(
                f"sequence {name}: {len(layouts)} layouts but {len(detections)} detection frames"
            )
        if not layouts:
            raise BevappsError(f"sequence {name}: no frames")
        grid = layouts[0].grid
        for t, (lay, det) in enumerate(zip(layouts, detections)):
            if lay.grid != grid or det.grid != grid:
                raise BevappsError(
                    f"sequence {name} frame {t}: grid mismatch: layouts on {grid}, this frame's "
                    f"layout on {lay.grid} and detections on {det.grid}"
                )
        rows = [(t, k) for t, det in enumerate(detections) for k in np.flatnonzero(det.track_id >= 0)]
        f = np.array([r[0] for r in rows], np.int64)
        kk = np.array([r[1] for r in rows], np.int64)

        def pick(attr: str, shape: tuple[int, ...]) -> np.ndarray:
            if not rows:
                return np.zeros(shape)
            return np.stack([getattr(detections[t], attr)[k] for t, k in rows])

        return cls(
            name=name,
            grid=grid,
            road=np.stack([lay.road for lay in layouts]),
            vehicle=np.stack([lay.vehicle for lay in layouts]),
            label_image=np.stack([det.label_image for det in detections]),
            obs_frame=f,
            obs_track_id=pick("track_id", (0,)).astype(np.int64),
            obs_type=np.full(len(rows), obs_type),
            obs_centre_xz_m=pick("centre_xz_m", (0, 2)).astype(np.float64),
            obs_size_lw_m=pick("size_lw_m", (0, 2)).astype(np.float64),
            obs_yaw_rad=pick("yaw_rad", (0,)).astype(np.float64),
            obs_label=kk + 1,
            frame0_T_cam=frame0_T_cam,
        )


@dataclass(frozen=True, eq=False)
class WindowSpec:
    """One window of one target (cheap: no images).

    frames: (L,) consecutive frame indices; centre_xz_m: (L, 2) the target's centre in each
    frame's own camera frame; size_lw_m (L, 2), yaw_rad (L,); label: (L,) its blob label
    per frame (0 = none); predicted: (L,) position bridged over a gap; blob_missing: (L,)
    observed but no blob cells (e.g. occluded), so the channel uses the box position.
    """

    sequence: str
    track_id: int
    history_frames: int
    frames: np.ndarray
    centre_xz_m: np.ndarray
    size_lw_m: np.ndarray
    yaw_rad: np.ndarray
    label: np.ndarray
    predicted: np.ndarray
    blob_missing: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.frames)
        if n <= self.history_frames or self.history_frames < 1:
            raise BevappsError(
                f"sequence {self.sequence} id {self.track_id}: a window of {n} frames from frame "
                f"{self.frames[0] if n else '?'} is shorter than {self.history_frames} observed + 1"
            )
        if not np.array_equal(self.frames, self.frames[0] + np.arange(n)):
            raise BevappsError(
                f"sequence {self.sequence} id {self.track_id}: window frames must be consecutive"
            )
        for name, shape in (
            ("centre_xz_m", (n, 2)),
            ("size_lw_m", (n, 2)),
            ("yaw_rad", (n,)),
            ("label", (n,)),
            ("predicted", (n,)),
            ("blob_missing", (n,)),
        ):
            check_shape(f"WindowSpec.{name}", getattr(self, name), shape)

    @property
    def start_frame(self) -> int:
        return int(self.frames[0])

    @property
    def last_observed_frame(self) -> int:
        return int(self.frames[self.history_frames - 1])


def _track_table(scene: SceneSequence, track_id: int) -> dict[str, np.ndarray]:
    sel = np.flatnonzero(scene.obs_track_id == track_id)
    sel = sel[np.argsort(scene.obs_frame[sel], kind="stable")]
    frames = scene.obs_frame[sel]
    dup = np.flatnonzero(np.diff(frames) == 0)
    if len(dup):
        raise BevappsError(f"sequence {scene.name} frame {frames[dup[0]]}: track id {track_id} appears twice")
    return {"sel": sel, "frames": frames}


def _dense_track(scene: SceneSequence, track_id: int, max_gap: int) -> dict[str, np.ndarray] | None:
    """The track over [first, last] frame with gaps ≤ max_gap interpolated; None if empty."""
    tab = _track_table(scene, track_id)
    sel, frames = tab["sel"], tab["frames"]
    if not len(sel):
        return None
    span = np.arange(frames[0], frames[-1] + 1)
    present = np.zeros(len(span), bool)
    present[frames - frames[0]] = True
    # gap lengths: fill a missing frame when its gap (run of missing) is ≤ max_gap
    gap_id = np.cumsum(present)  # missing frames share the id of the preceding observation
    gap_len = np.bincount(gap_id[~present], minlength=int(gap_id.max()) + 1)
    fill = ~present & (gap_len[gap_id] <= max_gap)
    valid = present | fill
    idx = np.interp(span, frames, np.arange(len(frames)))  # fractional observation index per frame
    lo = np.floor(idx).astype(np.int64)
    hi = np.minimum(lo + 1, len(frames) - 1)
    w = (idx - lo)[:, None]
    c = scene.obs_centre_xz_m[sel]
    centre = (1 - w) * c[lo] + w * c[hi]
    near = np.where(w[:, 0] < 0.5, lo, hi)
    label = np.where(present, scene.obs_label[sel][near], 0)
    return {
        "frames": span,
        "valid": valid,
        "centre": centre,
        "size": scene.obs_size_lw_m[sel][near],
        "yaw": scene.obs_yaw_rad[sel][near],
        "label": label.astype(np.int64),
        "predicted": fill,
        "blob_missing": present & (label == 0),
    }


def _spec(scene: SceneSequence, track_id: int, d: dict, a: int, config: WindowConfig) -> WindowSpec:
    s = slice(a, a + config.length)
    return WindowSpec(
        sequence=scene.name,
        track_id=int(track_id),
        history_frames=config.history_frames,
        frames=d["frames"][s].copy(),
        centre_xz_m=d["centre"][s].copy(),
        size_lw_m=d["size"][s].copy(),
        yaw_rad=d["yaw"][s].copy(),
        label=d["label"][s].copy(),
        predicted=d["predicted"][s].copy(),
        blob_missing=d["blob_missing"][s].copy(),
    )


def find_windows(scene: SceneSequence, config: WindowConfig | None = None) -> list[WindowSpec]:
    """Every window of every target track of ``scene`` (see the module docstring for the rule).

    Args:
        scene: the sequence.
        config: window length, history, stride, gap and target-class settings; ``None`` =
            :class:`WindowConfig` defaults.

    Returns:
        The :class:`WindowSpec` of each window, track by track.

    Raises:
        BevappsError: a track id that appears twice in one frame.
    """
    config = config or WindowConfig()
    is_target = np.isin(scene.obs_type, list(config.target_classes))
    out: list[WindowSpec] = []
    for tid in np.unique(scene.obs_track_id[is_target & (scene.obs_track_id >= 0)]).tolist():
        d = _dense_track(scene, tid, config.max_gap_frames)
        if d is None:
            continue
        ok = d["valid"] & scene.grid.contains(d["centre"])
        # runs of consecutive valid frames
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            for start in range(a, b - config.length + 1, config.stride_frames):
                out.append(_spec(scene, tid, d, start, config))
    return out


def window_for(
    scene: SceneSequence, track_id: int, start_frame: int, config: WindowConfig | None = None
) -> WindowSpec:
    """The window of ``track_id`` starting at ``start_frame``; errors name the sequence, frame and id.

    Args:
        scene: the sequence.
        track_id: the target's track id.
        start_frame: the window's first frame index.
        config: window settings; ``None`` = :class:`WindowConfig` defaults.

    Returns:
        The :class:`WindowSpec` (``config.length`` frames).

    Raises:
        BevappsError: the id does not occur, the window runs past the sequence's end, or the
            target is missing (beyond ``max_gap_frames``) in one of its frames.
    """
    config = config or WindowConfig()
    d = _dense_track(scene, track_id, config.max_gap_frames)
    if d is None:
        raise BevappsError(f"sequence {scene.name}: target id {track_id} does not occur in the sequence")
    end = start_frame + config.length - 1
    if end >= scene.num_frames:
        raise BevappsError(
            f"sequence {scene.name} frame {start_frame} id {track_id}: the window needs frames up to "
            f"{end} but the sequence has {scene.num_frames}"
        )
    want = np.arange(start_frame, end + 1)
    pos = want - d["frames"][0]
    inside = (pos >= 0) & (pos < len(d["frames"]))
    ok = np.zeros(len(want), bool)
    ok[inside] = d["valid"][pos[inside]]
    if not ok.all():
        f = int(want[np.argmin(ok)])
        raise BevappsError(
            f"sequence {scene.name} frame {f}: target id {track_id} is not present in the frame "
            f"(window {start_frame}–{end}, max_gap_frames={config.max_gap_frames})"
        )
    return _spec(scene, track_id, d, int(pos[0]), config)
