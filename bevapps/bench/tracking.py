"""Throughput of the tracking stage (not a test): frames per second on this machine.

:func:`bench_tracking` times the tracking stage on the rasterised occupancy of real KITTI
sequences, on one CPU core (the process is pinned to one core where the OS allows it):
blob extraction alone, blobs + association (the paper's greedy IoU and the Hungarian
variant), and blobs + association + constant-velocity Kalman filter + ego-motion warping
(the ``default`` preset). Wall-clock and CPU-time rates are both reported: on a busy
machine the CPU-time rate is the one to compare.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np

from bevapps.sequence_source import SequenceSource
from bevapps.sources import RasterConfig, rasterise_sequence
from bevapps.tracking_run import RUN_PRESETS, ego_motions
from layout.grid import BevGrid
from tracking import BlobTracker, TrackerConfig, extract_blobs

__all__ = ["BenchRow", "bench_tracking", "format_rows", "pin_to_one_core", "tracking_ratio"]


@dataclass(frozen=True)
class BenchRow:
    """One tracking-stage timing of :func:`bench_tracking`.

    stage: ``"tracking"``; what: the variant timed; frames: frames summed over the
    sequences; frames_per_s: wall clock; frames_per_cpu_s: per second of process CPU time (the
    rate to compare on a busy machine); notes: sequences, source and grid size.
    """

    stage: str
    what: str
    frames: int
    frames_per_s: float  # wall clock
    frames_per_cpu_s: float  # process CPU time
    notes: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


@contextlib.contextmanager
def pin_to_one_core():
    """Pin this process to one CPU core (Linux) and OpenCV to one thread for the ``with``
    block; yields a note saying what was done."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    if not hasattr(os, "sched_setaffinity"):
        try:
            yield "OpenCV on 1 thread; not pinned (no sched_setaffinity)"
        finally:
            cv2.setNumThreads(threads)
        return
    before = os.sched_getaffinity(0)
    core = max(before)
    os.sched_setaffinity(0, {core})
    try:
        yield f"pinned to core {core}, OpenCV on 1 thread"
    finally:
        os.sched_setaffinity(0, before)
        cv2.setNumThreads(threads)


def _timed(fn) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def bench_tracking(
    dataset: SequenceSource,
    seqs: list[str],
    source: str = "labels",
    repeat: int = 3,
    grid: BevGrid | None = None,
) -> list[BenchRow]:
    """Frames/s of the tracking stage on ``seqs``' rasterised ``source`` (best of ``repeat``).

    The variants take turns, one sequence at a time (round-robin), and each keeps its best
    time per sequence: on a busy machine every variant then sees the same conditions, and
    the ratios between rows (see :func:`tracking_ratio`) are meaningful.

    Args:
        dataset: the KITTI-format tracking dataset holding ``seqs``.
        seqs: sequence ids (``"0003"``).
        source: raster source, as ``bevapps track --source`` (``"labels"`` …), rasterised with
            ``min_score=0``.
        repeat: rounds over all variants and sequences.
        grid: the BEV grid; default ``BevGrid()``.

    Returns:
        One :class:`BenchRow` per variant (blobs only ×2, greedy IoU, Hungarian IoU, default
        preset), frames/s wall clock and per process CPU second, summed over ``seqs``.
    """
    grid = grid or BevGrid()
    raster_cfg = RasterConfig(min_score=0.0)
    rasters = [rasterise_sequence(dataset, s, source, grid, raster_cfg).vehicle for s in seqs]
    poses = [ego_motions(dataset.poses(s)) for s in seqs]
    frames = sum(len(v) for v in rasters)
    default = RUN_PRESETS["default"].tracker
    paper = RUN_PRESETS["paper"].tracker
    variants: list[tuple[str, TrackerConfig | None, object, bool]] = [
        (BLOBS_ONLY, None, paper.blobs, False),
        ("blobs only, the default preset's blob settings", None, default.blobs, False),
        ("blobs + greedy IoU (paper preset)", paper, paper.blobs, False),
        ("blobs + Hungarian IoU", replace(paper, association="hungarian-iou"), paper.blobs, False),
        (DEFAULT_PRESET, default, default.blobs, True),
    ]

    def run(cfg, blob_cfg, use_poses, vehicle, pose) -> None:
        tracker = BlobTracker(cfg, grid) if cfg is not None else None
        for t in range(len(vehicle)):
            dets = extract_blobs(vehicle[t], grid, blob_cfg, frame=t)
            if tracker is not None:
                tracker.update(dets, pose[t] if use_poses and pose is not None else None)

    best = np.full((len(variants), len(seqs), 2), np.inf)  # (wall, cpu) per variant and sequence
    for _ in range(repeat):
        for j, (vehicle, pose) in enumerate(zip(rasters, poses)):
            for i, (_, cfg, blob_cfg, use_poses) in enumerate(variants):
                wall, cpu = _timed(lambda: run(cfg, blob_cfg, use_poses, vehicle, pose))
                best[i, j] = np.minimum(best[i, j], (wall, cpu))
    rows = []
    for (what, *_), b in zip(variants, best):
        wall, cpu = b.sum(axis=0)
        rows.append(BenchRow("tracking", what, frames, frames / wall, frames / max(cpu, 1e-9),
                             f"{len(seqs)} sequences, {source}, {grid.size}² grid"))
    return rows


BLOBS_ONLY = "blobs only (connected components + footprints)"
DEFAULT_PRESET = "blobs + Hungarian IoU + Kalman + ego motion (default preset)"


def tracking_ratio(rows: list[BenchRow]) -> tuple[float, float]:
    """(wall, CPU) frames/s of the default preset as a fraction of blob extraction alone.

    Args:
        rows: the rows of :func:`bench_tracking` (must hold the blobs-only and default-preset
            rows).

    Returns:
        ``(wall ratio, CPU ratio)``, each default-preset rate / blobs-only rate.

    Raises:
        KeyError: ``rows`` lack the blobs-only or the default-preset row.
    """
    by = {r.what: r for r in rows}
    blobs, default = by[BLOBS_ONLY], by[DEFAULT_PRESET]
    return default.frames_per_s / blobs.frames_per_s, default.frames_per_cpu_s / blobs.frames_per_cpu_s


def format_rows(rows: list[BenchRow]) -> str:
    """The rows of :func:`bench_tracking` as a plain-text table under a header.

    Args:
        rows: the rows to print (at least one).

    Returns:
        The table (stage, what, frames, frames/s, frames/CPU-s), no trailing newline.
    """
    width = max(len(r.what) for r in rows)
    lines = [f"{'stage':10s} {'what':{width}s} {'frames':>7s} {'frames/s':>9s} {'frames/CPU-s':>12s}"]
    for r in rows:
        lines.append(f"{r.stage:10s} {r.what:{width}s} {r.frames:7d} {r.frames_per_s:9.0f} {r.frames_per_cpu_s:12.0f}")
    return "\n".join(lines)
