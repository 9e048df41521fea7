"""Forecasting windows as tensors: a target observed for 1 s, then 3 s of ground truth.

Which frames make a window (:class:`SceneSequence`, :class:`WindowConfig`, :class:`WindowSpec`,
:func:`find_windows`, :func:`window_for`) lives in :mod:`forecast.inputs.windows` (re-exported here);
this module renders them.

The same code serves training and evaluation:

1. a :class:`SceneSequence` holds what the adapter needs of one sequence: per-frame road
   and vehicle occupancy, the instance label image, the per-frame observations of every
   track (centre, size, yaw, blob label) and, optionally, the ego poses. It is built from
   layouts and tracker output (:meth:`SceneSequence.from_layouts`) or, for KITTI, by
   :func:`bevapps.forecasting.data.scene_from_kitti`;
2. :func:`find_windows` lists the windows (:class:`WindowSpec`) of a sequence;
3. :func:`build_sample` renders one window into a :class:`ForecastSample`;
4. :class:`ForecastWindows` is a ``torch.utils.data.Dataset`` over windows of many
   sequences, and :func:`collate_samples` stacks samples into a batch.

The window rule (``WindowConfig``) is stated once, in :mod:`forecast.inputs.windows`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from bevcore.checks import check_shape
from bevcore.constants import KITTI_FRAME_DT_S
from bevcore.errors import BevappsError
from forecast.inputs.grids import InferGrid, ground_transforms, transform_points_xz
from forecast.inputs.adapter import AdapterConfig, gaussian_heatmaps, observed_inputs
from forecast.inputs.windows import SceneSequence, WindowConfig, WindowSpec, find_windows, window_for
from layout.grid import BevGrid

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
    time_step_s: float = KITTI_FRAME_DT_S

    def __post_init__(self) -> None:
        h, f, m = len(self.history_xz_m), len(self.future_xz_m), self.grid.size
        where = (
            f"sequence {self.sequence} frame {self.frames[0] if len(self.frames) else '?'} id {self.track_id}"
        )
        check_shape(f"{where}: inputs", self.inputs, (h, 5, m, m))
        check_shape(f"{where}: future_heatmaps", self.future_heatmaps, (f, m, m))
        if self.future_context is not None:
            check_shape(f"{where}: future_context", self.future_context, (f, 4, m, m))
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
    """Render ``spec`` of ``scene`` into tensors (see :class:`ForecastSample`).

    The observed frames (and, with ``context = "per-frame"``, the future frames' context) are
    rendered into INFER channels; with ``ego_compensation`` every frame is warped into the
    camera frame of the last observed frame, and the target's centres with it.

    Args:
        scene: the sequence's layouts, grid and (for ego compensation) poses.
        spec: the window (of ``scene``): frames, target id and centres.
        config: the adapter settings; ``None`` = :class:`AdapterConfig` defaults.

    Returns:
        The :class:`ForecastSample`: inputs (H, 5, M, M), future_heatmaps (F, M, M), centres in
        metres, on the adapter's output grid.

    Raises:
        BevappsError: ``spec`` of another sequence, a window ending beyond the sequence's last
            frame, or ego compensation on for a sequence without poses.
    """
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
    # the inputs exactly as the online forecaster makes them (bevapps.forecasting.run)
    channels, past = observed_inputs(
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
    )
    ch = channels[0]
    future_xz = (
        spec.centre_xz_m[h:]
        if T is None
        else transform_points_xz(T[h:], spec.centre_xz_m[h:, None], config.camera_height_m)[:, 0]
    )
    xz = np.concatenate([past[0, :h], future_xz])
    out_grid = config.output_grid(scene.grid)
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
    """Stack samples into a batch (the ``collate_fn`` of a ``DataLoader``).

    Args:
        samples: the samples, all on one grid.

    Returns:
        A dict of tensors ``inputs (B, H, 5, M, M)`` float32, ``future_heatmaps (B, F, M, M)``
        float32, ``history_xz_m (B, H, 2)`` and ``future_xz_m (B, F, 2)`` metres,
        ``future_in_grid (B, F)`` bool, ``predicted (B, H + F)``, ``future_context
        (B, F, 4, M, M)`` (only when every sample has it), plus lists ``sequence``,
        ``track_id``, ``start_frame``.

    Raises:
        BevappsError: an empty list, or samples on different grids.
    """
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
