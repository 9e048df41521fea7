"""Throughput of the forecaster (not a test): batched roll-outs, and the online ``forecast`` pipeline.

Figures and how to read them: docs/forecasting.md ("Speed").
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from bevapps.sequence_source import SequenceSource
from layout.grid import BevGrid

__all__ = ["ForecastBenchRow", "OnlineForecastRow", "bench_forecast", "bench_forecast_online",
           "format_forecast_rows", "format_online_row"]


@dataclass(frozen=True)
class ForecastBenchRow:
    """One forecaster timing: ``targets`` pre-conditioned on ``history_frames`` frames and
    rolled out ``steps`` steps in one batched call (best of ``repeat``)."""

    device: str
    targets: int
    threads: int
    ms_per_call: float  # wall clock, best of repeat
    targets_per_s: float
    ms_per_call_median: float
    notes: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def _forecast_inputs(targets: int, history_frames: int, grid: BevGrid, seed: int = 0) -> np.ndarray:
    """(B, H, 5, N, N) adapter channels of a plausible scene: each target's Gaussian heatmap
    moving forward, four other cars in the vehicles channel, the rest empty."""
    from forecast.inputs.adapter import gaussian_heatmaps
    from layout.raster import rasterise_boxes

    rng = np.random.default_rng(seed)
    n = grid.size
    x = np.zeros((targets, history_frames, 5, n, n), np.float32)
    start = np.stack([rng.uniform(-8, 8, targets), rng.uniform(8, 25, targets)], axis=1)
    step = np.stack([rng.uniform(-0.05, 0.05, targets), rng.uniform(0.2, 0.8, targets)], axis=1)
    centres = start[:, None] + np.arange(history_frames)[None, :, None] * step[:, None]
    x[:, :, 0] = gaussian_heatmaps(centres, grid, 1.0)
    others = np.stack([rng.uniform(-15, 15, 4), rng.uniform(5, 35, 4)], axis=1)
    occ = rasterise_boxes(others, np.tile([[4.2, 1.8]], (4, 1)), np.full(4, -np.pi / 2), grid).occupancy
    x[:, :, 4] = occ.astype(np.float32)
    return x


def bench_forecast(
    targets: tuple[int, ...] = (1, 8),
    repeat: int = 10,
    threads: int = 2,
    devices: tuple[str, ...] | None = None,
    history_frames: int = 10,
    steps: int = 30,
    model=None,
) -> list[ForecastBenchRow]:
    """Time the forecaster's pre-conditioning and roll-out for each batch size in ``targets``.

    One call pre-conditions on ``history_frames`` frames (1 s) and rolls out ``steps`` steps
    (3 s), on synthetic adapter inputs; on CPU with ``threads`` torch threads, and on CUDA when
    available. One warm-up call per row first; the torch thread count is restored afterwards.

    Args:
        targets: batch sizes (targets per call) to time, one row each per device.
        repeat: timed calls per row (>= 1); the row keeps the best and the median.
        threads: torch CPU threads during the benchmark.
        devices: torch devices (``"cpu"``, ``"cuda"`` …); default cpu, plus cuda if present.
        history_frames: frames of history each call pre-conditions on.
        steps: roll-out steps per call (0.1 s each).
        model: a ``ConvLSTMENet`` to time; default the packaged pretrained one.

    Returns:
        One :class:`ForecastBenchRow` per (device, batch size), ms per call wall clock.

    Raises:
        ValueError: ``repeat`` < 1.
    """
    import torch

    from forecast.network.model import ConvLSTMENet

    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    if devices is None:
        devices = ("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)
    base = model if model is not None else ConvLSTMENet.pretrained()
    old_threads = torch.get_num_threads()
    torch.set_flush_denormal(True)  # as the commands run it (subnormals carry nothing here)
    rows = []
    try:
        torch.set_num_threads(threads)
        for device in devices:
            m = base.to(device).eval()
            sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
            for b in targets:
                x = torch.from_numpy(_forecast_inputs(b, history_frames, m.grid)).to(device)
                with torch.inference_mode():
                    m.forecast(x, steps)
                    sync()
                    times = []
                    for _ in range(repeat):
                        t0 = time.perf_counter()
                        m.forecast(x, steps)
                        sync()
                        times.append(time.perf_counter() - t0)
                best = min(times)
                name = torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu"
                rows.append(ForecastBenchRow(device, b, threads if device == "cpu" else 0, 1e3 * best, b / best,
                                             1e3 * float(np.median(times)),
                                             f"{name}; {history_frames} + {steps} steps, best of {repeat}"))
    finally:
        torch.set_num_threads(old_threads)
        base.to("cpu")
    return rows


def format_forecast_rows(rows: list[ForecastBenchRow]) -> str:
    """The rows of :func:`bench_forecast` as a plain-text table, one line per row under a header.

    Args:
        rows: the timings to print.

    Returns:
        The table (device, targets, threads, ms/call best and median, targets/s, notes), no
        trailing newline.
    """
    lines = [f"{'device':8s} {'targets':>7s} {'threads':>7s} {'ms/call':>9s} {'median':>9s} {'targets/s':>10s}  notes"]
    for r in rows:
        lines.append(f"{r.device:8s} {r.targets:7d} {r.threads or '-':>7} {r.ms_per_call:9.1f} "
                     f"{r.ms_per_call_median:9.1f} {r.targets_per_s:10.1f}  {r.notes}")
    return "\n".join(lines)


@dataclass(frozen=True)
class OnlineForecastRow:
    """The online loop of ``bevapps forecast`` (tracking + adapter + forecaster, every eligible
    target at every ``every``-th frame) on one real sequence: wall-clock frames/s, frames per
    second of process CPU time (what an otherwise idle core would give), ms per batched
    forecaster call, and the 1-minute load average before and after (other jobs)."""

    sequence: str
    source: str
    method: str
    every: int
    threads: int
    frames: int
    forecasts: int
    model_calls: int
    frames_per_s: float
    frames_per_cpu_s: float
    ms_per_call: float
    load_before: float
    load_after: float

    def to_dict(self) -> dict:
        return asdict(self)


def bench_forecast_online(dataset: SequenceSource, seq: str, source: str = "labels", method: str = "model",
                          every: int = 1, threads: int = 1, checkpoint=None, repeat: int = 1) -> OnlineForecastRow:
    """Time :func:`bevapps.forecasting.run.forecast_sequence` on ``seq`` (nothing written).

    Best of ``repeat`` runs by wall time; see :class:`OnlineForecastRow` for the figures. The
    torch thread count is restored afterwards.

    Args:
        dataset: the KITTI-format tracking dataset holding ``seq``.
        seq: sequence id (``"0003"``).
        source: where the layouts come from (``"labels"`` …, as ``bevapps forecast --source``).
        method: forecaster name for :func:`~bevapps.forecasting.run.make_forecaster` (``"model"`` …).
        every: forecast every ``every``-th frame (>= 1).
        threads: torch CPU threads during the runs.
        checkpoint: forecaster checkpoint path; None for the packaged weights.
        repeat: runs to take the best of (values < 1 count as 1).

    Returns:
        The :class:`OnlineForecastRow` of the fastest run (frames/s, frames/CPU-s, ms per
        forecaster call, 1-minute load averages before and after).
    """
    import torch

    from bevapps.forecasting.run import ForecastRunConfig, forecast_sequence, make_forecaster

    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    try:
        forecaster = make_forecaster(method, checkpoint)
        run = ForecastRunConfig(history_frames=forecaster.history_frames, every=every)
        load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        best = None
        for _ in range(max(1, repeat)):
            c0 = time.process_time()
            r = forecast_sequence(dataset, seq, source, forecaster, run=run)
            cpu = time.process_time() - c0
            if best is None or r.seconds < best[0].seconds:
                best = (r, cpu)
        load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    finally:
        torch.set_num_threads(old)
    r, cpu = best
    return OnlineForecastRow(seq, source, method, every, threads, r.num_frames, len(r.forecasts), r.model_calls,
                             r.frames_per_s, r.num_frames / max(cpu, 1e-9),
                             1e3 * r.forecast_seconds / max(r.model_calls, 1), load0, load1)


def format_online_row(r: OnlineForecastRow) -> str:
    """One line of text for an :class:`OnlineForecastRow`.

    Args:
        r: the row from :func:`bench_forecast_online`.

    Returns:
        ``"online <seq> (<source>, <method>, --every N, T thread(s)): …"`` with frames, forecasts,
        calls, ms/call, frames/s wall, frames/CPU-s and the load averages.
    """
    return (f"online {r.sequence} ({r.source}, {r.method}, --every {r.every}, {r.threads} thread(s)): "
            f"{r.frames} frames, {r.forecasts} forecasts in {r.model_calls} calls, {r.ms_per_call:.1f} ms/call; "
            f"{r.frames_per_s:.1f} frames/s wall, {r.frames_per_cpu_s:.1f} frames/CPU-s "
            f"(load average {r.load_before:.1f} → {r.load_after:.1f})")
