"""One step of the ConvLSTM-ENet forecaster, and the frames and read-outs around it.

The functions take the model (a :class:`StepModel`: what
:class:`~forecast.network.model.ConvLSTMENet` is) as their first argument. The roll-out
(:mod:`forecast.network.rollout`) and training (:mod:`forecast.train`) build on them; a user
calls the model's methods (``precondition``, ``rollout``, ``forecast``) instead.

(N = ``grid_size``; scores and heatmaps are on ``config.head_grid``, N × N, or (N/p)² with
``head = "pooled"``, p = ``input_pool``.)
"""

from __future__ import annotations

from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from bevcore.errors import BevappsError
from forecast.inputs.adapter import gaussian_heatmaps
from forecast.network.config import TINY, TINY_BELOW, ForecastModelConfig
from forecast.network.convlstm import LSTMState
from forecast.network.moving_frame import fit_frame_motion, frame_offsets, heatmap_positions, shift_maps
from forecast.network.offset_head import HeadInput, OffsetHead, gaussian_log_prior

__all__ = [
    "LSTMStates",
    "StepModel",
    "channel_centres",
    "core_step",
    "decode",
    "frame_motion",
    "heatmap",
    "is_moving_frame",
    "is_pooled_head",
    "observe",
    "offsets_of_frames",
    "positions",
    "prepare",
    "shift",
    "step",
    "step_on_frame",
    "target_heatmaps",
]

#: The three ConvLSTM states ``(skip0, skip1, bottleneck)``, each ``(h, c)``.
LSTMStates = tuple[LSTMState, LSTMState, LSTMState]


class StepModel(Protocol):
    """What these functions read of the model: its config, layers and fixed buffers."""

    config: ForecastModelConfig
    encoder: nn.Module
    lstm_skip0: nn.Module
    lstm_skip1: nn.Module
    lstm_bottleneck: nn.Module
    decoder: nn.Module
    offset_head: OffsetHead | None
    #: (2,) the head grid's centre cell, metres: where a moving frame puts the extrapolation
    frame_centre_xz_m: Tensor
    #: (N, N, 2) the head grid's cell centres, metres (a model with an offset head), else None
    cell_centres_xz_m: Tensor | None
    #: (N, N) the fixed log-prior added to the scores (``frame = "cv"`` without a head), else None
    score_prior: Tensor | None


def is_moving_frame(model: StepModel) -> bool:
    """Whether the network runs on the constant-velocity frame (``config.frame = "cv"``).

    Args:
        model: the forecaster.

    Returns:
        True for ``frame = "cv"``.
    """
    return model.config.frame == "cv"


def is_pooled_head(model: StepModel) -> bool:
    """Whether the scores are on the pooled grid (``config.head = "pooled"``).

    Args:
        model: the forecaster.

    Returns:
        True for ``head = "pooled"``.
    """
    return model.config.head == "pooled"


def prepare(model: StepModel, x: Tensor, nonnegative: bool = False) -> Tensor:
    """Inputs → what the encoder reads: subnormals zeroed, ``input_pool``-pooled.

    :func:`forecast.network.rollout.precondition_prepared` takes such frames; a training cache
    stores them. Element- and plane-wise, so channels (or frames) may be prepared separately or
    together with the same result; the roll-out prepares the frozen context channels only once.

    Args:
        model: the forecaster.
        x: (B, C, N, N) float inputs.
        nonnegative: the caller knows ``x >= 0`` (the fed-back heatmap), so ``|x| = x``.

    Returns:
        (B, C, N/p, N/p) float, p = ``input_pool``.
    """
    # Gaussian tails and fed-back softmax maps hold float32 subnormals, which make CPU
    # convolutions many times slower; they carry no information, so they become zeros.
    pool = model.config.input_pool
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


def shift(model: StepModel, prepared: Tensor, offset_xz_m: Tensor) -> Tensor:
    """Translate prepared maps onto a moving frame (:func:`forecast.network.moving_frame.shift_maps`).

    Args:
        model: the forecaster.
        prepared: (B, C, n, n) float maps on the input grid's square (any resolution).
        offset_xz_m: (B, 2) float offsets of the frames, metres.

    Returns:
        (B, C, n, n) float maps whose cell at point ``q`` holds the input at ``q + offset``
        (zeros beyond the grid).
    """
    return shift_maps(prepared, offset_xz_m, model.config.grid_range_m)


def channel_centres(model: StepModel, maps: Tensor) -> Tensor:
    """Centroids of non-negative maps (the target channel), on the input grid.

    Args:
        model: the forecaster.
        maps: (..., N, N) float maps (negative values are clamped to 0).

    Returns:
        (..., 2) float soft-argmax positions ``(x, z)``, metres.
    """
    return heatmap_positions(maps.clamp_min(0), model.config.grid, "soft-argmax")


def frame_motion(model: StepModel, frames: Tensor, history_xz_m: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The moving frame's anchor and motion from the observed frames.

    From the target's observed centres ``history_xz_m`` when given (the tracker's, in the
    frames' camera frame), else from the target channel's centroids (biased where a heatmap
    is cut by the grid's edge); :func:`forecast.network.moving_frame.fit_frame_motion`. Zero
    velocity with one frame.

    Args:
        model: the forecaster.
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
        pos = channel_centres(model, frames[:, :, 0])
    return fit_frame_motion(pos, model.config)


def offsets_of_frames(model: StepModel, anchor_xz_m: Tensor, velocity_xz_m: Tensor,
                      index: Tensor | list[int]) -> Tensor:
    """Offsets of the frames ``index`` frames after the last observed one.

    :func:`forecast.network.moving_frame.frame_offsets`; the frame centre is the centre of cell
    (N/2, N/2) of the head grid.

    Args:
        model: the forecaster.
        anchor_xz_m: (B, 2) float anchor, metres (:func:`frame_motion`).
        velocity_xz_m: (B, 2) float velocity, metres per frame, or (B, 3) with the yaw rate.
        index: (K,) int frame indices (negative: observed frames, 0: the last observed one).

    Returns:
        (B, K, 2) float offsets, metres: a point ``q`` of frame k is ``q + offset`` on the grid.
    """
    return frame_offsets(anchor_xz_m, velocity_xz_m, index, model.frame_centre_xz_m)


def target_heatmaps(model: StepModel, xz_m: Tensor, offsets_xz_m: Tensor, sigma_m: float) -> tuple[Tensor, Tensor]:
    """The adapter's Gaussian maps of points on their frames, on the head grid.

    :func:`~forecast.inputs.adapter.gaussian_heatmaps` (peak 1) of ``xz_m − offsets_xz_m``:
    training targets and teacher-forcing inputs on the frames the network predicts on.

    Args:
        model: the forecaster.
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
    grid = model.config.head_grid
    maps = torch.from_numpy(gaussian_heatmaps(q, grid, sigma_m)).to(offsets_xz_m.device)
    return maps, torch.from_numpy(grid.contains(q)).to(offsets_xz_m.device)


def core_step(model: StepModel, x: Tensor, lstm: LSTMStates | None = None, head_input: HeadInput | None = None,
              frame_index: int = 0) -> tuple[Tensor, LSTMStates]:
    """Prepared inputs → scores and new LSTM states (encoder, the three ConvLSTMs, decoder).

    Args:
        model: the forecaster.
        x: (B, C, N/p, N/p) float prepared inputs (:func:`prepare`), already on the step's frame.
        lstm: the ConvLSTM states of the previous step, or ``None`` (zeros: a new sequence).
        head_input: what the offset head reads besides the states (``None``: the prior stays at
            the frame centre).
        frame_index: frames after the last observed one of the frame the scores are for (the
            offset head's input).

    Returns:
        ``(scores, lstm)``: raw scores (B, N, N) and the new states.
    """
    s_skip0, s_skip1, s_bott = lstm if lstm is not None else (None, None, None)
    e = model.encoder(x)
    h0, s_skip0 = model.lstm_skip0(e.skips[0], s_skip0)
    h1, s_skip1 = model.lstm_skip1(e.skips[1], s_skip1)
    hb, s_bott = model.lstm_bottleneck(e.features, s_bott)
    return decode(model, hb, (h0, h1), e.indices, head_input, frame_index), (s_skip0, s_skip1, s_bott)


def decode(model: StepModel, hb: Tensor, skips: tuple[Tensor, Tensor], indices: tuple[Tensor, Tensor],
           head_input: HeadInput | None = None, frame_index: int = 0) -> Tensor:
    """The decoder on the ConvLSTMs' outputs, plus the prior (moved by the offset head, if any).

    Args:
        model: the forecaster.
        hb: (B, w2, ·, ·) float bottleneck ConvLSTM output.
        skips: the two skip ConvLSTMs' outputs.
        indices: the encoder's max-pooling indices.
        head_input: what the offset head reads besides the states (``None``: the prior stays at
            the frame centre).
        frame_index: frames after the last observed one of the frame the scores are for.

    Returns:
        (B, N, N) float raw scores.
    """
    logits = model.decoder(hb, skips, indices)
    pool = model.config.input_pool
    if pool > 1 and not is_pooled_head(model):
        logits = F.interpolate(logits, scale_factor=pool, mode="bilinear", align_corners=False)
    if model.offset_head is not None:  # the prior moved by the learned deviation from the frame centre
        mean = model.frame_centre_xz_m.expand(hb.shape[0], 2)
        if head_input is not None:
            mean = mean + model.offset_head(hb, skips[1], head_input, frame_index, model.config.frame_rate_hz)
        return logits[:, 0] + gaussian_log_prior(model.cell_centres_xz_m, mean, model.config.prior_sigma_m)
    if model.score_prior is not None:
        return logits[:, 0] + model.score_prior
    return logits[:, 0]


def step(model: StepModel, x: Tensor, lstm: LSTMStates | None = None,
         offset_xz_m: Tensor | None = None) -> tuple[Tensor, LSTMStates]:
    """One step on frame t: scores of the target's position at t + 1 and the new LSTM states.

    With ``frame = "cv"`` the input (on the input grid) is translated onto frame t (offset
    ``offset_xz_m``, see :func:`offsets_of_frames`); the scores are then on frame t + 1's.

    Args:
        model: the forecaster.
        x: (B, C, N, N) float input channels of frame t (INFER's order), on the input grid.
        lstm: the ConvLSTM states of the previous step, or ``None`` (zeros: a new sequence).
        offset_xz_m: (B, 2) float offset of frame t, metres; required for ``frame = "cv"``,
            unused otherwise.

    Returns:
        ``(scores, lstm)``: raw scores (B, N, N) and the new states.

    Raises:
        BevappsError: ``frame = "cv"`` without ``offset_xz_m``, or the encoder's shape errors.
    """
    if not is_moving_frame(model):
        return core_step(model, prepare(model, x), lstm)
    if offset_xz_m is None:
        raise BevappsError("a model with frame = 'cv' needs each step's frame offset (offset_xz_m)")
    return core_step(model, shift(model, prepare(model, x), offset_xz_m), lstm)


def step_on_frame(model: StepModel, target: Tensor, context: Tensor, offset_xz_m: Tensor,
                  lstm: LSTMStates | None = None, head_input: HeadInput | None = None,
                  frame_index: int = 0) -> tuple[Tensor, LSTMStates]:
    """One roll-out step of a ``frame = "cv"`` model, the target channel already on frame t.

    Args:
        model: the forecaster.
        target: (B, 1, N, N) (or, for a pooled head, (B, 1, N/p, N/p)) float fed-back heatmap
            (or teacher map), already on frame t.
        context: (B, 4, N, N) float context channels on the input grid; translated onto frame t.
        offset_xz_m: (B, 2) float offset of frame t, metres.
        lstm: the ConvLSTM states of the previous step, or ``None`` (zeros: a new sequence).
        head_input: what the offset head reads besides the states (``None``: the prior stays at
            the frame centre).
        frame_index: frames after the last observed one of the frame the scores are for.

    Returns:
        ``(scores, lstm)``: raw scores (B, N, N) on frame t + 1 and the new states.
    """
    if is_pooled_head(model) and target.shape[-1] != model.config.grid_size:  # on the pooled grid already
        tgt = torch.threshold(target, TINY_BELOW, 0.0)
    else:
        tgt = prepare(model, target)
    x = torch.cat([tgt, shift(model, prepare(model, context), offset_xz_m)], dim=1)
    return core_step(model, x, lstm, head_input, frame_index)


def heatmap(logits: Tensor) -> Tensor:
    """Scores → spatial-softmax probabilities (each map sums to 1).

    Args:
        logits: (..., n, n) float raw scores.

    Returns:
        (..., n, n) float probabilities.
    """
    return torch.softmax(logits.flatten(-2), dim=-1).view_as(logits)


def positions(model: StepModel, heatmaps: Tensor) -> Tensor:
    """Heatmaps → positions, by ``config.position`` (:func:`~forecast.network.moving_frame.heatmap_positions`).

    Args:
        model: the forecaster.
        heatmaps: (..., n, n) float probabilities on the head grid.

    Returns:
        (..., 2) float positions ``(x, z)`` on the maps' frames, metres.
    """
    c = model.config
    return heatmap_positions(heatmaps, c.head_grid, c.position, c.soft_argmax_radius_cells)


def observe(model: StepModel, frames: Tensor, lstm: LSTMStates | None = None,
            history_xz_m: Tensor | None = None) -> tuple[Tensor, LSTMStates]:
    """Teacher-forced run over given frames (step t predicts t + 1).

    With ``frame = "cv"`` each step's scores are on frame t + 1 of the frames
    :func:`frame_motion` of ``frames`` defines, the last observed frame being index 0.

    Args:
        model: the forecaster.
        frames: (B, T, C, N, N) float input frames.
        lstm: the ConvLSTM states to continue from, or ``None`` (zeros).
        history_xz_m: (B, T, 2) float observed centres, metres, for the moving frame; ``None``
            = from the target channel.

    Returns:
        ``(scores (B, T, N, N), lstm)``: raw scores of every step and the final states.
    """
    out = []
    t_all = frames.shape[1]
    offs = None
    if is_moving_frame(model):
        offs = offsets_of_frames(model, *frame_motion(model, frames, history_xz_m), list(range(1 - t_all, 1)))
    for t in range(t_all):
        logits, lstm = step(model, frames[:, t], lstm, None if offs is None else offs[:, t])
        out.append(logits)
    return torch.stack(out, dim=1), lstm  # type: ignore[return-value]
