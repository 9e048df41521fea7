"""Devices and DistributedDataParallel set-up for training (torchrun's environment variables)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from bevcore.errors import BevappsError

__all__ = ["Distributed", "init_distributed", "resolve_device"]


def resolve_device(name: str) -> torch.device:
    """``"auto"`` (CUDA if available, else CPU) or a torch device name, checked to exist.

    Args:
        name: ``"auto"``, or a torch device name (``"cpu"``, ``"cuda"``, ``"cuda:1"`` …).

    Returns:
        The device.

    Raises:
        BevappsError: if ``name`` is no torch device name, or names CUDA where CUDA is not available.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise BevappsError(f"bad device {name!r}: {exc}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise BevappsError(f"device {name!r} requested but CUDA is not available")
    return device


@dataclass
class Distributed:
    """This process's place in a torchrun job (rank 0 of 1 without one).

    Args:
        rank: this process's global rank (``RANK``).
        world_size: the number of processes (``WORLD_SIZE``).
        local_rank: the rank on this machine (``LOCAL_RANK``), the CUDA device index.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_name: str) -> tuple[Distributed, torch.device]:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; single-process otherwise.

    Under torchrun this initialises the process group (NCCL on CUDA, else Gloo) if needed and, on
    CUDA, selects the GPU ``LOCAL_RANK``.

    Args:
        device_name: as :func:`resolve_device`; under torchrun only ``"auto"`` / ``"cuda"`` use CUDA
            (one GPU per local rank), anything else runs on CPU.

    Returns:
        ``(distributed, device)``: this process's :class:`Distributed` and its device.

    Raises:
        BevappsError: single-process, as :func:`resolve_device`.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed(), resolve_device(device_name)
    import torch.distributed as dist

    dd = Distributed(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    use_cuda = torch.cuda.is_available() and device_name in ("auto", "cuda")
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if use_cuda:
        torch.cuda.set_device(dd.local_rank)
        return dd, torch.device("cuda", dd.local_rank)
    return dd, torch.device("cpu")
