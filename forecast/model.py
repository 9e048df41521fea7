"""ConvLSTM-ENet forecaster: pre-condition on 1 s of adapter frames, roll out 3 s.

The network (MonoLayout's forecasting appendix, after INFER): an ENet encoder
(:mod:`forecast.enet`), a ConvLSTM on the bottleneck features and one ConvLSTM on each
skip connection (``N/2`` and ``N/4``), and ENet's max-unpooling decoder, which adds the
recurrent skip states. One step maps the adapter's channels of frame ``t``
(``x (B, C, N, N)``, INFER's order: target heatmap, lane, obstacles, road, other vehicles)
to scores of the target's position at frame ``t + 1`` (``(B, N, N)``).

Heatmaps are the spatial softmax of those scores (each map sums to 1 over the grid).
The roll-out input of every step is made by the adapter's
:func:`forecast.infer_adapter.rollout_input`: the previous heatmap, min–max normalised
to [0, 1], replaces the target channel, and the context channels are frozen at the last
observed frame (``context = "frozen"``, the default: the only choice available online) or
taken from given future frames (``"per-frame"``, INFER's evaluation setting), as the
:class:`~forecast.infer_adapter.AdapterConfig` says. No ground truth of a future frame is
ever read during a roll-out (only in training, under an explicit teacher-forcing mask).

Usage::

    model = ConvLSTMENet.pretrained()   # forecast/weights/convlstm_enet_default.pt
    model.precondition(frames)          # frames: (10, C, N, N) or (B, 10, C, N, N)
    out = model.rollout(steps=30)       # out.heatmaps (T, N, N) / (B, T, N, N)
    out.trajectory_xz_m                 # (T, 2) / (B, T, 2), metres, camera frame

With ``frame = "cv"`` (the default) every step runs on a copy of the grid translated so
that its centre follows the target's constant-velocity extrapolation: observed frames and
the frozen context are resampled onto it, the fed-back heatmap already lies on it, and the
network predicts the deviation from constant velocity (a Gaussian log-prior at the centre
and a zero-initialised output layer make the untrained model exactly constant velocity).
``out.heatmaps`` are then on those frames (``out.offsets_xz_m``; ``out.grid_heatmaps()``
resamples them onto the input grid); trajectories are always on the input grid's frame.

Positions come from the heatmaps by ``"argmax"`` (cell centre of the peak),
``"soft-argmax"`` (expectation over the whole grid; default, the quantity the position
loss trains) or ``"local-soft-argmax"`` (expectation within ``soft_argmax_radius_cells``
of the peak), always through :class:`layout.grid.BevGrid`.

Checkpoints: one file (``torch.save`` of a dict: format tag, version, model config, CPU
state dict, optional extras), written atomically, read with ``weights_only=True``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from forecast.baselines import fit_constant_turn_rate
from forecast.convlstm import ConvLSTMCell, LSTMState
from forecast.enet import ENetConfig, ENetDecoder, ENetEncoder, parse_block
from forecast.infer_adapter import (
    CHANNELS,
    CONTEXT_MODES,
    AdapterConfig,
    gaussian_heatmaps,
    minmax_normalise,
    rollout_input,
)
from layout.checkpoint import checkpoint_payload, save_torch_atomic
from layout.errors import BevappsError, InputFormatError
from layout.grid import BevGrid
from layout.monolayout import load_weights_file
from layout.resnet import check_state_dict

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CONTEXT_MODES",
    "DEFAULT_WEIGHTS",
    "FRAMES",
    "POSITION_ESTIMATORS",
    "ConvLSTMENet",
    "Forecast",
    "ForecastModelConfig",
    "RolloutState",
    "convlstm_enet",
    "heatmap_positions",
]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "convlstm_enet_default.pt"
CHECKPOINT_FORMAT = "bevapps-forecast-convlstm-enet"
CHECKPOINT_VERSION = 1
POSITION_ESTIMATORS = ("argmax", "soft-argmax", "local-soft-argmax")
FRAMES = ("grid", "cv")
FRAME_VELOCITIES = ("last-frames", "least-squares", "ctrv")
HEADS = ("grid", "pooled")
_FLOAT32_TINY = float(np.finfo(np.float32).tiny)
_TINY = 1e-30  # below float32's smallest normal number (1.2e-38) only after a few products
# the largest float32 below float32(_TINY): for float32 x, ``x > _TINY_BELOW`` ⇔ ``x >= _TINY``
_TINY_BELOW = float(np.nextafter(np.float32(_TINY), np.float32(0)))


@dataclass(frozen=True)
class ForecastModelConfig:
    """The ``[model]`` section of ``configs/forecast.toml``.

    grid_size / grid_range_m: the BEV grid the model runs on (:class:`BevGrid`; side a
    multiple of 8; the adapter's native grid). The input is the adapter's five channels
    (:data:`forecast.infer_adapter.CHANNELS`, target first). widths … dropout: the ENet
    (:class:`ENetConfig`).
    lstm_kernel: ConvLSTM gate kernel. input_pool: the network runs on the inputs
    average-pooled by this factor and its scores are bilinearly upsampled back to the grid
    (1 = full resolution; 2 quarters the cost, the heatmaps stay on the grid). position: how positions are read from heatmaps.
    frame_rate_hz: time step of the roll-out (KITTI: 10 Hz).
    frame: where the network looks. ``"grid"``: every step on the input grid itself.
    ``"cv"`` (default): every step on a copy of the grid translated so that its centre
    follows the target's constant-velocity extrapolation (velocity = mean displacement of
    the target channel's centre over the last ``frame_velocity_frames`` observed frames);
    the network then predicts where the target deviates from constant velocity, and a
    target never leaves the network's view because the input grid ends.
    frame_velocity: how the ``"cv"`` frame's motion is fitted. ``"last-frames"`` (the
    checkpoints before it had the option): anchored at the last observed centre, velocity
    = mean displacement over the last ``frame_velocity_frames`` frames.
    ``"least-squares"``: a least-squares straight line through *all* observed centres,
    anchored at its point at the last frame (:func:`forecast.baselines.least_squares_velocity`,
    the strongest constant-velocity baseline), so the untrained model is that baseline.
    ``"ctrv"``: the frame follows the constant-turn-rate fit of the observed centres
    (:func:`forecast.baselines.constant_turn_rate`: speed and heading at the last frame, yaw
    rate), an arc instead of a line, so the untrained model is the CTRV baseline.
    head: where the scores live. ``"grid"`` (the checkpoints before the option): upsampled
    back to the input grid, every step's softmax, feedback and read-out on N × N cells.
    ``"pooled"``: on the pooled grid the network runs on (N/p cells a side,
    :attr:`ConvLSTMENet.head_grid`): the softmax, the fed-back heatmap and the soft-argmax
    read-out (sub-cell: the expectation of the cell centres) stay there, so no step touches
    N × N maps; :meth:`Forecast.grid_heatmaps` still gives N × N maps on the input grid.
    Needs ``frame = "cv"``.
    prior_sigma_m: ``"cv"`` only: a Gaussian log-prior of this sigma at the frame centre is
    added to the scores, and the output layer starts at zero, so an untrained network *is*
    the constant-velocity forecast and training learns the correction (0 = no prior).
    """

    grid_size: int = 128
    grid_range_m: float = 40.0
    widths: tuple[int, ...] = (8, 16, 32)
    stage1_blocks: tuple[str, ...] = ("regular",)
    stage2_blocks: tuple[str, ...] = ("regular", "dilated2", "asymmetric5", "dilated4")
    decoder_blocks: tuple[int, ...] = (1, 1)
    projection_ratio: int = 4
    dropout: float = 0.0
    lstm_kernel: int = 3
    input_pool: int = 2
    position: str = "soft-argmax"
    soft_argmax_radius_cells: int = 3
    frame_rate_hz: float = 10.0
    frame: str = "cv"
    frame_velocity_frames: int = 3
    prior_sigma_m: float = 2.0
    frame_velocity: str = "last-frames"
    head: str = "grid"

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(self.widths))
        object.__setattr__(self, "decoder_blocks", tuple(self.decoder_blocks))
        object.__setattr__(self, "stage1_blocks", tuple(self.stage1_blocks))
        object.__setattr__(self, "stage2_blocks", tuple(self.stage2_blocks))
        grid = self.grid  # validates size / range
        if not isinstance(self.input_pool, int) or self.input_pool < 1:
            raise BevappsError(f"model.input_pool must be a positive integer, got {self.input_pool!r}")
        if grid.size % (8 * self.input_pool):
            raise BevappsError(f"model.grid_size must be a multiple of 8 × input_pool = {8 * self.input_pool} "
                               f"(three 2× poolings after the input pooling), got {grid.size}")
        if self.position not in POSITION_ESTIMATORS:
            raise BevappsError(f"unknown model.position {self.position!r}; valid: {', '.join(POSITION_ESTIMATORS)}")
        if not isinstance(self.lstm_kernel, int) or self.lstm_kernel < 1 or self.lstm_kernel % 2 == 0:
            raise BevappsError(f"model.lstm_kernel must be a positive odd integer, got {self.lstm_kernel!r}")
        if self.soft_argmax_radius_cells < 0:
            raise BevappsError(f"model.soft_argmax_radius_cells must be >= 0, got {self.soft_argmax_radius_cells}")
        if not self.frame_rate_hz > 0:
            raise BevappsError(f"model.frame_rate_hz must be > 0, got {self.frame_rate_hz}")
        if self.frame not in FRAMES:
            raise BevappsError(f"unknown model.frame {self.frame!r}; valid: {', '.join(FRAMES)}")
        if not isinstance(self.frame_velocity_frames, int) or self.frame_velocity_frames < 1:
            raise BevappsError(f"model.frame_velocity_frames must be a positive integer, "
                               f"got {self.frame_velocity_frames!r}")
        if self.frame_velocity not in FRAME_VELOCITIES:
            raise BevappsError(f"unknown model.frame_velocity {self.frame_velocity!r}; "
                               f"valid: {', '.join(FRAME_VELOCITIES)}")
        if self.head not in HEADS:
            raise BevappsError(f"unknown model.head {self.head!r}; valid: {', '.join(HEADS)}")
        if self.head == "pooled" and self.frame != "cv":
            raise BevappsError("model.head = 'pooled' needs model.frame = 'cv'")
        if not self.prior_sigma_m >= 0:
            raise BevappsError(f"model.prior_sigma_m must be >= 0, got {self.prior_sigma_m}")
        for b in (*self.stage1_blocks, *self.stage2_blocks):
            parse_block(b)
        self.enet_config()  # validates widths etc.

    @property
    def grid(self) -> BevGrid:
        return BevGrid(self.grid_size, self.grid_range_m)

    @property
    def head_grid(self) -> BevGrid:
        """The grid of the scores and heatmaps: the input grid, or the pooled one (``head = "pooled"``)."""
        if self.head == "pooled":
            return BevGrid(self.grid_size // self.input_pool, self.grid_range_m)
        return self.grid

    @property
    def in_channels(self) -> int:
        return len(CHANNELS)

    @property
    def time_step_s(self) -> float:
        return 1.0 / self.frame_rate_hz

    def enet_config(self) -> ENetConfig:
        return ENetConfig(in_channels=self.in_channels, out_channels=1, widths=self.widths,  # type: ignore[arg-type]
                          stage1_blocks=self.stage1_blocks, stage2_blocks=self.stage2_blocks,
                          decoder_blocks=self.decoder_blocks,  # type: ignore[arg-type]
                          projection_ratio=self.projection_ratio, dropout=self.dropout)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | PathLike | None = None) -> "ForecastModelConfig":
        """Checkpoint config → config; unknown keys and bad values name the file."""
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(valid))
        if unknown:
            raise InputFormatError(f"model config has unknown key(s) {', '.join(unknown)} (another architecture "
                                   f"or a newer version?); valid keys: {', '.join(valid)}", path)
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
        except (BevappsError, TypeError) as exc:
            raise InputFormatError(f"bad model config: {exc}", path) from None


@dataclass(frozen=True, eq=False)
class Forecast:
    """A roll-out. heatmaps: (T, N, N) or (B, T, N, N) spatial-softmax probabilities of the
    target's position at each future frame, each on its *forecast frame*: the model's grid
    translated by ``offsets_xz_m`` (T, 2) / (B, T, 2) metres, i.e. cell centre ``q`` of map
    ``t`` is the point ``q + offsets_xz_m[t]`` of the input grid (zero offsets for
    ``frame = "grid"``; see :meth:`grid_heatmaps`). trajectory_xz_m: (T, 2) or (B, T, 2)
    lateral x and forward z, metres, in the camera frame the inputs were expressed in."""

    heatmaps: Tensor
    trajectory_xz_m: Tensor
    time_step_s: float
    offsets_xz_m: Tensor | None = None
    grid: BevGrid | None = None
    input_grid: BevGrid | None = None

    @property
    def steps(self) -> int:
        return int(self.heatmaps.shape[-3])

    @property
    def horizon_s(self) -> float:
        return self.steps * self.time_step_s

    def grid_heatmaps(self) -> Tensor:
        """The heatmaps resampled onto the input grid (the part of each that falls on it),
        (T, N, N) / (B, T, N, N): a pooled head's maps are upsampled bilinearly (each cell then
        holds the probability of a cell of the input grid)."""
        maps = self.heatmaps
        if self.offsets_xz_m is None or self.grid is None or not bool(self.offsets_xz_m.any()):
            back = maps
        else:
            lead = maps.shape[:-2]
            flat = maps.reshape(-1, 1, *maps.shape[-2:])
            back = shift_maps(flat, -self.offsets_xz_m.reshape(-1, 2), self.grid.range_m).reshape(*lead, *maps.shape[-2:])
        if self.input_grid is not None and self.input_grid.size != back.shape[-1]:
            lead = back.shape[:-2]
            n = self.input_grid.size
            scale = (back.shape[-1] / n) ** 2
            up = F.interpolate(back.reshape(-1, 1, *back.shape[-2:]), size=(n, n), mode="bilinear",
                               align_corners=False)
            back = (up * scale).reshape(*lead, n, n)
        return back


def shift_maps(maps: Tensor, offsets_xz_m: Tensor, range_m: float) -> Tensor:
    """Translated copies of maps: maps (B, C, n, n) on a square grid of side ``range_m``
    metres (any resolution), offsets (B, 2) metres → (B, C, n, n) whose cell at point ``q``
    holds the bilinear sample of the input at ``q + offset`` (zeros beyond the grid).

    Rows run from far (large z) to near, columns from left to right, as :class:`BevGrid`."""
    b = maps.shape[0]
    theta = torch.zeros(b, 2, 3, dtype=maps.dtype, device=maps.device)
    theta[:, 0, 0] = 1.0
    theta[:, 1, 1] = 1.0
    theta[:, 0, 2] = offsets_xz_m[:, 0].to(maps.dtype) * (2.0 / range_m)   # x → columns
    theta[:, 1, 2] = -offsets_xz_m[:, 1].to(maps.dtype) * (2.0 / range_m)  # z → rows, upwards
    coords = F.affine_grid(theta, list(maps.shape), align_corners=False)
    return F.grid_sample(maps, coords, mode="bilinear", padding_mode="zeros", align_corners=False)


def least_squares_line_torch(pos_xz_m: Tensor) -> tuple[Tensor, Tensor]:
    """(B, T, 2) finite centres → the least-squares line's point at the last frame (B, 2) and
    its velocity (B, 2) metres per frame (:func:`forecast.baselines.least_squares_line`)."""
    t = pos_xz_m.shape[1]
    if t < 2:
        return pos_xz_m[:, -1], torch.zeros_like(pos_xz_m[:, -1])
    k = torch.arange(t, dtype=pos_xz_m.dtype, device=pos_xz_m.device) - (t - 1)
    dk = k - k.mean()
    mean = pos_xz_m.mean(1)
    vel = (dk.view(1, -1, 1) * (pos_xz_m - mean[:, None])).sum(1) / (dk * dk).sum()
    return mean - k.mean() * vel, vel


@dataclass(frozen=True, eq=False)
class RolloutState:
    """What a roll-out continues from: the three ConvLSTM states, the scores the last step
    produced (``(B, N, N)``, the prediction of the next frame), the last *observed* frame
    (``(B, 5, N, N)``, whose context channels a frozen roll-out reuses) and whether the
    caller passed a batch. For ``frame = "cv"`` also the frame's motion: ``anchor_xz_m``
    (B, 2) the target's last observed centre, ``velocity_xz_m`` (B, 2) metres per frame
    (``frame_velocity = "ctrv"``: (B, 3), the velocity at the last frame and the yaw rate,
    rad per frame),
    and ``frame_index``: frames after the last observed one of the frame ``logits`` is on
    (1 after :meth:`ConvLSTMENet.precondition`)."""

    lstm: tuple[LSTMState, LSTMState, LSTMState]
    logits: Tensor
    last_observed: Tensor
    batched: bool
    anchor_xz_m: Tensor | None = None
    velocity_xz_m: Tensor | None = None
    frame_index: int = 1
    prepared_last: Tensor | None = None  # the last observed frame as the encoder reads it (pooled), unshifted


def heatmap_positions(
    probabilities: Tensor, grid: BevGrid, method: str = "local-soft-argmax", radius_cells: int = 3
) -> Tensor:
    """Positions from heatmaps: (..., N, N) probabilities → (..., 2) ``(x, z)`` metres.

    ``"argmax"``: centre of the most probable cell. ``"soft-argmax"``: expectation of the
    cell centres under the (renormalised) map. ``"local-soft-argmax"``: the expectation
    over the cells within ``radius_cells`` (Chebyshev) of the argmax, robust to a second
    mode far away.
    """
    if method not in POSITION_ESTIMATORS:
        raise BevappsError(f"unknown position method {method!r}; valid: {', '.join(POSITION_ESTIMATORS)}")
    n = grid.size
    if probabilities.shape[-2:] != (n, n):
        raise BevappsError(f"heatmaps must end in {grid.shape} for {grid}, got {tuple(probabilities.shape)}")
    centres = torch.as_tensor(grid.cell_centres_m(), dtype=probabilities.dtype, device=probabilities.device)
    flat = probabilities.flatten(-2)  # (..., N²)
    if method == "argmax":
        return centres.view(-1, 2)[flat.argmax(dim=-1)]
    if method == "local-soft-argmax":
        idx = flat.argmax(dim=-1)
        r = torch.arange(n, device=flat.device)
        pr, pc = (idx // n)[..., None, None], (idx % n)[..., None, None]
        near = ((r.view(n, 1) - pr).abs() <= radius_cells) & ((r.view(1, n) - pc).abs() <= radius_cells)
        flat = flat * near.flatten(-2).to(flat.dtype)
    w = flat / flat.sum(dim=-1, keepdim=True).clamp_min(1e-30)
    return w @ centres.view(-1, 2)


class ConvLSTMENet(nn.Module):
    """ENet encoder → ConvLSTM (bottleneck and both skips) → ENet decoder; see the module doc."""

    def __init__(self, config: ForecastModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ForecastModelConfig()
        c = self.config
        w0, w1, w2 = c.widths
        ecfg = c.enet_config()
        self.encoder = ENetEncoder(ecfg)
        self.lstm_skip0 = ConvLSTMCell(w0, w0, c.lstm_kernel)
        self.lstm_skip1 = ConvLSTMCell(w1, w1, c.lstm_kernel)
        self.lstm_bottleneck = ConvLSTMCell(w2, w2, c.lstm_kernel)
        self.decoder = ENetDecoder(ecfg)
        self._state: RolloutState | None = None
        grid = c.head_grid
        # where a "cv" frame puts the extrapolation: the centre of cell (N/2, N/2) of the head
        # grid, so that a map peaked there reads back exactly that point by every position estimator
        mid = grid.cells_to_metres(np.array([grid.size // 2, grid.size // 2]))
        self.register_buffer("_grid_centre", torch.tensor(mid, dtype=torch.float32), persistent=False)
        prior = None
        if c.frame == "cv" and c.prior_sigma_m > 0:
            centres = torch.as_tensor(grid.cell_centres_m(), dtype=torch.float32)  # (N, N, 2)
            prior = -((centres - self._grid_centre) ** 2).sum(-1) / (2 * c.prior_sigma_m**2)
            # the network's correction starts at zero: the untrained model is constant velocity
            nn.init.zeros_(self.decoder.head.weight)
            nn.init.zeros_(self.decoder.head.bias)
        self.register_buffer("_prior", prior, persistent=False)

    @property
    def grid(self) -> BevGrid:
        """The input grid (the adapter's; what ``frames`` are on)."""
        return self.config.grid

    @property
    def head_grid(self) -> BevGrid:
        """The grid of the scores and heatmaps (:attr:`ForecastModelConfig.head_grid`)."""
        return self.config.head_grid

    @property
    def pooled_head(self) -> bool:
        return self.config.head == "pooled"

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # -- one step ---------------------------------------------------------------------------------

    @property
    def moving_frame(self) -> bool:
        """Whether the network runs on the constant-velocity frame (``config.frame = "cv"``)."""
        return self.config.frame == "cv"

    def step(
        self, x: Tensor, lstm: tuple[LSTMState, LSTMState, LSTMState] | None = None,
        offset_xz_m: Tensor | None = None,
    ) -> tuple[Tensor, tuple[LSTMState, LSTMState, LSTMState]]:
        """x: (B, C, N, N) frame t → scores (B, N, N) of the target at t + 1, new LSTM states.

        ``frame = "cv"``: ``offset_xz_m`` (B, 2) is frame t's offset (see :meth:`frame_offsets`);
        x is on the input grid and is translated onto that frame, the scores are on frame t + 1's."""
        if not self.moving_frame:
            return self._core(self._prepare(x), lstm)
        if offset_xz_m is None:
            raise BevappsError("a model with frame = 'cv' needs each step's frame offset (offset_xz_m)")
        return self._core(self._shift(self._prepare(x), offset_xz_m), lstm)

    def step_on_frame(
        self, target: Tensor, context: Tensor, offset_xz_m: Tensor,
        lstm: tuple[LSTMState, LSTMState, LSTMState] | None = None,
    ) -> tuple[Tensor, tuple[LSTMState, LSTMState, LSTMState]]:
        """One roll-out step of a ``frame = "cv"`` model: target (B, 1, N, N) already on frame t
        (the fed-back heatmap), context (B, 4, N, N) on the input grid, offset (B, 2) of frame
        t → scores (B, N, N) on frame t + 1, new LSTM states."""
        if self.pooled_head:  # the fed-back map is on the pooled grid already
            tgt = torch.threshold(target, _TINY_BELOW, 0.0) if target.shape[-1] != self.config.grid_size \
                else self._prepare(target)
        else:
            tgt = self._prepare(target)
        x = torch.cat([tgt, self._shift(self._prepare(context), offset_xz_m)], dim=1)
        return self._core(x, lstm)

    # -- the constant-velocity frame ----------------------------------------------------------------

    def _shift(self, prepared: Tensor, offset_xz_m: Tensor) -> Tensor:
        return shift_maps(prepared, offset_xz_m, self.config.grid_range_m)

    def channel_centres(self, maps: Tensor) -> Tensor:
        """Centroids of non-negative maps (the target channel): (..., N, N) → (..., 2) metres."""
        return heatmap_positions(maps.clamp_min(0), self.grid, "soft-argmax")

    def frame_motion(self, frames: Tensor, history_xz_m: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Observed frames (B, T, C, N, N) → the target's last centre (B, 2) and its velocity
        (B, 2), metres per frame: the mean displacement over the last ``frame_velocity_frames``
        frames of the target's observed centres ``history_xz_m`` (B, T, 2) when given (the
        tracker's, in the frames' camera frame), else of the target channel's centroids
        (biased where a heatmap is cut by the grid's edge). Zero velocity with one frame."""
        if history_xz_m is not None:
            pos = torch.as_tensor(history_xz_m, device=frames.device).to(frames.dtype)
            if pos.shape != (*frames.shape[:2], 2) or not bool(torch.isfinite(pos).all()):
                raise BevappsError(f"history_xz_m must be finite with shape {(*frames.shape[:2], 2)} for these "
                                   f"frames, got {tuple(pos.shape)}")
        else:
            pos = self.channel_centres(frames[:, :, 0])
        if self.config.frame_velocity == "least-squares":
            return least_squares_line_torch(pos)
        if self.config.frame_velocity == "ctrv":  # (B, 3) "velocity": metres per frame and the yaw rate
            a, v, w = fit_constant_turn_rate(pos.detach().cpu().numpy().astype(np.float64),
                                             frame_rate_hz=self.config.frame_rate_hz)
            motion = np.concatenate([v, w[:, None]], 1)
            return (torch.as_tensor(a, dtype=pos.dtype, device=pos.device),
                    torch.as_tensor(motion, dtype=pos.dtype, device=pos.device))
        k = min(self.config.frame_velocity_frames, frames.shape[1] - 1)
        vel = (pos[:, -1] - pos[:, -1 - k]) / k if k > 0 else torch.zeros_like(pos[:, -1])
        return pos[:, -1], vel

    def frame_offsets(self, anchor_xz_m: Tensor, velocity_xz_m: Tensor, index: Tensor | list[int]) -> Tensor:
        """Offsets (B, K, 2) metres of the frames ``index`` (K,) frames after the last observed
        one (negative: observed frames): the constant-velocity point ``anchor + index · velocity``
        minus the frame centre (the centre of cell (N/2, N/2)), so that a point ``q`` of the frame
        is ``q + offset`` on the grid."""
        idx = torch.as_tensor(index, dtype=anchor_xz_m.dtype, device=anchor_xz_m.device)
        centre = self._grid_centre.to(idx.dtype)
        if velocity_xz_m.shape[-1] == 3:  # "ctrv": (vx, vz, yaw rate) → points on the arc
            v, w = velocity_xz_m[:, :2].double(), velocity_xz_m[:, 2:].double()  # (B, 2), (B, 1)
            k = idx.double().view(1, -1)
            speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
            th = torch.atan2(v[:, 1:], v[:, :1])
            small = w.abs() < 1e-9
            ws = torch.where(small, torch.ones_like(w), w)
            dx = torch.where(small, speed * k * torch.cos(th), speed / ws * (torch.sin(th + w * k) - torch.sin(th)))
            dz = torch.where(small, speed * k * torch.sin(th), speed / ws * (torch.cos(th) - torch.cos(th + w * k)))
            path = torch.stack([dx, dz], -1).to(anchor_xz_m.dtype)
            return anchor_xz_m[:, None] + path - centre
        return anchor_xz_m[:, None] + velocity_xz_m[:, None] * idx.view(1, -1, 1) - centre

    def output_offsets(self, state: RolloutState, steps: int) -> Tensor:
        """Offsets (B, steps, 2) of the maps :meth:`continue_rollout` returns from ``state``
        (zeros for ``frame = "grid"``)."""
        b = state.logits.shape[0]
        if not self.moving_frame or state.anchor_xz_m is None or state.velocity_xz_m is None:
            return state.logits.new_zeros(b, steps, 2)
        return self.frame_offsets(state.anchor_xz_m, state.velocity_xz_m,
                                  list(range(state.frame_index, state.frame_index + steps)))

    def target_heatmaps(self, xz_m: Tensor, offsets_xz_m: Tensor, sigma_m: float) -> tuple[Tensor, Tensor]:
        """The adapter's Gaussian maps (:func:`~forecast.infer_adapter.gaussian_heatmaps`, peak 1)
        of points (..., 2) on their frames (offsets (..., 2)) → (maps (..., N, N), on-frame
        (...,) bool): training targets and teacher-forcing inputs on the frames the network
        predicts on."""
        q = (xz_m - offsets_xz_m).detach().cpu().numpy()
        grid = self.head_grid
        maps = torch.from_numpy(gaussian_heatmaps(q, grid, sigma_m)).to(offsets_xz_m.device)
        return maps, torch.from_numpy(grid.contains(q)).to(offsets_xz_m.device)

    def _prepare(self, x: Tensor, nonnegative: bool = False) -> Tensor:
        """(B, C, N, N) inputs → what the encoder reads: subnormals zeroed, ``input_pool``-pooled.

        Element- and plane-wise, so channels (or frames) may be prepared separately or together
        with the same result; the roll-out prepares the frozen context channels only once.
        nonnegative: the caller knows ``x >= 0`` (the fed-back heatmap), so ``|x| = x``."""
        # Gaussian tails and fed-back softmax maps hold float32 subnormals, which make CPU
        # convolutions many times slower; they carry no information, so they become zeros.
        pool = self.config.input_pool
        if pool > 2:  # pool first (pool² fewer values to clean); the pooled map is cleaned the same way
            x = F.avg_pool2d(x, pool)
            return torch.threshold(x, _TINY_BELOW, 0.0) if nonnegative else x.masked_fill(x.abs() < _TINY, 0.0)
        if nonnegative:  # x >= 0 and finite: keep x >= TINY, zero below, in one fused pass
            x = torch.threshold(x, _TINY_BELOW, 0.0)
        else:
            x = x.masked_fill(x.abs() < _TINY, 0.0)
        if pool == 2:
            # F.avg_pool2d(x, 2), summed in its order ((x00 + x01) + x10) + x11, then / 4:
            # the same numbers, about 3x faster on CPU for these small maps
            return (x[..., ::2, ::2] + x[..., ::2, 1::2] + x[..., 1::2, ::2] + x[..., 1::2, 1::2]) / 4
        return x

    def _core(
        self, x: Tensor, lstm: tuple[LSTMState, LSTMState, LSTMState] | None = None
    ) -> tuple[Tensor, tuple[LSTMState, LSTMState, LSTMState]]:
        """Prepared inputs (B, C, N/p, N/p) → scores (B, N, N), new LSTM states."""
        s_skip0, s_skip1, s_bott = lstm if lstm is not None else (None, None, None)
        e = self.encoder(x)
        h0, s_skip0 = self.lstm_skip0(e.skips[0], s_skip0)
        h1, s_skip1 = self.lstm_skip1(e.skips[1], s_skip1)
        hb, s_bott = self.lstm_bottleneck(e.features, s_bott)
        return self._decode(hb, (h0, h1), e.indices), (s_skip0, s_skip1, s_bott)

    def _decode(self, hb: Tensor, skips: tuple[Tensor, Tensor], indices: tuple[Tensor, Tensor]) -> Tensor:
        logits = self.decoder(hb, skips, indices)
        pool = self.config.input_pool
        if pool > 1 and not self.pooled_head:
            logits = F.interpolate(logits, scale_factor=pool, mode="bilinear", align_corners=False)
        if self._prior is not None:
            return logits[:, 0] + self._prior
        return logits[:, 0]

    def heatmap(self, logits: Tensor) -> Tensor:
        """Scores (..., N, N) → spatial-softmax probabilities (..., N, N)."""
        return torch.softmax(logits.flatten(-2), dim=-1).view_as(logits)

    def positions(self, heatmaps: Tensor) -> Tensor:
        """(..., N, N) probabilities → (..., 2) metres, by ``config.position``."""
        return heatmap_positions(heatmaps, self.head_grid, self.config.position, self.config.soft_argmax_radius_cells)

    # -- checked inputs ------------------------------------------------------------------------------

    def _frames(self, frames: Tensor, what: str, min_frames: int = 1) -> tuple[Tensor, bool]:
        frames = torch.as_tensor(frames)
        batched = frames.ndim == 5
        if frames.ndim == 4:
            frames = frames[None]
        n, ch = self.config.grid_size, self.config.in_channels
        if frames.ndim != 5 or frames.shape[2:] != (ch, n, n) or frames.shape[1] < min_frames:
            raise BevappsError(f"{what} must have shape (T, {ch}, {n}, {n}) or (B, T, {ch}, {n}, {n}) with "
                               f"T >= {min_frames}, got {tuple(frames.shape)}")
        if not frames.is_floating_point():
            raise BevappsError(f"{what} must be floating point, got {frames.dtype}")
        frames = frames.to(device=self.device, dtype=torch.float32)
        # min and max propagate NaN and reach ±inf when present: finite extremes ⇔ all finite
        # (one pass over the frames instead of isfinite's several)
        if frames.numel() and not torch.isfinite(torch.stack(torch.aminmax(frames))).all():
            raise BevappsError(f"{what} contains non-finite values")
        return frames, batched

    # -- sequences ------------------------------------------------------------------------------------

    def observe(self, frames: Tensor, lstm: tuple | None = None,
                history_xz_m: Tensor | None = None) -> tuple[Tensor, tuple]:
        """Teacher-forced run: frames (B, T, C, N, N) → scores (B, T, N, N) (step t predicts t + 1;
        ``frame = "cv"``: on frame t + 1 of the frames :meth:`frame_motion` of ``frames`` defines,
        the last observed frame being index 0)."""
        out = []
        t_all = frames.shape[1]
        offs = None
        if self.moving_frame:
            offs = self.frame_offsets(*self.frame_motion(frames, history_xz_m), list(range(1 - t_all, 1)))
        for t in range(t_all):
            logits, lstm = self.step(frames[:, t], lstm, None if offs is None else offs[:, t])
            out.append(logits)
        return torch.stack(out, dim=1), lstm  # type: ignore[return-value]

    def continue_rollout(
        self,
        state: RolloutState,
        steps: int,
        *,
        adapter: AdapterConfig | None = None,
        future_context: Tensor | None = None,
        teacher_heatmaps: Tensor | None = None,
        teacher_mask: Tensor | None = None,
        detach_feedback: bool = False,
    ) -> tuple[Tensor, RolloutState]:
        """Scores of the next ``steps`` frames (B, steps, N, N), the first being the prediction
        ``state`` already holds; then the state after the last step.

        Each step's input is :func:`~forecast.infer_adapter.rollout_input` of the previous
        heatmap under ``adapter`` (default :class:`AdapterConfig`: frozen context, min–max
        feedback). future_context: (B, S, 4, N, N) context channels of the future frames
        (S >= steps − 1; frame 0 = the first predicted frame), needed for
        ``adapter.context = "per-frame"``. Training only: where ``teacher_mask (B, S)`` is
        True the target channel is ``teacher_heatmaps (B, S, N, N)`` (the true future
        heatmaps) instead of the fed-back prediction (scheduled teacher forcing).
        """
        adapter = adapter or AdapterConfig()
        if steps < 1:
            raise BevappsError(f"roll-out steps must be >= 1, got {steps}")
        b = state.logits.shape[0]
        need = steps - 1
        for name, a, tail in (("future_context", future_context, 3), ("teacher_heatmaps", teacher_heatmaps, 2)):
            if a is not None and (a.ndim != 2 + tail or a.shape[0] != b or a.shape[1] < need):
                raise BevappsError(f"{name} must have {2 + tail} dimensions (B={b}, S>={need}, …), "
                                   f"got {tuple(a.shape)}")
        if adapter.context == "per-frame" and future_context is None and need > 0:
            raise BevappsError("adapter.context = 'per-frame' needs future_context (the future frames' context "
                               "channels)")
        if (teacher_mask is None) != (teacher_heatmaps is None):
            raise BevappsError("teacher forcing needs both teacher_heatmaps and teacher_mask")
        lstm, logits = state.lstm, state.logits
        out = [logits]
        offs = self.output_offsets(state, steps)  # frame of the input of step k: offs[:, k − 1]
        if adapter.context == "frozen" and teacher_mask is None:
            logits_all, _, new_state = self._frozen_rollout(state, steps, adapter, detach_feedback)
            return logits_all, new_state
        for k in range(1, steps):
            heat = self.heatmap(logits)
            if detach_feedback:
                heat = heat.detach()
            ctx = None if future_context is None else future_context[:, k - 1]
            if self.pooled_head:  # target map on the pooled grid, context on the input grid
                tgt = minmax_normalise(heat[:, None], where=f"roll-out step {k}") if adapter.minmax_feedback \
                    else heat[:, None]
                if teacher_mask is not None:
                    m = teacher_mask[:, k - 1].view(-1, 1, 1, 1).to(tgt.dtype)
                    tgt = m * teacher_heatmaps[:, k - 1, None] + (1 - m) * tgt  # type: ignore[index]
                context = state.last_observed[:, 1:] if ctx is None or adapter.context == "frozen" else ctx
                logits, lstm = self.step_on_frame(tgt, context, offs[:, k - 1], lstm)
                out.append(logits)
                continue
            x = rollout_input(heat[:, None], state.last_observed, adapter, ctx, where=f"roll-out step {k}")
            if teacher_mask is not None:
                m = teacher_mask[:, k - 1].view(-1, 1, 1).to(x.dtype)
                x = torch.cat([(m * teacher_heatmaps[:, k - 1] + (1 - m) * x[:, 0])[:, None], x[:, 1:]], 1)  # type: ignore[index]
            if self.moving_frame:
                # the fed-back (or teacher) target map is on its frame already; the context is
                # on the input grid and is moved onto that frame
                logits, lstm = self.step_on_frame(x[:, :1], x[:, 1:], offs[:, k - 1], lstm)
            else:
                logits, lstm = self.step(x, lstm)
            out.append(logits)
        return torch.stack(out, dim=1), dataclasses.replace(state, lstm=lstm, logits=logits,
                                                            frame_index=state.frame_index + steps - 1)

    def _frozen_rollout(
        self, state: RolloutState, steps: int, adapter: AdapterConfig, detach_feedback: bool = False
    ) -> tuple[Tensor, Tensor, RolloutState]:
        """The roll-out with frozen context and no teacher forcing (every test-time roll-out):
        scores (B, steps, N, N), their heatmaps (B, steps, N, N) and the state after it.

        The same computation as the general loop of :meth:`continue_rollout`, whose input
        each step is ``rollout_input`` (fed-back target channel + the last observed frame's
        context), without recomputing what does not change: the frozen context channels are
        prepared (subnormals zeroed, pooled) once, and each step prepares only the fed-back
        target channel; the heatmaps the feedback needed are kept, not recomputed."""
        # the context channels as the encoder reads them: pre-conditioning prepared them already
        ctx = state.prepared_last[:, 1:] if state.prepared_last is not None else self._prepare(state.last_observed[:, 1:])
        ctx_steps = None
        if self.moving_frame and steps > 1:  # the context on every step's frame, in one resampling
            b = ctx.shape[0]
            offs = self.output_offsets(state, steps - 1)  # frames of the inputs of steps 1 … steps − 1
            ctx_steps = self._shift(ctx.repeat_interleave(steps - 1, dim=0), offs.flatten(0, 1))
            ctx_steps = ctx_steps.unflatten(0, (b, steps - 1))
        lstm, logits = state.lstm, state.logits
        out, heats = [logits], []
        for k in range(1, steps):
            heat = self.heatmap(logits)
            heats.append(heat)
            if detach_feedback:
                heat = heat.detach()
            target = heat[:, None]
            if adapter.minmax_feedback:
                # minmax_normalise's numbers in three kernels (a softmax map is non-negative; a
                # constant map gives zeros; non-finite values are caught once, after the roll-out)
                lo, hi = torch.aminmax(target.flatten(1), dim=1)
                target = (target - lo.view(-1, 1, 1, 1)) / (hi - lo).clamp_min(_FLOAT32_TINY).view(-1, 1, 1, 1)
            ctx_k = ctx if ctx_steps is None else ctx_steps[:, k - 1]
            tgt = target.to(ctx.dtype)
            tgt = torch.threshold(tgt, _TINY_BELOW, 0.0) if self.pooled_head else self._prepare(tgt, nonnegative=True)
            x = torch.cat([tgt, ctx_k], dim=1)
            logits, lstm = self._core(x, lstm)
            out.append(logits)
        heats.append(self.heatmap(logits))
        if not bool(torch.isfinite(torch.stack(torch.aminmax(logits))).all()):  # NaN / ±inf propagate to the end
            raise BevappsError(f"non-finite scores in the roll-out (after {steps} steps)")
        return (torch.stack(out, dim=1), torch.stack(heats, dim=1),
                dataclasses.replace(state, lstm=lstm, logits=logits, frame_index=state.frame_index + steps - 1))

    # -- the public API -------------------------------------------------------------------------------

    def precondition(self, frames: Tensor, history_xz_m: Tensor | None = None) -> RolloutState:
        """Run the observed frames (10 for 1 s at 10 Hz): (T, 5, N, N) or (B, T, 5, N, N).

        history_xz_m: (T, 2) or (B, T, 2) the target's observed centres in the frames' camera
        frame (``frame = "cv"``: the constant-velocity frame is taken from them; default: from
        the target channel, see :meth:`frame_motion`).

        Returns (and keeps, for :meth:`rollout`) the state after the last observed frame.
        """
        x, batched = self._frames(frames, "frames")
        b, t = x.shape[:2]
        # The encoder does not depend on the recurrent state: all frames go through it in one
        # batch; the ConvLSTMs then run frame by frame, and only the last frame is decoded
        # (the earlier frames' predictions are not part of the state).
        prepared = self._prepare(x.flatten(0, 1))
        prepared_last = prepared.unflatten(0, (b, t))[:, -1]
        anchor = velocity = None
        if self.moving_frame:  # frame k of the observed frames sits at index k − (t − 1)
            hist = None
            if history_xz_m is not None:
                hist = torch.as_tensor(history_xz_m, device=x.device)
                hist = hist[None] if hist.ndim == 2 else hist
            anchor, velocity = self.frame_motion(x, hist)
            offs = self.frame_offsets(anchor, velocity, list(range(1 - t, 1)))
            prepared = self._shift(prepared, offs.flatten(0, 1))
        e = self.encoder(prepared)

        def frame(a: Tensor, k: int) -> Tensor:
            return a.unflatten(0, (b, t))[:, k]

        s_skip0 = s_skip1 = s_bott = None
        for k in range(t):
            h0, s_skip0 = self.lstm_skip0(frame(e.skips[0], k), s_skip0)
            h1, s_skip1 = self.lstm_skip1(frame(e.skips[1], k), s_skip1)
            hb, s_bott = self.lstm_bottleneck(frame(e.features, k), s_bott)
        logits = self._decode(hb, (h0, h1), (frame(e.indices[0], t - 1), frame(e.indices[1], t - 1)))
        self._state = RolloutState((s_skip0, s_skip1, s_bott), logits, x[:, -1], batched, anchor, velocity, 1,
                                   prepared_last)
        return self._state

    def rollout(
        self,
        steps: int = 30,
        *,
        state: RolloutState | None = None,
        adapter: AdapterConfig | None = None,
        future_context: Tensor | None = None,
    ) -> Forecast:
        """Roll out ``steps`` frames from :meth:`precondition`'s state (or ``state``), feeding
        back each prediction as the next target channel (see :meth:`continue_rollout`).

        future_context: for ``adapter.context = "per-frame"``, the future frames' context
        channels, (S, 4, N, N) or (B, S, 4, N, N) with S >= steps − 1.
        """
        state = state if state is not None else self._state
        if state is None:
            raise BevappsError("rollout() needs a state: call precondition(frames) first")
        ctx = None
        if future_context is not None:
            ctx = torch.as_tensor(future_context, dtype=torch.float32, device=self.device)
            if ctx.ndim == 4:
                ctx = ctx[None]
            n = self.config.grid_size
            if ctx.ndim != 5 or ctx.shape[2:] != (len(CHANNELS) - 1, n, n):
                raise BevappsError(f"future_context must be (S, 4, {n}, {n}) or (B, S, 4, {n}, {n}), "
                                   f"got {tuple(future_context.shape)}")
        adapter = adapter or AdapterConfig()
        if adapter.context == "frozen":
            if steps < 1:
                raise BevappsError(f"roll-out steps must be >= 1, got {steps}")
            _, heat, new_state = self._frozen_rollout(state, steps, adapter)
        else:
            logits, new_state = self.continue_rollout(state, steps, adapter=adapter, future_context=ctx)
            heat = self.heatmap(logits)
        self._state = new_state
        offsets = self.output_offsets(state, steps)
        traj = self.positions(heat) + offsets
        if not state.batched:
            heat, traj, offsets = heat[0], traj[0], offsets[0]
        return Forecast(heat, traj, self.config.time_step_s, offsets, self.head_grid,
                        self.grid if self.pooled_head else None)

    @torch.inference_mode()
    def forecast(self, frames: Tensor, steps: int = 30, *, adapter: AdapterConfig | None = None,
                 future_context: Tensor | None = None, history_xz_m: Tensor | None = None) -> Forecast:
        """:meth:`precondition` then :meth:`rollout`, without gradients."""
        state = self.precondition(frames, history_xz_m)
        return self.rollout(steps, state=state, adapter=adapter, future_context=future_context)

    # -- inference ------------------------------------------------------------------------------------

    def fused(self) -> "ConvLSTMENet":
        """An eval-mode copy for inference with every batch norm that follows a convolution
        folded into it (the same function up to float rounding, about 18 fewer kernels per
        step of the default model); it cannot be trained or saved."""
        from torch.nn.utils.fusion import fuse_conv_bn_eval

        model = ConvLSTMENet(self.config).to(self.device)
        model.load_state_dict(self.state_dict())
        model.eval()
        for module in list(model.modules()):
            if not isinstance(module, nn.Sequential):
                continue
            layers, out, i = list(module), [], 0
            while i < len(layers):
                a, b = layers[i], layers[i + 1] if i + 1 < len(layers) else None
                if isinstance(a, (nn.Conv2d, nn.ConvTranspose2d)) and isinstance(b, nn.BatchNorm2d):
                    out.append(fuse_conv_bn_eval(a, b, transpose=isinstance(a, nn.ConvTranspose2d)))
                    i += 2
                else:
                    out.append(a)
                    i += 1
            for k in list(module._modules):
                del module._modules[k]
            for k, layer in enumerate(out):
                module.add_module(str(k), layer)
        for p in model.parameters():
            p.requires_grad_(False)
        model._is_fused = True
        return model

    # -- checkpoints ----------------------------------------------------------------------------------

    def checkpoint(self) -> dict[str, Any]:
        """The one-file checkpoint payload: format tag, config and CPU state dict."""
        if getattr(self, "_is_fused", False):
            raise BevappsError("a fused inference copy cannot be saved; save the model it was made from")
        return checkpoint_payload(CHECKPOINT_FORMAT, CHECKPOINT_VERSION, self.config.to_dict(), self)

    def save(self, path: str | PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Write config + state dict (+ ``extra`` plain data or tensors) to one file, atomically."""
        return save_torch_atomic(self.checkpoint(), path, extra)

    @classmethod
    def from_checkpoint(
        cls, payload: Mapping[str, Any], path: str | PathLike | None = None, *, grid: BevGrid | None = None
    ) -> "ConvLSTMENet":
        if payload.get("format") != CHECKPOINT_FORMAT:
            raise InputFormatError(f"not a ConvLSTM-ENet forecaster checkpoint (format tag {payload.get('format')!r}, "
                                   f"expected {CHECKPOINT_FORMAT!r})", path)
        if payload.get("format_version") != CHECKPOINT_VERSION:
            raise InputFormatError(f"unsupported checkpoint format_version {payload.get('format_version')!r} "
                                   f"(this code reads {CHECKPOINT_VERSION})", path)
        if not isinstance(payload.get("config"), Mapping) or not isinstance(payload.get("state_dict"), Mapping):
            raise InputFormatError("checkpoint lacks its 'config' or 'state_dict' entry", path)
        config = ForecastModelConfig.from_dict(payload["config"], path)
        if grid is not None and config.grid != grid:
            raise InputFormatError(f"checkpoint model runs on {config.grid}, the data on {grid}", path)
        model = cls(config)
        filtered, unused = check_state_dict(model, payload["state_dict"], path, what="forecaster checkpoint")
        if unused:
            raise InputFormatError(f"checkpoint has {len(unused)} key(s) this architecture lacks: "
                                   f"{', '.join(unused[:10])}{' …' if len(unused) > 10 else ''}", path)
        model.load_state_dict(filtered, strict=True)
        return model

    @classmethod
    def load(cls, path: str | PathLike, *, device: str | torch.device = "cpu",
             grid: BevGrid | None = None) -> "ConvLSTMENet":
        """Load a checkpoint written by :meth:`save`; eval mode. ``grid``: the data's grid, checked."""
        return cls.from_checkpoint(load_weights_file(path), path, grid=grid).to(device).eval()

    @classmethod
    def pretrained(cls, *, device: str | torch.device = "cpu", grid: BevGrid | None = None) -> "ConvLSTMENet":
        """The packaged default model (:data:`DEFAULT_WEIGHTS`, trained on KITTI 0000–0007)."""
        return cls.load(DEFAULT_WEIGHTS, device=device, grid=grid)


def convlstm_enet(**overrides: Any) -> ConvLSTMENet:
    """The default (small) forecaster; keyword arguments override :class:`ForecastModelConfig`."""
    return ConvLSTMENet(ForecastModelConfig(**overrides))
