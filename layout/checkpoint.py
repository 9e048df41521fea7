"""One-file checkpoints shared by the project's networks: payload and atomic write."""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import torch
from torch import nn

from layout.fsutil import atomic_write

__all__ = ["checkpoint_payload", "save_torch_atomic"]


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
