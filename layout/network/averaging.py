"""Weight averaging of MonoLayout checkpoints ("model soup", Wortsman et al. 2022): the uniform mean
of several models' weights and batch-norm statistics. Averaging the end points of successive
fine-tunes of one model (each started from the one before, so all lie in one basin) smooths the
noise that any single end point carries; `bevapps export-layout` writes the result.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from os import PathLike

import torch
from torch import Tensor

from bevcore.errors import BevappsError, InputFormatError
from layout.network.monolayout import MonoLayout

__all__ = ["average_checkpoints", "average_state_dicts"]


def average_state_dicts(states: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
    """The entry-wise mean of state dicts with the same keys and shapes.

    Floating-point entries are averaged in float64 and cast back to their dtype; integer entries
    (batch-norm's ``num_batches_tracked``) are counters, not weights, and are taken from the last.

    Args:
        states: one or more state dicts of one architecture.

    Returns:
        A new state dict (CPU tensors).

    Raises:
        BevappsError: no states, or keys, shapes or dtypes that differ (naming the first that does).
    """
    if not states:
        raise BevappsError("nothing to average: give at least one state dict")
    first = states[0]
    for i, state in enumerate(states[1:], start=2):
        if state.keys() != first.keys():
            diff = sorted(set(state) ^ set(first))
            raise BevappsError(f"state dict {i} has other keys than the first (e.g. {diff[0]!r})")
        for key, value in state.items():
            if value.shape != first[key].shape or value.dtype != first[key].dtype:
                raise BevappsError(f"state dict {i}: {key!r} is {value.dtype} {tuple(value.shape)}, the first's "
                                   f"{first[key].dtype} {tuple(first[key].shape)}")
    out = {}
    for key, value in first.items():
        if torch.is_floating_point(value):
            total = sum(s[key].detach().cpu().double() for s in states)
            out[key] = (total / len(states)).to(value.dtype)
        else:
            out[key] = states[-1][key].detach().cpu().clone()
    return out


def average_checkpoints(paths: Sequence[str | PathLike]) -> MonoLayout:
    """The uniform weight average of MonoLayout checkpoints of one configuration (eval mode, CPU).

    Args:
        paths: checkpoint files (:meth:`MonoLayout.save` or :meth:`MonoLayout.save_compact`); one
            path returns that model unchanged.

    Returns:
        A model whose weights and batch-norm statistics are the mean of the inputs'.

    Raises:
        BevappsError: no paths. InputFormatError: a file that does not load, or whose model
            configuration (kinds, input size, …) differs from the first's, naming it.
    """
    if not paths:
        raise BevappsError("nothing to average: give at least one checkpoint")
    models = [MonoLayout.load(p) for p in paths]
    for path, model in zip(paths[1:], models[1:]):
        if model.config != models[0].config:
            raise InputFormatError(f"model configuration {model.config} differs from that of {paths[0]} "
                                   f"({models[0].config}); only one architecture can be averaged", path)
    if len(models) == 1:
        return models[0]
    result = models[-1]
    result.load_state_dict(average_state_dicts([m.state_dict() for m in models]))
    return result.eval()
