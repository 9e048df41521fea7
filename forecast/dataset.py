"""Forecasting windows: a target observed for 1 s, then 3 s of ground truth, as tensors.

The same code serves training and evaluation:

1. a :class:`SceneSequence` holds what the adapter needs of one sequence: per-frame road
   and vehicle occupancy, the instance label image, the per-frame observations of every
   track (centre, size, yaw, blob label) and, optionally, the ego poses. It is built from
   layouts and tracker output (:meth:`SceneSequence.from_layouts`) or, for KITTI, by
   :func:`bevapps.forecast_data.scene_from_kitti`;
2. :func:`find_windows` lists the windows (:class:`WindowSpec`) of a sequence;
3. :func:`build_sample` renders one window into a :class:`ForecastSample`;
4. :class:`ForecastWindows` is a ``torch.utils.data.Dataset`` over windows of many
   sequences, and :func:`collate_samples` stacks samples into a batch.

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
import torch
from torch.utils.data import Dataset

from forecast.grids import InferGrid, ground_transforms, transform_points_xz
from forecast.infer_adapter import AdapterConfig, gaussian_heatmaps, render_channels
from layout.errors import BevappsError
from layout.grid import BevGrid
from layout.types import Layout
from tracking.types import Detections

__all__ = [
    "ForecastSample",
    "ForecastWindows",
    "SceneSequence",
    "WindowConfig",
    "WindowSpec",
    "build_sample",
    "collate_samples",
    "find_windows",
    "window_for",
]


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
    frame_rate_hz: float = 10.0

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
            if getattr(self, name).shape != shape:
                raise BevappsError(
                    f"WindowSpec.{name} must have shape {shape}, got {getattr(self, name).shape}"
                )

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
    """Every window of every target track of ``scene`` (see the module docstring for the rule)."""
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
    """The window of ``track_id`` starting at ``start_frame``; errors name the sequence, frame and id."""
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


@dataclass(frozen=True, eq=False)
class ForecastSample:
    """One rendered window.

    inputs: (H, 5, M, M) float32 observed channels (INFER order); future_heatmaps: (F, M, M)
    float32 Gaussian heatmaps of the target's true future centres (the loss target);
    future_context: (F, 4, M, M) float32 context channels of the future frames when
    ``context = "per-frame"``, else None; history_xz_m (H, 2) and future_xz_m (F, 2): the
    target's centres, metres, in the reference camera frame — the last observed frame's
    when ``ego_compensated``, else each frame's own; future_in_grid: (F,) bool;
    predicted / blob_missing: (H + F,) flags (see :class:`WindowSpec`); frames: (H + F,).
    """

    sequence: str
    track_id: int
    frames: np.ndarray
    inputs: np.ndarray
    future_heatmaps: np.ndarray
    history_xz_m: np.ndarray
    future_xz_m: np.ndarray
    future_in_grid: np.ndarray
    predicted: np.ndarray
    blob_missing: np.ndarray
    grid: BevGrid | InferGrid
    ego_compensated: bool
    future_context: np.ndarray | None = None
    time_step_s: float = 0.1

    def __post_init__(self) -> None:
        h, f, m = len(self.history_xz_m), len(self.future_xz_m), self.grid.size
        where = (
            f"sequence {self.sequence} frame {self.frames[0] if len(self.frames) else '?'} id {self.track_id}"
        )
        if self.inputs.shape != (h, 5, m, m) or self.future_heatmaps.shape != (f, m, m):
            raise BevappsError(
                f"{where}: inputs must be ({h}, 5, {m}, {m}) and future_heatmaps ({f}, {m}, {m}); "
                f"got {self.inputs.shape}, {self.future_heatmaps.shape}"
            )
        if self.future_context is not None and self.future_context.shape != (f, 4, m, m):
            raise BevappsError(
                f"{where}: future_context must be ({f}, 4, {m}, {m}), got {self.future_context.shape}"
            )
        for name in ("inputs", "future_heatmaps", "history_xz_m", "future_xz_m", "future_context"):
            a = getattr(self, name)
            if a is not None and not np.isfinite(a).all():
                raise BevappsError(f"{where}: {name} contains NaN or infinite values")
        if len(self.frames) != h + f:
            raise BevappsError(f"{where}: frames must have {h + f} entries, got {len(self.frames)}")

    @property
    def horizon_s(self) -> float:
        return len(self.future_xz_m) * self.time_step_s


def build_sample(
    scene: SceneSequence, spec: WindowSpec, config: AdapterConfig | None = None
) -> ForecastSample:
    """Render ``spec`` of ``scene`` into tensors (see :class:`ForecastSample`)."""
    config = config or AdapterConfig()
    if spec.sequence != scene.name:
        raise BevappsError(f"window of sequence {spec.sequence} given with sequence {scene.name}")
    frames, h = spec.frames, spec.history_frames
    if frames[-1] >= scene.num_frames:
        raise BevappsError(
            f"sequence {scene.name} id {spec.track_id}: window ends at frame {frames[-1]} beyond "
            f"the last frame {scene.num_frames - 1}"
        )
    ref = int(frames[h - 1])
    T = None
    if config.ego_compensation:
        if scene.frame0_T_cam is None:
            raise BevappsError(
                f"sequence {scene.name}: ego_compensation is on but the sequence has no poses; "
                "provide poses or set adapter.ego_compensation = false"
            )
        T = ground_transforms(scene.frame0_T_cam, frames, ref)
    render = frames if config.context == "per-frame" else frames[:h]
    r = len(render)
    ch = render_channels(
        scene.road[render],
        scene.vehicle[render],
        scene.label_image[render],
        spec.label[None, :r],
        spec.centre_xz_m[None, :r],
        scene.grid,
        config,
        None if T is None else T[:r],
        None if scene.lane is None else scene.lane[render],
        None if scene.obstacles is None else scene.obstacles[render],
        (spec.size_lw_m[None, :r], spec.yaw_rad[None, :r]),
    )[0]
    xz = (
        spec.centre_xz_m
        if T is None
        else transform_points_xz(T, spec.centre_xz_m[:, None], config.camera_height_m)[:, 0]
    )
    out_grid = config.output_grid(scene.grid)
    future_xz = xz[h:]
    return ForecastSample(
        sequence=scene.name,
        track_id=spec.track_id,
        frames=frames.copy(),
        inputs=np.ascontiguousarray(ch[:h]),
        future_heatmaps=gaussian_heatmaps(future_xz, out_grid, config.sigma_m),
        history_xz_m=xz[:h],
        future_xz_m=future_xz,
        future_in_grid=out_grid.contains(future_xz),
        predicted=spec.predicted.copy(),
        blob_missing=spec.blob_missing.copy(),
        grid=out_grid,
        ego_compensated=T is not None,
        future_context=np.ascontiguousarray(ch[h:, 1:]) if config.context == "per-frame" else None,
        time_step_s=1.0 / scene.frame_rate_hz,
    )


class ForecastWindows(Dataset):
    """``torch.utils.data.Dataset`` of :class:`ForecastSample` over windows of several sequences.

    scenes: the sequences (by name); windows: the specs to serve (default: every window of
    every scene under ``window_config``). Samples are rendered on access.
    """

    def __init__(
        self,
        scenes: list[SceneSequence],
        adapter_config: AdapterConfig | None = None,
        window_config: WindowConfig | None = None,
        windows: list[WindowSpec] | None = None,
    ):
        self.scenes = {s.name: s for s in scenes}
        if len(self.scenes) != len(scenes):
            raise BevappsError("ForecastWindows: two scenes share a name")
        self.adapter_config = adapter_config or AdapterConfig()
        self.window_config = window_config or WindowConfig()
        if windows is None:
            windows = [w for s in scenes for w in find_windows(s, self.window_config)]
        missing = sorted({w.sequence for w in windows} - set(self.scenes))
        if missing:
            raise BevappsError(f"ForecastWindows: windows of unknown sequence(s) {', '.join(missing)}")
        self.windows = windows

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> ForecastSample:
        w = self.windows[i]
        return build_sample(self.scenes[w.sequence], w, self.adapter_config)


def collate_samples(samples: list[ForecastSample]) -> dict[str, object]:
    """Stack samples into a batch: tensors ``inputs (B, H, 5, M, M)``, ``future_heatmaps
    (B, F, M, M)``, ``history_xz_m (B, H, 2)``, ``future_xz_m (B, F, 2)``, ``future_in_grid
    (B, F)``, ``predicted (B, H + F)``, ``future_context (B, F, 4, M, M)`` (only when every
    sample has it), plus lists ``sequence``, ``track_id``, ``start_frame``."""
    if not samples:
        raise BevappsError("collate_samples: empty batch")
    grids = {s.grid for s in samples}
    if len(grids) != 1:
        raise BevappsError(f"collate_samples: samples on different grids: {grids}")
    out: dict[str, object] = {
        key: torch.from_numpy(np.stack([getattr(s, key) for s in samples]))
        for key in ("inputs", "future_heatmaps", "history_xz_m", "future_xz_m", "future_in_grid", "predicted")
    }
    if all(s.future_context is not None for s in samples):
        out["future_context"] = torch.from_numpy(np.stack([s.future_context for s in samples]))
    out["sequence"] = [s.sequence for s in samples]
    out["track_id"] = [s.track_id for s in samples]
    out["start_frame"] = [int(s.frames[0]) for s in samples]
    return out
