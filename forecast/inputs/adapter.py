"""INFER-style forecaster inputs from layouts and tracks.

INFER (Srikanth et al., IROS 2019) feeds its network five channels per frame, in this
order (:data:`CHANNELS`):

====  ============  ==========================================================================
 0    ``target``     the target vehicle: a Gaussian heatmap around its blob centre (σ =
                     ``sigma_m``), or its blob mask (``target = "mask"``)
 1    ``lane``       zeros unless a source provides lane markings (KITTI here has none)
 2    ``obstacles``  zeros unless a source provides static obstacles (KITTI here has none)
 3    ``road``       the road layout (``Layout.road``); zeros where no source provides one
                     (real KITTI here has no images, hence no road: only synthetic scenes do)
 4    ``vehicles``   vehicle occupancy with the target's own blob removed ("other vehicles")
====  ============  ==========================================================================

MonoLayout's forecasting application replaces INFER's target, road and vehicle channels
(which INFER computed from instance segmentation, semantics and depth) with MonoLayout's
layouts; this module is that substitution.

Roll-out (:func:`forecast.inputs.feedback.rollout_input`): pre-conditioning frames use
observed channels; during the roll-out the previous output heatmap, min–max normalised,
replaces the target channel and the context channels (1–4) are either frozen at the last
observed frame
(``context = "frozen"``, the default and the only honest choice in real time) or taken per
frame (``"per-frame"``, INFER's evaluation setting).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bevcore.checks import check_shape
from bevcore.constants import KITTI_CAMERA_HEIGHT_M
from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges
from forecast.inputs.grids import GRID_MODES, InferGrid, output_grid, resample, transform_points_xz
from layout.grid import BevGrid
from layout.raster import rasterise_boxes
from layout.types import Layout
from tracking.types import Detections

__all__ = [
    "CHANNELS",
    "CONTEXT_MODES",
    "TARGET_MODES",
    "AdapterConfig",
    "FrameChannels",
    "InferAdapter",
    "gaussian_heatmaps",
    "observed_inputs",
    "render_channels",
]

CHANNELS = ("target", "lane", "obstacles", "road", "vehicles")
TARGET_MODES = ("heatmap", "mask")
CONTEXT_MODES = ("frozen", "per-frame")


@dataclass(frozen=True)
class AdapterConfig:
    """How channels are made (``[adapter]`` of ``configs/forecast.toml``).

    grid: ``"native"`` (our grid, 128² at 0.3125 m by default) or ``"infer"`` (INFER's 256²
    at 0.5 m, see :mod:`forecast.inputs.grids` for where our square is placed). target:
    ``"heatmap"`` (Gaussian, peak 1 at the blob centre, σ = ``sigma_m`` metres) or
    ``"mask"`` (the target's blob). context: ``"frozen"`` or ``"per-frame"`` during the
    roll-out. ego_compensation: express every frame of a window in the camera frame of
    the last observed frame (needs poses; parked cars then stay still). minmax_feedback:
    min–max normalise the fed-back output (INFER's evaluation). infer_ego_row /
    infer_ego_col: where the ego sits in the INFER grid (continuous cell coordinates).
    camera_height_m: for moving ground points between camera frames.
    """

    grid: str = "native"
    target: str = "heatmap"
    sigma_m: float = 1.0
    context: str = "frozen"
    ego_compensation: bool = True
    minmax_feedback: bool = True
    infer_ego_row: float = 256.0
    infer_ego_col: float = 128.0
    camera_height_m: float = KITTI_CAMERA_HEIGHT_M

    def __post_init__(self) -> None:
        if self.grid not in GRID_MODES:
            raise BevappsError(f"unknown adapter grid {self.grid!r}; valid: {', '.join(GRID_MODES)}")
        if self.target not in TARGET_MODES:
            raise BevappsError(f"unknown adapter target {self.target!r}; valid: {', '.join(TARGET_MODES)}")
        if self.context not in CONTEXT_MODES:
            raise BevappsError(f"unknown adapter context {self.context!r}; valid: {', '.join(CONTEXT_MODES)}")
        check_ranges("AdapterConfig", self, {"sigma_m": (0.01, 20.0, "m"), "camera_height_m": (0.2, 10.0, "m"),
                                             "infer_ego_row": (-1e4, 1e4, "px"), "infer_ego_col": (-1e4, 1e4, "px")})

    def output_grid(self, grid: BevGrid) -> BevGrid | InferGrid:
        """The grid channels are rendered on, for layouts on ``grid``.

        Args:
            grid: the layouts' native grid.

        Returns:
            ``grid`` for ``grid = "native"``; INFER's 256² grid at 0.5 m with the ego at
            ``(infer_ego_row, infer_ego_col)`` for ``"infer"``.
        """
        return output_grid(self.grid, grid, InferGrid(256, 0.5, self.infer_ego_row, self.infer_ego_col))


def gaussian_heatmaps(centre_xz_m: np.ndarray, grid: BevGrid | InferGrid, sigma_m: float) -> np.ndarray:
    """Gaussian heatmaps, peak 1 at each centre.

    Each cell holds ``exp(−d² / 2σ²)``, d = distance from the cell centre to the centre,
    metres. A centre off the grid gives the tail of its Gaussian (zeros far away).

    Args:
        centre_xz_m: (..., 2) float centres ``(x, z)``, metres, all finite.
        grid: the grid of the maps (side M).
        sigma_m: the Gaussian's standard deviation σ, metres.

    Returns:
        (..., M, M) float32 heatmaps.

    Raises:
        BevappsError: ``centre_xz_m`` not (..., 2), or with non-finite values.
    """
    c = np.asarray(centre_xz_m, dtype=np.float64)
    if c.shape[-1:] != (2,):
        raise BevappsError(f"centre_xz_m must have shape (..., 2), got {c.shape}")
    if not np.isfinite(c).all():
        raise BevappsError("heatmap centres contain non-finite values")
    cells = grid.cell_centres_m()  # (M, M, 2)
    # separable: exp(-(dx² + dz²)/2σ²) = exp(-dx²/2σ²) · exp(-dz²/2σ²)
    xs = cells[0, :, 0]  # x of each column
    zs = cells[:, 0, 1]  # z of each row
    gx = np.exp(-((xs - c[..., 0:1]) ** 2) / (2 * sigma_m**2))  # (..., M) over columns
    gz = np.exp(-((zs - c[..., 1:2]) ** 2) / (2 * sigma_m**2))  # (..., M) over rows
    return (gz[..., :, None] * gx[..., None, :]).astype(np.float32)


def _checked_targets(road: np.ndarray, vehicle: np.ndarray, label_image: np.ndarray, target_label: np.ndarray,
                     target_xz_m: np.ndarray, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_channels`' shape checks; the targets' labels and centres as arrays."""
    t, n = road.shape[0], grid.size
    for name, a in (("road", road), ("vehicle", vehicle), ("label_image", label_image)):
        if a.shape != (t, n, n):
            raise BevappsError(f"{name} must have shape ({t}, {n}, {n}) for {grid}, got {a.shape}")
    target_label = np.asarray(target_label)
    target_xz_m = np.asarray(target_xz_m, dtype=np.float64)
    b = target_label.shape[0]
    if target_label.shape != (b, t) or target_xz_m.shape != (b, t, 2):
        raise BevappsError(
            f"target_label must be (B, T) = (B, {t}) and target_xz_m (B, T, 2); got {target_label.shape}, "
            f"{target_xz_m.shape}"
        )
    return target_label, target_xz_m


def _target_masks(own: np.ndarray, target_label: np.ndarray, target_xz_m: np.ndarray,
                  target_box: tuple[np.ndarray, np.ndarray] | None, grid: BevGrid) -> np.ndarray:
    """The targets' own blobs (B, T, N, N), a frame whose blob is missing drawn from its box."""
    mask = own.astype(np.float32)
    missing = target_label <= 0
    if missing.any():
        if target_box is None:
            raise BevappsError("target = 'mask' needs target_box for frames whose blob is missing")
        size, yaw = (np.asarray(a, dtype=np.float64) for a in target_box)
        for bi, ti in zip(*np.nonzero(missing)):  # rare: occluded frames only
            mask[bi, ti] = rasterise_boxes(
                target_xz_m[bi, ti][None], size[bi, ti][None], yaw[bi, ti][None], grid
            ).occupancy
    return mask


def render_channels(
    road: np.ndarray,
    vehicle: np.ndarray,
    label_image: np.ndarray,
    target_label: np.ndarray,
    target_xz_m: np.ndarray,
    grid: BevGrid,
    config: AdapterConfig,
    ref_T_frame: np.ndarray | None = None,
    lane: np.ndarray | None = None,
    obstacles: np.ndarray | None = None,
    target_box: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """INFER's five channels for B targets over T frames, vectorised.

    Args:
        road: (T, N, N) float32 road layout in [0, 1] on ``grid``.
        vehicle: (T, N, N) float32 vehicle occupancy in [0, 1] on ``grid``.
        label_image: (T, N, N) int32 instance labels (0 = none).
        target_label: (B, T) int label of each target's blob in each frame (0 = its blob is
            missing, e.g. occluded: the target channel is then drawn at ``target_xz_m`` and
            nothing is removed from the vehicles channel).
        target_xz_m: (B, T, 2) float target centres in each frame's own camera frame, metres.
        grid: the layouts' grid (side N).
        config: the adapter settings (output grid, target mode, σ, camera height).
        ref_T_frame: (T, 4, 4) float transforms from each frame's camera frame to the
            reference frame (ego compensation), metres; ``None`` = none.
        lane: (T, N, N) float lane channel; ``None`` = zeros.
        obstacles: (T, N, N) float obstacle channel; ``None`` = zeros.
        target_box: ``(size_lw_m (B, T, 2) metres, yaw_rad (B, T) radians)``, used by
            ``target = "mask"`` to draw a target whose blob is missing.

    Returns:
        (B, T, 5, M, M) float32 in [0, 1] on ``config.output_grid(grid)``, channels in
        :data:`CHANNELS` order.

    Raises:
        BevappsError: layouts not (T, N, N), ``target_label`` / ``target_xz_m`` not (B, T) /
            (B, T, 2), ``ref_T_frame`` not (T, 4, 4), or ``target = "mask"`` with a missing
            blob and no ``target_box``.
    """
    t, n = road.shape[0], grid.size
    target_label, target_xz_m = _checked_targets(road, vehicle, label_image, target_label, target_xz_m, grid)
    b = target_label.shape[0]
    out_grid = config.output_grid(grid)
    m = out_grid.size
    # other vehicles: occupancy without the target's own blob, on the source grid
    own = (label_image[None] == target_label[:, :, None, None]) & (target_label[:, :, None, None] > 0)
    others = np.where(own, np.float32(0), vehicle[None]).astype(np.float32)  # (B, T, N, N)
    zeros = np.zeros((t, n, n), np.float32)
    # (T, 3, N, N): lane, obstacles, road
    shared = np.stack(
        [lane if lane is not None else zeros, obstacles if obstacles is not None else zeros, road], 1
    )
    mask = _target_masks(own, target_label, target_xz_m, target_box, grid) if config.target == "mask" else None
    T = None if ref_T_frame is None else np.asarray(ref_T_frame, dtype=np.float64)
    if T is not None and T.shape != (t, 4, 4):
        raise BevappsError(f"ref_T_frame must have shape ({t}, 4, 4), got {T.shape}")
    # (T, 3, M, M); all-zero context (real KITTI here: no road, lane, obstacles) stays zero
    ctx = resample(shared, grid, out_grid, T, camera_height_m=config.camera_height_m) if shared.any() \
        else np.zeros((t, 3, m, m), np.float32)
    per_target = others[:, :, None] if config.target == "heatmap" else np.stack([others, mask], 2)
    flat = per_target.reshape(b * t, per_target.shape[2], n, n)
    Tb = None if T is None else np.broadcast_to(T, (b, t, 4, 4)).reshape(b * t, 4, 4)
    moved = resample(flat, grid, out_grid, Tb, camera_height_m=config.camera_height_m)
    moved = moved.reshape(b, t, -1, m, m)
    out = np.empty((b, t, 5, m, m), np.float32)
    out[:, :, 1:4] = ctx[None]
    out[:, :, 4] = moved[:, :, 0]
    if config.target == "heatmap":
        xz = target_xz_m if T is None else \
            transform_points_xz(T, target_xz_m.transpose(1, 0, 2), config.camera_height_m).transpose(1, 0, 2)
        out[:, :, 0] = gaussian_heatmaps(xz, out_grid, config.sigma_m)
    else:
        out[:, :, 0] = moved[:, :, 1]
    np.clip(out, 0.0, 1.0, out=out)
    return out


def observed_inputs(
    road: np.ndarray,
    vehicle: np.ndarray,
    label_image: np.ndarray,
    target_label: np.ndarray,
    target_xz_m: np.ndarray,
    grid: BevGrid,
    config: AdapterConfig,
    ref_T_frame: np.ndarray | None = None,
    lane: np.ndarray | None = None,
    obstacles: np.ndarray | None = None,
    target_box: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    render: bool = True,
) -> tuple[np.ndarray | None, np.ndarray]:
    """The forecaster's inputs for B targets observed over the same T frames.

    The one place where they are made: the forecasting windows of training and
    ``eval-forecast`` (:func:`forecast.inputs.dataset.build_sample`) and the online forecaster of
    ``bevapps forecast`` and the demo (:class:`bevapps.forecasting.run.OnlineForecaster`) both
    call it, so that the same layouts and target histories give the same model inputs.

    Args:
        road, vehicle, label_image, target_label, target_xz_m, grid, config, ref_T_frame, lane,
            obstacles, target_box: as :func:`render_channels` (layouts (T, N, N); the targets'
            labels (B, T), centres (B, T, 2) metres in each frame's own camera frame).
        render: False: no channels (None), only the centres (a baseline needs no channels).

    Returns:
        ``(channels, past_xz_m)``: (B, T, 5, M, M) float32 channels (:func:`render_channels`) and
        (B, T, 2) float64 target centres in the reference camera frame, metres (moved with
        ``ref_T_frame`` on the ground plane at ``config.camera_height_m``; as given without);
        channels None where ``render`` is False.

    Raises:
        BevappsError: as :func:`render_channels`.
    """
    channels = None
    if render:
        channels = render_channels(road, vehicle, label_image, target_label, target_xz_m, grid, config,
                                   ref_T_frame, lane, obstacles, target_box)
    xz = np.asarray(target_xz_m, np.float64)
    if ref_T_frame is None:
        return channels, xz
    past = transform_points_xz(ref_T_frame, xz.transpose(1, 0, 2), config.camera_height_m).transpose(1, 0, 2)
    return channels, past


@dataclass(frozen=True, eq=False)
class FrameChannels:
    """Channels of one frame for B targets.

    channels: (B, 5, M, M) float32 in INFER's order; track_id: (B,) int64; centre_xz_m:
    (B, 2) target centres (in the reference frame when ego-compensated); predicted: (B,)
    bool, True where the target's blob is missing this frame and its predicted position
    was used; grid: the grid of ``channels``; frame: frame index.
    """

    channels: np.ndarray
    track_id: np.ndarray
    centre_xz_m: np.ndarray
    predicted: np.ndarray
    grid: BevGrid | InferGrid
    frame: int = 0

    def __post_init__(self) -> None:
        b, m = len(self.track_id), self.grid.size
        if self.channels.shape != (b, 5, m, m) or self.channels.dtype != np.float32:
            raise BevappsError(
                f"FrameChannels.channels must be float32 ({b}, 5, {m}, {m}), got "
                f"{self.channels.dtype} {self.channels.shape}"
            )
        check_shape("FrameChannels.centre_xz_m", self.centre_xz_m, (b, 2), detail="(B = len(track_id))")
        check_shape("FrameChannels.predicted", self.predicted, (b,))
        if not np.isfinite(self.channels).all():
            raise BevappsError(f"frame {self.frame}: channels contain non-finite values")


@dataclass(frozen=True)
class InferAdapter:
    """Channels from a :class:`~layout.types.Layout` and the tracker's :class:`Detections`.

    The per-frame entry point for online use (``bevapps forecast``): ``frame_channels``
    renders one frame for a batch of track ids. Windows for training and evaluation are
    made by :mod:`forecast.inputs.dataset` with the same :func:`render_channels`.
    """

    config: AdapterConfig = field(default_factory=AdapterConfig)
    grid: BevGrid = field(default_factory=BevGrid)

    def __post_init__(self) -> None:
        if not isinstance(self.config, AdapterConfig):
            raise BevappsError(f"InferAdapter.config must be an AdapterConfig, got {type(self.config).__name__}")
        if not isinstance(self.grid, BevGrid):
            raise BevappsError(f"InferAdapter.grid must be a BevGrid, got {type(self.grid).__name__}")

    @property
    def output_grid(self) -> BevGrid | InferGrid:
        return self.config.output_grid(self.grid)

    def frame_channels(
        self,
        layout: Layout,
        detections: Detections,
        track_ids: np.ndarray | list[int],
        predicted_xz_m: dict[int, np.ndarray] | None = None,
        ref_T_frame: np.ndarray | None = None,
        lane: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
        sequence: str = "",
    ) -> FrameChannels:
        """Channels of one frame for the given track ids.

        Args:
            layout: the frame's layout (road, vehicle) on the adapter's grid.
            detections: the tracker's output for the same frame (``track_id`` filled in,
                ``label_image`` on the same grid).
            track_ids: (B,) int ids of the targets.
            predicted_xz_m: ``{track_id: (2,) centre (x, z) metres}`` for targets whose blob
                vanished this frame (occlusion: the tracker's predicted position).
            ref_T_frame: (4, 4) float transform of this frame into a reference camera frame, metres.
            lane: (N, N) float lane channel; ``None`` = zeros.
        obstacles: (N, N) float obstacle channel; ``None`` = zeros.
            sequence: the sequence name, for error messages.

        Returns:
            The :class:`FrameChannels`: channels (B, 5, M, M) float32 on :attr:`output_grid`,
            centres (B, 2) metres (in the reference frame when ``ref_T_frame`` is given).

        Raises:
            BevappsError: layout or detections on another grid or of another frame, or a target
                neither detected nor predicted (naming the sequence, frame and id).
        """
        if layout.grid != self.grid or detections.grid != self.grid:
            raise BevappsError(
                f"sequence {sequence or '?'} frame {layout.frame}: grid mismatch: adapter {self.grid}, "
                f"layout {layout.grid}, detections {detections.grid}"
            )
        if layout.frame != detections.frame:
            raise BevappsError(
                f"sequence {sequence or '?'}: layout of frame {layout.frame} given with detections of "
                f"frame {detections.frame}"
            )
        ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
        predicted_xz_m = predicted_xz_m or {}
        labels = np.zeros(len(ids), np.int64)
        xz = np.zeros((len(ids), 2))
        size = np.tile([[4.2, 1.8]], (len(ids), 1))
        yaw = np.zeros(len(ids))
        predicted = np.zeros(len(ids), bool)
        for i, tid in enumerate(ids.tolist()):
            hit = np.flatnonzero(detections.track_id == tid)
            if len(hit):
                k = int(hit[0])
                labels[i], xz[i] = k + 1, detections.centre_xz_m[k]
                size[i], yaw[i] = detections.size_lw_m[k], detections.yaw_rad[k]
            elif tid in predicted_xz_m:
                xz[i], predicted[i] = np.asarray(predicted_xz_m[tid], dtype=np.float64), True
            else:
                raise BevappsError(
                    f"sequence {sequence or '?'} frame {detections.frame}: target id {tid} is not among "
                    f"the frame's tracks ({', '.join(map(str, detections.track_id.tolist())) or 'none'}) "
                    "and has no predicted position"
                )
        T = None if ref_T_frame is None else np.asarray(ref_T_frame, dtype=np.float64)[None]
        ch = render_channels(
            layout.road[None],
            layout.vehicle[None],
            detections.label_image[None],
            labels[:, None],
            xz[:, None],
            self.grid,
            self.config,
            T,
            None if lane is None else lane[None],
            None if obstacles is None else obstacles[None],
            (size[:, None], yaw[:, None]),
        )[:, 0]
        centre = xz if T is None else transform_points_xz(T[0], xz, self.config.camera_height_m)
        return FrameChannels(ch, ids, centre, predicted, self.output_grid, int(layout.frame))
