"""The layout network over a sequence's images, in one process or in several.

:func:`predict_layouts` runs a :class:`layout.MonoLayout` over image files in batches. With
``workers > 1`` the batches go to that many worker processes of one torch thread each (spawned,
each with its own copy of the weights): on a machine with free cores that many batches run at
once, and unlike more threads in one process, nothing spins on a core another process needs.
The batches are the same in every case (``batch_size`` consecutive frames from the first), so
the layouts do not depend on ``workers``.
"""

from __future__ import annotations

import warnings
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bevcore.errors import BevappsError

__all__ = ["predict_layouts"]

_MODEL: Any = None  # the worker process's model (set by _start_worker)


def _predict_batch(model: Any, paths: list[Path], frames: list[int]) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """``(road, vehicle)`` of each image (None for one that cannot be read, with a warning); a
    failing batch is retried image by image so that one bad file never loses the others."""
    try:  # a kind the model lacks is zeros in its Layout
        return [(lay.road, lay.vehicle) for lay in model.predict(paths, batch_size=len(paths), frames=frames)]
    except BevappsError:
        out: list[tuple[np.ndarray, np.ndarray] | None] = []
        for path in paths:
            try:
                lay = model.predict(path, frames=None)
                out.append((lay.road, lay.vehicle))
            except BevappsError as exc:
                warnings.warn(f"{path}: skipped ({exc})", stacklevel=2)
                out.append(None)
        return out


def _start_worker(payload: dict, flip_average: bool) -> None:
    import torch

    from layout import MonoLayout

    global _MODEL
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    model = MonoLayout.from_checkpoint(payload, "<the parent process's layout model>")
    model.flip_average = flip_average
    _MODEL = model.optimise_for_inference()


def _worker_batch(paths: list[Path], frames: list[int]) -> tuple[list, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = _predict_batch(_MODEL, paths, frames)
    return out, [str(w.message) for w in caught]


def predict_layouts(
    model: Any,
    paths: list[Path],
    batch_size: int = 8,
    workers: int = 1,
    on_batch: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Road and vehicle layouts of ``paths`` (frame ``i`` = ``paths[i]``).

    Args:
        model: a :class:`layout.MonoLayout` (its weights, kinds and ``flip_average`` are used).
        paths: the image files, in frame order.
        batch_size: images per forward pass (>= 1).
        workers: processes (>= 1); 1 = this one. More than the batches are not started.
        on_batch: called with the number of images of each finished batch (a progress bar).

    Returns:
        ``(road, vehicle)``, each (T, N, N) float32 in [0, 1] on the model's grid (a kind the
        model lacks, and a frame whose image cannot be read, with a warning, are zeros).

    Raises:
        BevappsError: ``batch_size`` or ``workers`` < 1.
    """
    for name, v in (("batch_size", batch_size), ("workers", workers)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise BevappsError(f"{name} must be a positive integer, got {v!r}")
    road = np.zeros((len(paths), *model.grid.shape), np.float32)
    vehicle = np.zeros_like(road)
    starts = list(range(0, len(paths), batch_size))
    batches = [list(range(a, min(a + batch_size, len(paths)))) for a in starts]

    def keep(chunk: list[int], out: list) -> None:
        for i, pair in zip(chunk, out):
            if pair is not None:
                road[i], vehicle[i] = pair
        if on_batch is not None:
            on_batch(len(chunk))

    workers = min(workers, len(batches))
    if workers <= 1:
        for chunk in batches:
            keep(chunk, _predict_batch(model, [paths[i] for i in chunk], chunk))
        return road, vehicle
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_start_worker,
                             initargs=(model.checkpoint(), bool(model.flip_average))) as pool:
        futures = [(chunk, pool.submit(_worker_batch, [paths[i] for i in chunk], chunk)) for chunk in batches]
        for chunk, future in futures:
            out, messages = future.result()
            for msg in messages:
                warnings.warn(msg, stacklevel=2)
            keep(chunk, out)
    return road, vehicle
