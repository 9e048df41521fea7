"""The forecaster's input during the roll-out: its own fed-back heatmap with the context.

During the roll-out the previous output heatmap, min–max normalised, replaces the target
channel (:data:`forecast.inputs.adapter.CHANNELS` 0), and the context channels (1–4) are either
frozen at the last observed frame (``context = "frozen"``) or taken per frame (``"per-frame"``).
"""

from __future__ import annotations

import torch

from bevcore.errors import BevappsError
from forecast.inputs.adapter import AdapterConfig

__all__ = ["minmax_normalise", "rollout_input"]


def minmax_normalise(x: torch.Tensor, where: str = "") -> torch.Tensor:
    """Per-sample min–max normalisation of score maps to [0, 1].

    A constant map becomes all zeros (INFER's code would divide by zero).

    Args:
        x: (B, 1, M, M) or (B, M, M) float score maps.
        where: words naming the map in errors (e.g. the sequence, frame and id).

    Returns:
        A tensor of ``x``'s shape with values in [0, 1].

    Raises:
        BevappsError: a map with NaN or infinite values (naming ``where``).
    """
    flat = x.reshape(x.shape[0], -1)
    lo = flat.min(dim=1).values
    hi = flat.max(dim=1).values
    # min and max propagate NaN and reach ±inf when present: finite extremes ⇔ all finite
    # (one pass over the map fewer than an isfinite check of every value)
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise BevappsError(f"non-finite values in the fed-back heatmap{' (' + where + ')' if where else ''}")
    span = (hi - lo).clamp_min(torch.finfo(x.dtype).tiny)
    shape = (-1,) + (1,) * (x.ndim - 1)
    out = (x - lo.reshape(shape)) / span.reshape(shape)
    return torch.where((hi > lo).reshape(shape), out, torch.zeros_like(out))


def rollout_input(
    prev_out: torch.Tensor,
    last_observed: torch.Tensor,
    config: AdapterConfig,
    context_now: torch.Tensor | None = None,
    where: str = "",
) -> torch.Tensor:
    """The network input of one roll-out step.

    Channel 0 is the fed-back output (min–max normalised when ``config.minmax_feedback``),
    channels 1–4 the context: the last observed frame's (``context = "frozen"``) or
    ``context_now`` (``"per-frame"``).

    Args:
        prev_out: (B, 1, M, M) float previous output score map (raw).
        last_observed: (B, 5, M, M) float channels of the last observed frame.
        config: the adapter settings (``context``, ``minmax_feedback``).
        context_now: (B, 4, M, M) float context channels (lane, obstacles, road, vehicles) of
            the frame being predicted; required for ``"per-frame"``, ignored for ``"frozen"``.
        where: words naming the window in errors (sequence, frame, id).

    Returns:
        (B, 5, M, M) tensor in the context's dtype.

    Raises:
        BevappsError: inputs of other shapes, a non-finite fed-back map, or ``"per-frame"``
            without ``context_now``.
    """
    if prev_out.ndim != 4 or prev_out.shape[1] != 1 or last_observed.shape[1:2] != (5,):
        raise BevappsError(
            f"prev_out must be (B, 1, M, M) and last_observed (B, 5, M, M); got {tuple(prev_out.shape)}, "
            f"{tuple(last_observed.shape)}"
        )
    target = minmax_normalise(prev_out, where) if config.minmax_feedback else prev_out
    if not torch.isfinite(target).all():
        raise BevappsError(f"non-finite values in the fed-back heatmap{' (' + where + ')' if where else ''}")
    if config.context == "frozen":
        context = last_observed[:, 1:]
    else:
        if context_now is None:
            raise BevappsError("context = 'per-frame' needs the context channels of the predicted frame")
        context = context_now
    return torch.cat([target.to(context.dtype), context], dim=1)
