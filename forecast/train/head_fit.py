"""A fast first fit of the offset head on recorded roll-outs, before end-to-end training.

Why: :func:`forecast.train.cached.train_cached` runs the whole ConvLSTM-ENet roll-out for
every window at every step (1.5–4 s per 32 windows on the shared CPU), so within a
half-hour budget it sees each of ~9 000 cached windows about twice; a head that reads the
road view (:mod:`forecast.inputs.road_view`, 360 more inputs) learns little in that. Here the
model's roll-out is run **once** per window (no gradients) and what the offset head reads
at every step is kept: the spatial means of the two recurrent states it reads, its
:class:`~forecast.network.offset_head.HeadInput` and the frame centres (the constant-turn-rate
points). The head alone is then fitted for many epochs on those, the read-out taken as
the frame centre plus the head's deviation (exact for a decoder whose scores are zero,
``--freeze-scores`` from the prior: the soft-argmax of the prior's Gaussian is its centre
up to the grid's discretisation). What this leaves out: the recurrent states are those of
the recorded roll-out; the states of the fitted model differ where its fed-back heatmaps
moved. The end-to-end trainer then validates (and fine-tunes) the fitted model on the
exact roll-out, so nothing is selected on this approximation alone.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bevcore.errors import BevappsError
from forecast.baselines import BASELINES
from forecast.inputs.adapter import AdapterConfig
from forecast.network.model import ConvLSTMENet
from forecast.network.offset_head import HeadInput, OffsetHead
from forecast.train.cached import WindowCache
from forecast.network.rollout import continue_rollout, output_offsets, precondition_prepared

__all__ = ["HeadRecord", "fit_offset_head", "head_deviations", "record_head_inputs", "select_records"]


@dataclass(frozen=True, eq=False)
class HeadRecord:
    """What the offset head read in one roll-out of W windows over K steps.

    states: (W, K, S) spatial means of the bottleneck and skip hidden states; head_input: the
    windows' :class:`HeadInput` (not prepared); frame_index: (K,) the steps' frame indices;
    centres_xz_m: (W, K, 2) the frame centres (the prior's point); future_xz_m: (W, K, 2) the
    true centres; baseline_ade_m: the strongest baseline's ADE over the K steps, metres."""

    states: Tensor
    head_input: HeadInput
    frame_index: Tensor
    centres_xz_m: Tensor
    future_xz_m: Tensor
    baseline_ade_m: float

    def __len__(self) -> int:
        return int(self.states.shape[0])


def _cat_inputs(parts: list[HeadInput]) -> HeadInput:
    def cat(name: str) -> Tensor | None:
        values = [getattr(p, name) for p in parts]
        return None if values[0] is None else torch.cat(values)

    return HeadInput(cat("kinematics"), cat("heading_rad"), cat("yaw_rate_rad"), cat("context"), cat("road"))


@torch.no_grad()
def record_head_inputs(model: ConvLSTMENet, cache: WindowCache, adapter: AdapterConfig, batch: int = 64) -> HeadRecord:
    """Roll ``model`` out on every cached window once and keep what its offset head read.

    Args:
        model: a forecaster with an offset head (its mode is restored afterwards).
        cache: the windows.
        adapter: roll-out input settings (frozen context).
        batch: windows rolled out together.

    Returns:
        The :class:`HeadRecord`.

    Raises:
        BevappsError: a model without an offset head.
    """
    head = model.offset_head
    if head is None:
        raise BevappsError("record_head_inputs needs a model with an offset head ([model] offset_head > 0)")
    steps = cache.future_xz_m.shape[1]
    was = model.training
    model.eval()
    seen: dict[int, Tensor] = {}
    inputs: list[HeadInput] = []

    def hook(_module: OffsetHead, args: tuple, _out: Tensor) -> None:
        seen[int(args[3])] = torch.cat([args[0].mean((-2, -1)), args[1].mean((-2, -1))], 1)

    states, centres = [], []
    handle = head.register_forward_hook(hook)
    try:
        for i in range(0, len(cache), batch):
            seen.clear()
            state = precondition_prepared(model, cache.prepared[i:i + batch].float(), cache.history_xz_m[i:i + batch])
            continue_rollout(model, state, steps, adapter=adapter)
            index = sorted(seen)
            states.append(torch.stack([seen[k] for k in index], 1))
            inputs.append(state.head_input)
            centres.append(output_offsets(model, state, steps) + model.frame_centre_xz_m)
    finally:
        handle.remove()
        model.train(was)
    hist = cache.history_xz_m.numpy().astype(np.float64)
    true = cache.future_xz_m.numpy().astype(np.float64)
    best = min(float(np.linalg.norm(fn(hist, steps) - true, axis=-1).mean()) for fn in BASELINES.values())
    return HeadRecord(torch.cat(states), _cat_inputs(inputs), torch.tensor(index), torch.cat(centres).float(),
                      cache.future_xz_m.float(), best)


def head_deviations(head: OffsetHead, states: Tensor, head_input: HeadInput, frame_index: Tensor,
                    frame_rate_hz: float) -> Tensor:
    """:meth:`OffsetHead.forward` for all K steps at once, from recorded state means.

    Args:
        head: the offset head.
        states: (B, K, S) recorded state means.
        head_input: the windows' :class:`HeadInput`.
        frame_index: (K,) int frame indices of the steps.
        frame_rate_hz: frames per second.

    Returns:
        (B, K, 2) deviations ``(x, z)``, metres.
    """
    hi = head.prepare(head_input, frame_rate_hz, int(frame_index.max()) + 1)
    coeff = head.coefficients(states, hi, frame_index.to(states.dtype) / 30.0)  # (B, K, 2, degree)
    out = (coeff * hi.basis[frame_index][None, :, None]).sum(-1)  # (B, K, 2) along, across
    return (hi.rotations[:, frame_index] @ out[..., None])[..., 0]


def select_records(rec: HeadRecord, idx: Tensor) -> HeadRecord:
    """Some windows of a record (the strongest baseline's ADE kept from the whole).

    Args:
        rec: the record.
        idx: (K,) int indices of the windows kept.

    Returns:
        The :class:`HeadRecord` of those K windows.
    """
    states, hi, centres, fut = _subset(rec, idx)
    return HeadRecord(states, hi, rec.frame_index, centres, fut, rec.baseline_ade_m)


def _subset(rec: HeadRecord, idx: Tensor) -> tuple[Tensor, HeadInput, Tensor, Tensor]:
    hi = rec.head_input
    sub = HeadInput(hi.kinematics[idx], hi.heading_rad[idx], hi.yaw_rate_rad[idx],
                    None if hi.context is None else hi.context[idx], None if hi.road is None else hi.road[idx])
    return rec.states[idx], sub, rec.centres_xz_m[idx], rec.future_xz_m[idx]


def _approx_score(head: OffsetHead, val: Mapping[str, HeadRecord], rate: float) -> tuple[float, dict[str, float]]:
    per = {}
    with torch.no_grad():
        for name, rec in val.items():
            dev = head_deviations(head, rec.states, rec.head_input, rec.frame_index, rate)
            ade = float((rec.centres_xz_m + dev - rec.future_xz_m).norm(dim=-1).mean())
            per[name] = ade / rec.baseline_ade_m
    return float(np.mean(list(per.values()))), per


def fit_offset_head(model: ConvLSTMENet, train: Mapping[str, tuple[HeadRecord, float]], val: Mapping[str, HeadRecord],
                    *, epochs: int, lr: float = 1e-3, batch_size: int = 64, huber_delta_m: float = 1.0, seed: int = 0,
                    parts: str = "road", log: Callable[[str], None] = print) -> list[dict]:
    """Fit ``model.offset_head`` on recorded roll-outs; keep the epoch best on the validation records.

    The criterion is :func:`forecast.train.cached.selection_score`'s on the recorded states
    (an approximation: see the module docstring); the head before the fit counts as epoch 0.

    Args:
        model: the forecaster (its offset head is replaced by the best fitted one, in place).
        train: name → (record, draw weight per epoch).
        val: name → validation record.
        epochs: passes over the drawn windows (≥ 1).
        lr: Adam's learning rate.
        batch_size: windows per step.
        huber_delta_m: the position loss's switch from quadratic to linear, metres.
        seed: drawing order.
        parts: ``"road"``: with a road head only it is fitted (the first head, and so the
            forecasts of a source without a layout, stay as they are), else the one head;
            ``"all"``: both heads.
        log: message sink.

    Returns:
        Per epoch: ``{"epoch", "seconds", "train_loss", "score", "val"}``.

    Raises:
        BevappsError: no head, no records, ``epochs < 1`` or an unknown ``parts``.
    """
    head = model.offset_head
    if parts not in ("road", "all"):
        raise BevappsError(f"fit_offset_head: parts must be 'road' or 'all', got {parts!r}")
    if head is None or not train or not val or epochs < 1:
        raise BevappsError("fit_offset_head needs a model with an offset head, training and validation records and "
                           f"epochs >= 1 (got {epochs})")
    rate = model.config.frame_rate_hz
    gen = torch.Generator().manual_seed(seed)
    # parts "road" with a road head: only it is fitted, the first head (and real KITTI's forecasts) stay as they are
    params = head.road_layers if head.road_layers is not None and parts == "road" else head
    opt = torch.optim.Adam(params.parameters(), lr=lr)
    score, per = _approx_score(head, val, rate)
    history = [{"epoch": 0, "seconds": 0.0, "train_loss": math.nan, "score": score, "val": per}]
    best, best_state, t0 = score, copy.deepcopy(head.state_dict()), time.monotonic()
    log(f"head fit: epoch 0: approximate val score {score:.4f} ({', '.join(f'{k} {v:.3f}' for k, v in per.items())})")
    for epoch in range(1, epochs + 1):
        order = torch.cat([torch.stack([torch.full((len(r),), p), torch.arange(len(r))], 1).repeat(
            int(round(w)), 1) for p, (r, w) in enumerate(train.values())])
        order = order[torch.randperm(len(order), generator=gen)]
        total, count = 0.0, 0
        recs = [r for r, _ in train.values()]
        for i in range(0, len(order), batch_size):
            rows = order[i:i + batch_size]
            chunks = [_subset(recs[p], rows[rows[:, 0] == p, 1]) for p in range(len(recs)) if (rows[:, 0] == p).any()]
            states, hi, centres, fut = (torch.cat([q[j] for q in chunks]) if j != 1 else _cat_inputs([q[1] for q in chunks])
                                        for j in range(4))
            dev = head_deviations(head, states, hi, recs[0].frame_index, rate)
            err = torch.sqrt(((centres + dev - fut) ** 2).sum(-1) + 1e-6)
            loss = F.huber_loss(err, torch.zeros_like(err), delta=huber_delta_m)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, count = total + float(loss.detach()), count + 1
        score, per = _approx_score(head, val, rate)
        history.append({"epoch": epoch, "seconds": round(time.monotonic() - t0, 1), "train_loss": total / count,
                        "score": score, "val": per})
        log(f"head fit: epoch {epoch}: train loss {total / count:.4f}; approximate val score {score:.4f}"
            f"{' (best)' if score < best else ''} ({', '.join(f'{k} {v:.3f}' for k, v in per.items())})")
        if score < best:
            best, best_state = score, copy.deepcopy(head.state_dict())
    head.load_state_dict(best_state)
    return history
