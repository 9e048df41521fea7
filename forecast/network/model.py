"""ConvLSTM-ENet forecaster: pre-condition on 1 s of adapter frames, roll out 3 s.

An ENet encoder (:mod:`forecast.network.enet`), ConvLSTMs on the bottleneck and on the ``N/2`` and
``N/4`` skip connections, and ENet's max-unpooling decoder; one step maps the adapter's
channels of frame ``t`` ``(B, C, N, N)`` to scores of the target's position at ``t + 1``
``(B, N, N)``, and the roll-out feeds its own heatmaps back. The network, the moving frame,
the read-outs and the residual head are described in docs/forecasting.md ("The model").

Usage::

    model = ConvLSTMENet.pretrained()   # forecast/weights/convlstm_enet_default.pt
    model.precondition(frames)          # frames: (10, C, N, N) or (B, 10, C, N, N)
    out = model.rollout(steps=30)       # out.heatmaps (T, N, N) / (B, T, N, N)
    out.trajectory_xz_m                 # (T, 2) / (B, T, 2), metres, camera frame

Where the parts live: config :mod:`forecast.network.config`, moving frame and read-outs
:mod:`forecast.network.moving_frame`, roll-out :mod:`forecast.network.rollout`, residual read-out
:mod:`forecast.network.offset_head`, checkpoints and the fused copy :mod:`forecast.network.checkpoint`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from forecast.network.convlstm import ConvLSTMCell, LSTMState
from forecast.network.enet import ENetDecoder, ENetEncoder
from forecast.inputs.adapter import CHANNELS, CONTEXT_MODES, AdapterConfig, gaussian_heatmaps
from forecast.network.config import FRAMES, POSITION_ESTIMATORS, TINY, TINY_BELOW, ForecastModelConfig
from forecast.network.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    DEFAULT_WEIGHTS,
    fused_copy,
    model_checkpoint,
    model_from_checkpoint,
)
from forecast.network.moving_frame import (
    fit_frame_motion,
    frame_offsets,
    heatmap_positions,
    least_squares_line_torch,
    shift_maps,
)
from bevcore.checkpoints import load_weights_file, save_torch_atomic
from bevcore.errors import BevappsError
from forecast.network.offset_head import ROAD_VIEW_SCALE, HeadInput, OffsetHead, gaussian_log_prior, kinematic_features
from forecast.inputs.road_view import road_view, road_view_size
from forecast.network.rollout import Forecast, RolloutState, continue_rollout, frozen_rollout
from layout.grid import BevGrid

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
    "least_squares_line_torch",
    "shift_maps",
]


class ConvLSTMENet(nn.Module):
    """ENet encoder → ConvLSTM (bottleneck and both skips) → ENet decoder; see the module doc."""

    is_fused: bool = False  # a :meth:`fused` inference copy (cannot be trained or saved)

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
        self.offset_head: OffsetHead | None = None
        if c.offset_head:
            self.offset_head = OffsetHead(w2, w1, c.offset_head, c.offset_scale_m,
                                          road_dim=road_view_size() if c.offset_road_view else 0)
            self.register_buffer("_centres", torch.as_tensor(grid.cell_centres_m(), dtype=torch.float32),
                                 persistent=False)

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
        """One step on frame t: scores of the target's position at t + 1 and the new LSTM states.

        With ``frame = "cv"`` the input (on the input grid) is translated onto frame t (offset
        ``offset_xz_m``, see :meth:`frame_offsets`); the scores are then on frame t + 1's.
        (N = ``grid_size``; scores and heatmaps are on :attr:`head_grid`, N × N, or
        (N/p)² with ``head = "pooled"``, p = ``input_pool``.)

        Args:
            x: (B, C, N, N) float input channels of frame t (INFER's order), on the input grid.
            lstm: the three ConvLSTM states ``(skip0, skip1, bottleneck)``, each ``(h, c)``, of the
                previous step, or ``None`` (zeros: a new sequence).
            offset_xz_m: (B, 2) float offset of frame t, metres; required for ``frame = "cv"``,
                unused otherwise.

        Returns:
            ``(scores, lstm)``: raw scores (B, N, N) and the new states.

        Raises:
            BevappsError: ``frame = "cv"`` without ``offset_xz_m``, or the encoder's shape errors.
        """
        if not self.moving_frame:
            return self.core_step(self.prepare(x), lstm)
        if offset_xz_m is None:
            raise BevappsError("a model with frame = 'cv' needs each step's frame offset (offset_xz_m)")
        return self.core_step(self.shift(self.prepare(x), offset_xz_m), lstm)

    def step_on_frame(
        self, target: Tensor, context: Tensor, offset_xz_m: Tensor,
        lstm: tuple[LSTMState, LSTMState, LSTMState] | None = None,
        head_input: HeadInput | None = None, frame_index: int = 0,
    ) -> tuple[Tensor, tuple[LSTMState, LSTMState, LSTMState]]:
        """One roll-out step of a ``frame = "cv"`` model, the target channel already on frame t.
        (N = ``grid_size``; scores and heatmaps are on :attr:`head_grid`, N × N, or
        (N/p)² with ``head = "pooled"``, p = ``input_pool``.)

        Args:
            target: (B, 1, N, N) (or, for a pooled head, (B, 1, N/p, N/p)) float fed-back heatmap
                (or teacher map), already on frame t.
            context: (B, 4, N, N) float context channels on the input grid; translated onto frame t.
            offset_xz_m: (B, 2) float offset of frame t, metres.
            lstm: the three ConvLSTM states ``(skip0, skip1, bottleneck)``, each ``(h, c)``, of the
                previous step, or ``None`` (zeros: a new sequence).
            head_input: what the offset head reads besides the states (``None``: the prior stays at
                the frame centre).
            frame_index: frames after the last observed one of the frame the scores are for.

        Returns:
            ``(scores, lstm)``: raw scores (B, N, N) on frame t + 1 and the new states.
        """
        if self.pooled_head:  # the fed-back map is on the pooled grid already
            tgt = torch.threshold(target, TINY_BELOW, 0.0) if target.shape[-1] != self.config.grid_size \
                else self.prepare(target)
        else:
            tgt = self.prepare(target)
        x = torch.cat([tgt, self.shift(self.prepare(context), offset_xz_m)], dim=1)
        return self.core_step(x, lstm, head_input, frame_index)

    # -- the constant-velocity frame ----------------------------------------------------------------

    def shift(self, prepared: Tensor, offset_xz_m: Tensor) -> Tensor:
        """Translate prepared maps onto a moving frame (:func:`forecast.network.moving_frame.shift_maps`).

        Args:
            prepared: (B, C, n, n) float maps on the input grid's square (any resolution).
            offset_xz_m: (B, 2) float offsets of the frames, metres.

        Returns:
            (B, C, n, n) float maps whose cell at point ``q`` holds the input at ``q + offset``
            (zeros beyond the grid).
        """
        return shift_maps(prepared, offset_xz_m, self.config.grid_range_m)

    def channel_centres(self, maps: Tensor) -> Tensor:
        """Centroids of non-negative maps (the target channel), on the input grid.

        Args:
            maps: (..., N, N) float maps (negative values are clamped to 0).

        Returns:
            (..., 2) float soft-argmax positions ``(x, z)``, metres.
        """
        return heatmap_positions(maps.clamp_min(0), self.grid, "soft-argmax")

    def frame_motion(self, frames: Tensor, history_xz_m: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The moving frame's anchor and motion from the observed frames.

        From the target's observed centres ``history_xz_m`` when given (the tracker's, in the
        frames' camera frame), else from the target channel's centroids (biased where a heatmap
        is cut by the grid's edge); :func:`forecast.network.moving_frame.fit_frame_motion`. Zero velocity
        with one frame.

        Args:
            frames: (B, T, C, N, N) float observed frames (only channel 0 is read, and only
                without ``history_xz_m``).
            history_xz_m: (B, T, 2) float finite observed centres, metres, or ``None``.

        Returns:
            ``(anchor_xz_m (B, 2) metres, velocity_xz_m)``: velocity (B, 2) metres per frame, or
            (B, 3) with the yaw rate (rad per frame) for ``frame_velocity = "ctrv"``.

        Raises:
            BevappsError: ``history_xz_m`` not finite or not of shape (B, T, 2).
        """
        if history_xz_m is not None:
            pos = torch.as_tensor(history_xz_m, device=frames.device).to(frames.dtype)
            if pos.shape != (*frames.shape[:2], 2) or not bool(torch.isfinite(pos).all()):
                raise BevappsError(f"history_xz_m must be finite with shape {(*frames.shape[:2], 2)} for these "
                                   f"frames, got {tuple(pos.shape)}")
        else:
            pos = self.channel_centres(frames[:, :, 0])
        return fit_frame_motion(pos, self.config)

    def frame_offsets(self, anchor_xz_m: Tensor, velocity_xz_m: Tensor, index: Tensor | list[int]) -> Tensor:
        """Offsets of the frames ``index`` frames after the last observed one.

        :func:`forecast.network.moving_frame.frame_offsets`; the frame centre is the centre of cell
        (N/2, N/2) of the head grid.

        Args:
            anchor_xz_m: (B, 2) float anchor, metres (:meth:`frame_motion`).
            velocity_xz_m: (B, 2) float velocity, metres per frame, or (B, 3) with the yaw rate.
            index: (K,) int frame indices (negative: observed frames, 0: the last observed one).

        Returns:
            (B, K, 2) float offsets, metres: a point ``q`` of frame k is ``q + offset`` on the grid.
        """
        return frame_offsets(anchor_xz_m, velocity_xz_m, index, self._grid_centre)

    def output_offsets(self, state: RolloutState, steps: int) -> Tensor:
        """Offsets of the maps :meth:`continue_rollout` returns from ``state``.

        Args:
            state: the roll-out state (its anchor, velocity and ``frame_index``).
            steps: number of maps.

        Returns:
            (B, steps, 2) float offsets, metres (zeros for ``frame = "grid"``).
        """
        b = state.logits.shape[0]
        if not self.moving_frame or state.anchor_xz_m is None or state.velocity_xz_m is None:
            return state.logits.new_zeros(b, steps, 2)
        return self.frame_offsets(state.anchor_xz_m, state.velocity_xz_m,
                                  list(range(state.frame_index, state.frame_index + steps)))

    def target_heatmaps(self, xz_m: Tensor, offsets_xz_m: Tensor, sigma_m: float) -> tuple[Tensor, Tensor]:
        """The adapter's Gaussian maps of points on their frames, on the head grid.

        :func:`~forecast.inputs.adapter.gaussian_heatmaps` (peak 1) of ``xz_m − offsets_xz_m``:
        training targets and teacher-forcing inputs on the frames the network predicts on.

        Args:
            xz_m: (..., 2) float points ``(x, z)``, metres, finite.
            offsets_xz_m: (..., 2) float offsets of their frames, metres.
            sigma_m: the Gaussian's standard deviation, metres.

        Returns:
            ``(maps, on_frame)``: (..., n, n) float32 maps and (...) bool (the point falls on its
            frame), on ``offsets_xz_m``'s device.

        Raises:
            BevappsError: non-finite points (:func:`gaussian_heatmaps`).
        """
        q = (xz_m - offsets_xz_m).detach().cpu().numpy()
        grid = self.head_grid
        maps = torch.from_numpy(gaussian_heatmaps(q, grid, sigma_m)).to(offsets_xz_m.device)
        return maps, torch.from_numpy(grid.contains(q)).to(offsets_xz_m.device)

    def prepare(self, x: Tensor, nonnegative: bool = False) -> Tensor:
        """Inputs → what the encoder reads: subnormals zeroed, ``input_pool``-pooled.

        :meth:`precondition_prepared` takes such frames; a training cache stores them.
        Element- and plane-wise, so channels (or frames) may be prepared separately or together
        with the same result; the roll-out prepares the frozen context channels only once.

        Args:
            x: (B, C, N, N) float inputs.
            nonnegative: the caller knows ``x >= 0`` (the fed-back heatmap), so ``|x| = x``.

        Returns:
            (B, C, N/p, N/p) float, p = ``input_pool``.
        """
        # Gaussian tails and fed-back softmax maps hold float32 subnormals, which make CPU
        # convolutions many times slower; they carry no information, so they become zeros.
        pool = self.config.input_pool
        if pool > 2:  # pool first (pool² fewer values to clean); the pooled map is cleaned the same way
            x = F.avg_pool2d(x, pool)
            return torch.threshold(x, TINY_BELOW, 0.0) if nonnegative else x.masked_fill(x.abs() < TINY, 0.0)
        if nonnegative:  # x >= 0 and finite: keep x >= TINY, zero below, in one fused pass
            x = torch.threshold(x, TINY_BELOW, 0.0)
        else:
            x = x.masked_fill(x.abs() < TINY, 0.0)
        if pool == 2:
            # F.avg_pool2d(x, 2), summed in its order ((x00 + x01) + x10) + x11, then / 4:
            # the same numbers, about 3x faster on CPU for these small maps
            return (x[..., ::2, ::2] + x[..., ::2, 1::2] + x[..., 1::2, ::2] + x[..., 1::2, 1::2]) / 4
        return x

    def core_step(
        self, x: Tensor, lstm: tuple[LSTMState, LSTMState, LSTMState] | None = None,
        head_input: HeadInput | None = None, frame_index: int = 0,
    ) -> tuple[Tensor, tuple[LSTMState, LSTMState, LSTMState]]:
        """Prepared inputs → scores and new LSTM states (encoder, the three ConvLSTMs, decoder).
        (N = ``grid_size``; scores and heatmaps are on :attr:`head_grid`, N × N, or
        (N/p)² with ``head = "pooled"``, p = ``input_pool``.)

        Args:
            x: (B, C, N/p, N/p) float prepared inputs (:meth:`prepare`), already on the step's frame.
            lstm: the three ConvLSTM states ``(skip0, skip1, bottleneck)``, each ``(h, c)``, of the
                previous step, or ``None`` (zeros: a new sequence).
            head_input: what the offset head reads besides the states (``None``: the prior stays at
                the frame centre).
            frame_index: frames after the last observed one of the frame the scores are for (the
                offset head's input).

        Returns:
            ``(scores, lstm)``: raw scores (B, N, N) and the new states.
        """
        s_skip0, s_skip1, s_bott = lstm if lstm is not None else (None, None, None)
        e = self.encoder(x)
        h0, s_skip0 = self.lstm_skip0(e.skips[0], s_skip0)
        h1, s_skip1 = self.lstm_skip1(e.skips[1], s_skip1)
        hb, s_bott = self.lstm_bottleneck(e.features, s_bott)
        return self._decode(hb, (h0, h1), e.indices, head_input, frame_index), (s_skip0, s_skip1, s_bott)

    def _decode(self, hb: Tensor, skips: tuple[Tensor, Tensor], indices: tuple[Tensor, Tensor],
                head_input: HeadInput | None = None, frame_index: int = 0) -> Tensor:
        logits = self.decoder(hb, skips, indices)
        pool = self.config.input_pool
        if pool > 1 and not self.pooled_head:
            logits = F.interpolate(logits, scale_factor=pool, mode="bilinear", align_corners=False)
        if self.offset_head is not None:  # the prior moved by the learned deviation from the frame centre
            mean = self._grid_centre.expand(hb.shape[0], 2)
            if head_input is not None:
                mean = mean + self.offset_head(hb, skips[1], head_input, frame_index, self.config.frame_rate_hz)
            return logits[:, 0] + gaussian_log_prior(self._centres, mean, self.config.prior_sigma_m)
        if self._prior is not None:
            return logits[:, 0] + self._prior
        return logits[:, 0]

    def heatmap(self, logits: Tensor) -> Tensor:
        """Scores → spatial-softmax probabilities (each map sums to 1).

        Args:
            logits: (..., n, n) float raw scores.

        Returns:
            (..., n, n) float probabilities.
        """
        return torch.softmax(logits.flatten(-2), dim=-1).view_as(logits)

    def positions(self, heatmaps: Tensor) -> Tensor:
        """Heatmaps → positions, by ``config.position`` (:func:`~forecast.network.moving_frame.heatmap_positions`).

        Args:
            heatmaps: (..., n, n) float probabilities on :attr:`head_grid`.

        Returns:
            (..., 2) float positions ``(x, z)`` on the maps' frames, metres.
        """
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
        """Teacher-forced run over given frames (step t predicts t + 1).

        With ``frame = "cv"`` each step's scores are on frame t + 1 of the frames
        :meth:`frame_motion` of ``frames`` defines, the last observed frame being index 0.

        Args:
            frames: (B, T, C, N, N) float input frames.
            lstm: the three ConvLSTM states to continue from, or ``None`` (zeros).
            history_xz_m: (B, T, 2) float observed centres, metres, for the moving frame; ``None``
                = from the target channel.

        Returns:
            ``(scores (B, T, N, N), lstm)``: raw scores of every step and the final states.
        """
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
        self, state: RolloutState, steps: int, *, adapter: AdapterConfig | None = None,
        future_context: Tensor | None = None, teacher_heatmaps: Tensor | None = None,
        teacher_mask: Tensor | None = None, detach_feedback: bool = False,
    ) -> tuple[Tensor, RolloutState]:
        """Scores of the next ``steps`` frames and the state after them.

        :func:`forecast.network.rollout.continue_rollout` of this model; see there for the arguments'
        meaning.

        Args:
            state: the state to continue (:meth:`precondition`).
            steps: number of frames (≥ 1).
            adapter: roll-out input settings; ``None`` = :class:`AdapterConfig` defaults.
            future_context: (B, S, 4, N, N) float context of the future frames (S ≥ steps − 1),
                for ``context = "per-frame"``.
            teacher_heatmaps: (B, S, N, N) float true future heatmaps (training).
            teacher_mask: (B, S) bool where the teacher map replaces the fed-back one (training).
            detach_feedback: stop gradients through the fed-back heatmaps.

        Returns:
            ``(scores (B, steps, N, N), state)``.

        Raises:
            BevappsError: see :func:`forecast.network.rollout.continue_rollout`.
        """
        return continue_rollout(self, state, steps, adapter=adapter, future_context=future_context,
                                teacher_heatmaps=teacher_heatmaps, teacher_mask=teacher_mask,
                                detach_feedback=detach_feedback)

    # -- the public API -------------------------------------------------------------------------------

    def precondition(self, frames: Tensor, history_xz_m: Tensor | None = None) -> RolloutState:
        """Run the observed frames (10 for 1 s at 10 Hz); returns and keeps the state for :meth:`rollout`.

        Args:
            frames: (T, 5, N, N) or (B, T, 5, N, N) float observed frames on the input grid, finite.
            history_xz_m: (T, 2) or (B, T, 2) float the target's observed centres in the frames'
                camera frame, metres (``frame = "cv"``: the constant-velocity frame is taken from
                them; default: from the target channel, see :meth:`frame_motion`).

        Returns:
            The :class:`RolloutState` after the last observed frame.

        Raises:
            BevappsError: frames of another shape, not floating point or not finite, or
                ``history_xz_m`` not finite (B, T, 2).
        """
        x, batched = self._frames(frames, "frames")
        b, t = x.shape[:2]
        hist = None
        if history_xz_m is not None:
            hist = torch.as_tensor(history_xz_m, device=x.device)
            hist = hist[None] if hist.ndim == 2 else hist
        elif self.moving_frame:  # the frame's motion from the target channel's centroids
            hist = self.channel_centres(x[:, :, 0])
        prepared = self.prepare(x.flatten(0, 1)).unflatten(0, (b, t))
        self._state = self.precondition_prepared(prepared, hist, last_observed=x[:, -1], batched=batched)
        return self._state

    def precondition_prepared(self, prepared: Tensor, history_xz_m: Tensor | None, *,
                              last_observed: Tensor | None = None, batched: bool = True) -> RolloutState:
        """:meth:`precondition` on frames already prepared as the encoder reads them.

        Args:
            prepared: (B, T, 5, n, n) observed frames through :meth:`prepare` (pooled by
                ``input_pool``, subnormals zeroed): what a training cache stores
                (:mod:`forecast.train.cached`), so that no window is rendered twice.
            history_xz_m: (B, T, 2) the target's observed centres, metres (needed for
                ``frame = "cv"``).
            last_observed: (B, 5, N, N) the last observed frame on the input grid, kept in the
                state for a ``"per-frame"`` roll-out; without it (a cache) only the frozen
                roll-out (:meth:`rollout`, :meth:`continue_rollout` without teacher forcing)
                can continue the state.
            batched: what :meth:`rollout` returns (with or without the batch dimension).

        Returns:
            The state after the last observed frame (also kept for :meth:`rollout`).

        Raises:
            BevappsError: ``frame = "cv"`` without ``history_xz_m``, or a shape mismatch.
        """
        b, t = prepared.shape[:2]
        # The encoder does not depend on the recurrent state: all frames go through it in one
        # batch; the ConvLSTMs then run frame by frame, and only the last frame is decoded
        # (the earlier frames' predictions are not part of the state).
        prepared_last = prepared[:, -1]
        prepared = prepared.flatten(0, 1)
        anchor = velocity = head_input = None
        if self.moving_frame:  # frame k of the observed frames sits at index k − (t − 1)
            if history_xz_m is None:
                raise BevappsError("a model with frame = 'cv' needs the observed centres (history_xz_m)")
            anchor, velocity = self.frame_motion(prepared.unflatten(0, (b, t)), history_xz_m)
            if self.offset_head is not None:
                head_input = kinematic_features(torch.as_tensor(history_xz_m).to(anchor), velocity,
                                                self.config.frame_rate_hz, anchor,
                                                (10 * prepared_last[:, 1:].float().mean((-2, -1))).clamp(max=1.0))
                if self.config.offset_road_view:  # the layout ahead of the target, in its heading frame
                    view = road_view(prepared_last[:, 1:].float(), anchor.float(), head_input.heading_rad,
                                     self.config.grid_range_m)
                    head_input = dataclasses.replace(head_input, road=ROAD_VIEW_SCALE * view.flatten(1))
                head_input = self.offset_head.prepare(head_input, self.config.frame_rate_hz)
            offs = self.frame_offsets(anchor, velocity, list(range(1 - t, 1)))
            prepared = self.shift(prepared, offs.flatten(0, 1))
        e = self.encoder(prepared)

        def frame(a: Tensor, k: int) -> Tensor:
            return a.unflatten(0, (b, t))[:, k]

        s_skip0 = s_skip1 = s_bott = None
        for k in range(t):
            h0, s_skip0 = self.lstm_skip0(frame(e.skips[0], k), s_skip0)
            h1, s_skip1 = self.lstm_skip1(frame(e.skips[1], k), s_skip1)
            hb, s_bott = self.lstm_bottleneck(frame(e.features, k), s_bott)
        logits = self._decode(hb, (h0, h1), (frame(e.indices[0], t - 1), frame(e.indices[1], t - 1)),
                              head_input, 1)
        last = last_observed if last_observed is not None else prepared_last
        self._state = RolloutState((s_skip0, s_skip1, s_bott), logits, last, batched, anchor, velocity, 1,
                                   prepared_last, head_input)
        return self._state

    def rollout(
        self,
        steps: int = 30,
        *,
        state: RolloutState | None = None,
        adapter: AdapterConfig | None = None,
        future_context: Tensor | None = None,
    ) -> Forecast:
        """Roll out ``steps`` frames from :meth:`precondition`'s state (or ``state``).

        Each prediction is fed back as the next target channel (see :meth:`continue_rollout`).

        Args:
            steps: number of future frames (≥ 1).
            state: the state to continue; ``None`` = the one the last :meth:`precondition` kept.
            adapter: roll-out input settings; ``None`` = :class:`AdapterConfig` defaults (frozen
                context).
            future_context: for ``adapter.context = "per-frame"``, the future frames' context
                channels, (S, 4, N, N) or (B, S, 4, N, N) with S >= steps − 1.

        Returns:
            The :class:`Forecast`: heatmaps (T, n, n) / (B, T, n, n), trajectory (T, 2) /
            (B, T, 2) metres on the input grid's frame, offsets (T, 2) / (B, T, 2) metres (without
            the batch dimension when the frames had none).

        Raises:
            BevappsError: no state, ``future_context`` of another shape, ``steps < 1``, or
                non-finite scores.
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
            _, heat, new_state = frozen_rollout(self, state, steps, adapter)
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
        """:meth:`precondition` then :meth:`rollout`, without gradients (inference mode).

        Args:
            frames: (T, 5, N, N) or (B, T, 5, N, N) float observed frames.
            steps: number of future frames.
            adapter: roll-out input settings; ``None`` = defaults.
            future_context: (S, 4, N, N) or (B, S, 4, N, N) future context, for ``"per-frame"``.
            history_xz_m: (T, 2) or (B, T, 2) float observed centres, metres.

        Returns:
            The :class:`Forecast` (see :meth:`rollout`).

        Raises:
            BevappsError: see :meth:`precondition` and :meth:`rollout`.
        """
        state = self.precondition(frames, history_xz_m)
        return self.rollout(steps, state=state, adapter=adapter, future_context=future_context)

    # -- inference and checkpoints -------------------------------------------------------------------

    def fused(self) -> "ConvLSTMENet":
        """:func:`forecast.network.checkpoint.fused_copy`: an eval-mode copy with batch norms folded."""
        return fused_copy(self)

    def checkpoint(self) -> dict[str, Any]:
        """The one-file checkpoint payload (:func:`forecast.network.checkpoint.model_checkpoint`)."""
        return model_checkpoint(self)

    def save(self, path: str | PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Write config + state dict (+ ``extra``) to one file, atomically.

        Args:
            path: the output file.
            extra: more entries (plain data or tensors) stored in the checkpoint.

        Returns:
            ``path`` as a :class:`~pathlib.Path`.

        Raises:
            BevappsError: a fused inference copy, or a path that cannot be written (a folder, a
                link, a special file).
        """
        return save_torch_atomic(self.checkpoint(), path, extra)

    @classmethod
    def from_checkpoint(
        cls, payload: Mapping[str, Any], path: str | PathLike | None = None, *, grid: BevGrid | None = None
    ) -> "ConvLSTMENet":
        """:func:`forecast.network.checkpoint.model_from_checkpoint` for this class.

        Args:
            payload: the checkpoint dict (:meth:`checkpoint`).
            path: the file it came from, for error messages.
            grid: the data's grid; the checkpoint's must equal it.

        Returns:
            The model (training mode, on the CPU).

        Raises:
            InputFormatError: see :func:`forecast.network.checkpoint.model_from_checkpoint`.
        """
        return model_from_checkpoint(cls, payload, path, grid=grid)

    @classmethod
    def load(cls, path: str | PathLike, *, device: str | torch.device = "cpu",
             grid: BevGrid | None = None) -> "ConvLSTMENet":
        """Load a checkpoint written by :meth:`save` (``weights_only=True``); eval mode.

        Args:
            path: the checkpoint file.
            device: where to put the model.
            grid: the data's grid; the checkpoint's must equal it.

        Returns:
            The model, in eval mode on ``device``.

        Raises:
            InputFormatError: naming the file, if it is missing, unreadable, not a forecaster
                checkpoint, on another grid, or has missing / extra / mis-shaped keys.
        """
        return cls.from_checkpoint(load_weights_file(path), path, grid=grid).to(device).eval()

    @classmethod
    def pretrained(cls, *, device: str | torch.device = "cpu", grid: BevGrid | None = None) -> "ConvLSTMENet":
        """The packaged default model (:data:`DEFAULT_WEIGHTS`).

        Its model card: forecast/weights/MODEL_CARD.md.

        Args:
            device: where to put the model.
            grid: the data's grid; the packaged model's must equal it.

        Returns:
            The model, in eval mode on ``device``.

        Raises:
            InputFormatError: see :meth:`load`.
        """
        return cls.load(DEFAULT_WEIGHTS, device=device, grid=grid)


def convlstm_enet(**overrides: Any) -> ConvLSTMENet:
    """The default (small) forecaster; keyword arguments override :class:`ForecastModelConfig`."""
    return ConvLSTMENet(ForecastModelConfig(**overrides))
