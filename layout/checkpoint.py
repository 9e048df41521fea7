"""One-file checkpoints shared by the project's networks: payload and atomic write."""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import torch
from torch import nn

from layout.fsutil import atomic_write

__all__ = ["INT8_STORAGE", "checkpoint_payload", "dequantise_state_dict", "quantise_state_dict", "save_torch_atomic"]


def checkpoint_payload(fmt: str, version: int, config: Mapping[str, Any], module: nn.Module) -> dict[str, Any]:
    """Format tag and version, the config (plain data) and the CPU state dict."""
    return {
        "format": fmt,
        "format_version": version,
        "config": dict(config),
        "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()},
    }


def save_torch_atomic(payload: Mapping[str, Any], path: str | PathLike,
                      extra: Mapping[str, Any] | None = None) -> Path:
    """``torch.save`` of ``payload`` (plus the entries of ``extra``, plain data or tensors)
    through a temporary file in the same folder and a rename, so an interrupted write never
    leaves a truncated checkpoint."""
    if extra:
        payload = {**payload, **extra}
    path = Path(path)
    with atomic_write(path, "wb") as f:  # never through a link; the old file intact on an error
        torch.save(dict(payload), f)
    return path


# -- compact storage: int8 weights with a per-output-channel scale -------------------------------------

INT8_STORAGE = "int8-per-channel"


def quantise_state_dict(state: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """A state dict for shipping: every float tensor of 2+ dimensions (convolution and linear
    weights) as int8 with one float32 scale per output channel (symmetric, ``scale = max|w| /
    127``); the rest (biases, batch-norm parameters and statistics) unchanged. About a quarter
    of the float32 size. :func:`dequantise_state_dict` inverts it (error ≤ scale / 2 per weight).
    """
    values: dict[str, torch.Tensor] = {}
    scales: dict[str, torch.Tensor] = {}
    for name, t in state.items():
        t = t.detach().cpu()
        if t.is_floating_point() and t.ndim >= 2:
            w = t.float().reshape(t.shape[0], -1)
            scale = (w.abs().amax(dim=1) / 127.0).clamp_min(torch.finfo(torch.float32).tiny)
            values[name] = torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8).reshape(t.shape)
            scales[name] = scale
        else:
            values[name] = t.contiguous()
    return {"storage": INT8_STORAGE, "values": values, "scales": scales}


def dequantise_state_dict(packed: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The float32 state dict of a :func:`quantise_state_dict` result."""
    if packed.get("storage") != INT8_STORAGE or not isinstance(packed.get("values"), Mapping) \
            or not isinstance(packed.get("scales"), Mapping):
        raise ValueError(f"not an {INT8_STORAGE!r} state dict")
    out: dict[str, torch.Tensor] = {}
    for name, t in packed["values"].items():
        scale = packed["scales"].get(name)
        if scale is None:
            out[name] = t
        else:
            if t.dtype != torch.int8 or scale.shape != (t.shape[0],):
                raise ValueError(f"quantised entry {name!r}: expected int8 values and {t.shape[0]} scales")
            out[name] = (t.float().reshape(t.shape[0], -1) * scale.float()[:, None]).reshape(t.shape)
    return out
