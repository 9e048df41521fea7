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

Where the parts live: config :mod:`forecast.network.config`, one step :mod:`forecast.network.steps`, moving frame and read-outs
:mod:`forecast.network.moving_frame`, roll-out :mod:`forecast.network.rollout`, residual read-out
:mod:`forecast.network.offset_head`, checkpoints and the fused copy :mod:`forecast.network.checkpoint`.
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from bevcore.checkpoints import load_weights_file, save_torch_atomic
from bevcore.errors import BevappsError
from forecast.inputs.adapter import CHANNELS, AdapterConfig
from forecast.inputs.road_view import road_view_size
from forecast.network.checkpoint import (
    DEFAULT_WEIGHTS,
    fused_copy,
    model_checkpoint,
    model_from_checkpoint,
)
from forecast.network.config import ForecastModelConfig
from forecast.network.convlstm import ConvLSTMCell
from forecast.network.enet import ENetDecoder, ENetEncoder
from forecast.network.offset_head import OffsetHead
from forecast.network.rollout import (
    Forecast,
    RolloutState,
    continue_rollout,
    frozen_rollout,
    output_offsets,
    precondition_prepared,
)
from forecast.network.steps import channel_centres, heatmap, is_moving_frame, is_pooled_head, positions, prepare
from layout.grid import BevGrid

__all__ = ["ConvLSTMENet", "convlstm_enet"]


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
        self.register_buffer("frame_centre_xz_m", torch.tensor(mid, dtype=torch.float32), persistent=False)
        prior = None
        if c.frame == "cv" and c.prior_sigma_m > 0:
            centres = torch.as_tensor(grid.cell_centres_m(), dtype=torch.float32)  # (N, N, 2)
            prior = -((centres - self.frame_centre_xz_m) ** 2).sum(-1) / (2 * c.prior_sigma_m**2)
            # the network's correction starts at zero: the untrained model is constant velocity
            nn.init.zeros_(self.decoder.head.weight)
            nn.init.zeros_(self.decoder.head.bias)
        self.register_buffer("score_prior", prior, persistent=False)
        self.offset_head: OffsetHead | None = None
        self.register_buffer("cell_centres_xz_m", None, persistent=False)
        if c.offset_head:
            self.offset_head = OffsetHead(w2, w1, c.offset_head, c.offset_scale_m,
                                          road_dim=road_view_size() if c.offset_road_view else 0)
            self.register_buffer("cell_centres_xz_m", torch.as_tensor(grid.cell_centres_m(), dtype=torch.float32),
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
    def device(self) -> torch.device:
        """The device of the model's parameters."""
        return next(self.parameters()).device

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

    # -- the public API -------------------------------------------------------------------------------

    def precondition(self, frames: Tensor, history_xz_m: Tensor | None = None) -> RolloutState:
        """Run the observed frames (10 for 1 s at 10 Hz); returns and keeps the state for :meth:`rollout`.

        Args:
            frames: (T, 5, N, N) or (B, T, 5, N, N) float observed frames on the input grid, finite.
            history_xz_m: (T, 2) or (B, T, 2) float the target's observed centres in the frames'
                camera frame, metres (``frame = "cv"``: the constant-velocity frame is taken from
                them; default: from the target channel's centroids).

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
        elif is_moving_frame(self):  # the frame's motion from the target channel's centroids
            hist = channel_centres(self, x[:, :, 0])
        prepared = prepare(self, x.flatten(0, 1)).unflatten(0, (b, t))
        self._state = precondition_prepared(self, prepared, hist, last_observed=x[:, -1], batched=batched)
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

        Each prediction is fed back as the next target channel
        (:func:`forecast.network.rollout.continue_rollout`).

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
            logits, new_state = continue_rollout(self, state, steps, adapter=adapter, future_context=ctx)
            heat = heatmap(logits)
        self._state = new_state
        offsets = output_offsets(self, state, steps)
        traj = positions(self, heat) + offsets
        if not state.batched:
            heat, traj, offsets = heat[0], traj[0], offsets[0]
        return Forecast(heat, traj, self.config.time_step_s, offsets, self.head_grid,
                        self.grid if is_pooled_head(self) else None)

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
