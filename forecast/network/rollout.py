"""The forecaster's roll-out: feeding its own heatmaps back for the future frames.

:func:`continue_rollout` continues a :class:`RolloutState` (what
:meth:`forecast.network.model.ConvLSTMENet.precondition` returns) for ``steps`` frames: each step's
input is :func:`forecast.inputs.feedback.rollout_input` of the previous heatmap (min–max
normalised) with the context frozen at the last observed frame or taken from given future
frames; training may replace the fed-back map by the true one under a teacher-forcing mask.
:func:`frozen_rollout` is the same computation for the test-time case (frozen context, no
teacher forcing) without recomputing what does not change. :class:`Forecast` is the result
of :meth:`forecast.network.model.ConvLSTMENet.rollout`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import torch
import torch.nn.functional as F
from torch import Tensor

from bevcore.errors import BevappsError
from forecast.network.convlstm import LSTMState
from forecast.inputs.adapter import AdapterConfig
from forecast.inputs.feedback import minmax_normalise, rollout_input
from forecast.network.config import FLOAT32_TINY, TINY_BELOW
from forecast.network.moving_frame import shift_maps
from forecast.network.offset_head import ROAD_VIEW_SCALE, HeadInput, kinematic_features
from forecast.network.steps import (
    StepModel,
    core_step,
    decode,
    frame_motion,
    heatmap,
    is_moving_frame,
    is_pooled_head,
    offsets_of_frames,
    prepare,
    shift,
    step,
    step_on_frame,
)
from forecast.inputs.road_view import road_view
from layout.grid import BevGrid

__all__ = ["Forecast", "RolloutState", "continue_rollout", "frozen_rollout", "output_offsets", "precondition_prepared"]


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
    head_input: HeadInput | None = None  # what the offset head reads besides the states ([model] offset_head)

def continue_rollout(
    model: StepModel,
    state: RolloutState,
    steps: int,
    *,
    adapter: AdapterConfig | None = None,
    future_context: Tensor | None = None,
    teacher_heatmaps: Tensor | None = None,
    teacher_mask: Tensor | None = None,
    detach_feedback: bool = False,
) -> tuple[Tensor, RolloutState]:
    """Scores of the next ``steps`` frames (the first: the prediction ``state`` holds), then the state.

    Args:
        model: the forecaster.
        state: the state to continue (:meth:`ConvLSTMENet.precondition`).
        steps: number of frames (≥ 1); each step's input is :func:`rollout_input` of the last heatmap.
        adapter: roll-out input settings; ``None`` = :class:`AdapterConfig` (frozen, min–max feedback).
        future_context: (B, S, 4, N, N) float future frames' context (S >= steps − 1), for ``"per-frame"``.
        teacher_heatmaps: (B, S, n, n) float true future heatmaps on the predicted frames (training).
        teacher_mask: (B, S) bool where the true map replaces the fed-back one (teacher forcing).
        detach_feedback: stop gradients through the fed-back heatmaps.

    Returns:
        ``(scores (B, steps, n, n), state)``, ``state.frame_index`` advanced by ``steps − 1``.

    Raises:
        BevappsError: ``steps < 1``, a mis-shaped input, ``"per-frame"`` without ``future_context``,
            one teacher input without the other, or a non-finite fed-back map.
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
    offs = output_offsets(model, state, steps)  # frame of the input of step k: offs[:, k − 1]
    if adapter.context == "frozen" and teacher_mask is None:
        logits_all, _, new_state = frozen_rollout(model, state, steps, adapter, detach_feedback)
        return logits_all, new_state
    for k in range(1, steps):
        heat = heatmap(logits)
        if detach_feedback:
            heat = heat.detach()
        ctx = None if future_context is None else future_context[:, k - 1]
        if is_pooled_head(model):  # target map on the pooled grid, context on the input grid
            tgt = minmax_normalise(heat[:, None], where=f"roll-out step {k}") if adapter.minmax_feedback \
                else heat[:, None]
            if teacher_mask is not None:
                m = teacher_mask[:, k - 1].view(-1, 1, 1, 1).to(tgt.dtype)
                tgt = m * teacher_heatmaps[:, k - 1, None] + (1 - m) * tgt  # type: ignore[index]
            context = state.last_observed[:, 1:] if ctx is None or adapter.context == "frozen" else ctx
            logits, lstm = step_on_frame(model, tgt, context, offs[:, k - 1], lstm, state.head_input,
                                         state.frame_index + k)
            out.append(logits)
            continue
        x = rollout_input(heat[:, None], state.last_observed, adapter, ctx, where=f"roll-out step {k}")
        if teacher_mask is not None:
            m = teacher_mask[:, k - 1].view(-1, 1, 1).to(x.dtype)
            x = torch.cat([(m * teacher_heatmaps[:, k - 1] + (1 - m) * x[:, 0])[:, None], x[:, 1:]], 1)  # type: ignore[index]
        if is_moving_frame(model):
            # the fed-back (or teacher) target map is on its frame already; the context is
            # on the input grid and is moved onto that frame
            logits, lstm = step_on_frame(model, x[:, :1], x[:, 1:], offs[:, k - 1], lstm, state.head_input,
                                         state.frame_index + k)
        else:
            logits, lstm = step(model, x, lstm)
        out.append(logits)
    return torch.stack(out, dim=1), dataclasses.replace(state, lstm=lstm, logits=logits,
                                                        frame_index=state.frame_index + steps - 1)

def frozen_rollout(
    model: StepModel, state: RolloutState, steps: int, adapter: AdapterConfig, detach_feedback: bool = False
) -> tuple[Tensor, Tensor, RolloutState]:
    """The roll-out with frozen context and no teacher forcing (every test-time roll-out).

    The same computation as the general loop of :func:`continue_rollout`, whose input
    each step is ``rollout_input`` (fed-back target channel + the last observed frame's
    context), without recomputing what does not change: the frozen context channels are
    prepared (subnormals zeroed, pooled) once, and each step prepares only the fed-back
    target channel; the heatmaps the feedback needed are kept, not recomputed.

    Args:
        model: the forecaster.
        state: the state to continue.
        steps: number of frames (≥ 1).
        adapter: roll-out input settings (``minmax_feedback``).
        detach_feedback: stop gradients through the fed-back heatmaps.

    Returns:
        ``(scores, heatmaps, state)``: raw scores (B, steps, n, n), their spatial-softmax
        heatmaps (B, steps, n, n) and the state after the last step.

    Raises:
        BevappsError: non-finite scores at the end of the roll-out.
    """
    # the context channels as the encoder reads them: pre-conditioning prepared them already
    ctx = state.prepared_last[:, 1:] if state.prepared_last is not None else prepare(model, state.last_observed[:, 1:])
    ctx_steps = None
    if is_moving_frame(model) and steps > 1:  # the context on every step's frame, in one resampling
        b = ctx.shape[0]
        offs = output_offsets(model, state, steps - 1)  # frames of the inputs of steps 1 … steps − 1
        ctx_steps = shift(model, ctx.repeat_interleave(steps - 1, dim=0), offs.flatten(0, 1))
        ctx_steps = ctx_steps.unflatten(0, (b, steps - 1))
    lstm, logits = state.lstm, state.logits
    out, heats = [logits], []
    for k in range(1, steps):
        heat = heatmap(logits)
        heats.append(heat)
        if detach_feedback:
            heat = heat.detach()
        target = heat[:, None]
        if adapter.minmax_feedback:
            # minmax_normalise's numbers in three kernels (a softmax map is non-negative; a
            # constant map gives zeros; non-finite values are caught once, after the roll-out)
            lo, hi = torch.aminmax(target.flatten(1), dim=1)
            target = (target - lo.view(-1, 1, 1, 1)) / (hi - lo).clamp_min(FLOAT32_TINY).view(-1, 1, 1, 1)
        ctx_k = ctx if ctx_steps is None else ctx_steps[:, k - 1]
        tgt = target.to(ctx.dtype)
        tgt = torch.threshold(tgt, TINY_BELOW, 0.0) if is_pooled_head(model) else prepare(model, tgt, nonnegative=True)
        x = torch.cat([tgt, ctx_k], dim=1)
        logits, lstm = core_step(model, x, lstm, state.head_input, state.frame_index + k)
        out.append(logits)
    heats.append(heatmap(logits))
    if not bool(torch.isfinite(torch.stack(torch.aminmax(logits))).all()):  # NaN / ±inf propagate to the end
        raise BevappsError(f"non-finite scores in the roll-out (after {steps} steps)")
    return (torch.stack(out, dim=1), torch.stack(heats, dim=1),
            dataclasses.replace(state, lstm=lstm, logits=logits, frame_index=state.frame_index + steps - 1))


def output_offsets(model: StepModel, state: RolloutState, steps: int) -> Tensor:
    """Offsets of the maps :func:`continue_rollout` returns from ``state``.

    Args:
        model: the forecaster.
        state: the roll-out state (its anchor, velocity and ``frame_index``).
        steps: number of maps.

    Returns:
        (B, steps, 2) float offsets, metres (zeros for ``frame = "grid"``).
    """
    b = state.logits.shape[0]
    if not is_moving_frame(model) or state.anchor_xz_m is None or state.velocity_xz_m is None:
        return state.logits.new_zeros(b, steps, 2)
    return offsets_of_frames(model, state.anchor_xz_m, state.velocity_xz_m,
                             list(range(state.frame_index, state.frame_index + steps)))


def _head_input(model: StepModel, history_xz_m: Tensor, anchor: Tensor, velocity: Tensor,
                prepared_last: Tensor) -> HeadInput:
    """What the offset head reads besides the states, from the observed frames' motion."""
    head_input = kinematic_features(torch.as_tensor(history_xz_m).to(anchor), velocity,
                                    model.config.frame_rate_hz, anchor,
                                    (10 * prepared_last[:, 1:].float().mean((-2, -1))).clamp(max=1.0))
    if model.config.offset_road_view:  # the layout ahead of the target, in its heading frame
        view = road_view(prepared_last[:, 1:].float(), anchor.float(), head_input.heading_rad,
                         model.config.grid_range_m)
        head_input = dataclasses.replace(head_input, road=ROAD_VIEW_SCALE * view.flatten(1))
    return model.offset_head.prepare(head_input, model.config.frame_rate_hz)


def precondition_prepared(model: StepModel, prepared: Tensor, history_xz_m: Tensor | None, *,
                          last_observed: Tensor | None = None, batched: bool = True) -> RolloutState:
    """Pre-condition on frames already prepared as the encoder reads them.

    Args:
        model: the forecaster.
        prepared: (B, T, 5, n, n) observed frames through :func:`~forecast.network.steps.prepare`
            (pooled by ``input_pool``, subnormals zeroed): what a training cache stores
            (:mod:`forecast.train.cached`), so that no window is rendered twice.
        history_xz_m: (B, T, 2) the target's observed centres, metres (needed for
            ``frame = "cv"``).
        last_observed: (B, 5, N, N) the last observed frame on the input grid, kept in the
            state for a ``"per-frame"`` roll-out; without it (a cache) only the frozen
            roll-out (:func:`continue_rollout` without teacher forcing) can continue the state.
        batched: what the model's ``rollout`` returns (with or without the batch dimension).

    Returns:
        The state after the last observed frame.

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
    if is_moving_frame(model):  # frame k of the observed frames sits at index k − (t − 1)
        if history_xz_m is None:
            raise BevappsError("a model with frame = 'cv' needs the observed centres (history_xz_m)")
        anchor, velocity = frame_motion(model, prepared.unflatten(0, (b, t)), history_xz_m)
        if model.offset_head is not None:
            head_input = _head_input(model, history_xz_m, anchor, velocity, prepared_last)
        offs = offsets_of_frames(model, anchor, velocity, list(range(1 - t, 1)))
        prepared = shift(model, prepared, offs.flatten(0, 1))
    e = model.encoder(prepared)

    def frame(a: Tensor, k: int) -> Tensor:
        return a.unflatten(0, (b, t))[:, k]

    s_skip0 = s_skip1 = s_bott = None
    for k in range(t):
        h0, s_skip0 = model.lstm_skip0(frame(e.skips[0], k), s_skip0)
        h1, s_skip1 = model.lstm_skip1(frame(e.skips[1], k), s_skip1)
        hb, s_bott = model.lstm_bottleneck(frame(e.features, k), s_bott)
    logits = decode(model, hb, (h0, h1), (frame(e.indices[0], t - 1), frame(e.indices[1], t - 1)), head_input, 1)
    last = last_observed if last_observed is not None else prepared_last
    return RolloutState((s_skip0, s_skip1, s_bott), logits, last, batched, anchor, velocity, 1, prepared_last,
                        head_input)
