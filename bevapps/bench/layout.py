"""Throughput of MonoLayout and of its bare ResNet-18 trunk (not a test), in images per second.

``bench_layout()`` times ``MonoLayout.logits`` (encoder + decoders, random weights) and the
ResNet-18 trunk alone (``forward_features`` to ``layer4``) on the same input, at each size:
CPU fp32 always; on CUDA, when available, fp32, fp16, bf16 and fp16 with ``torch.compile``.
The paper's figure is 32 fps at 512² on a GTX 1080 Ti.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from bevcore.errors import BevappsError
from layout.model_config import MonoLayoutConfig, check_input_size, parse_kinds
from layout.network.blocks import INPUT_MEAN, INPUT_STD
from layout.network.monolayout import MonoLayout

__all__ = ["BenchResult", "bench_layout", "format_bench"]

_DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


@dataclass(frozen=True)
class BenchResult:
    """One timed configuration: what ran, where, and how fast.

    images_per_s / ms_per_batch: wall clock. cpu_ms_per_batch: CPU time of this process
    (all its threads) per batch — on a shared, busy machine the wall-clock rate understates
    the speed, and ``batch_size / (cpu_ms_per_batch / 1000 / threads)`` is a rough
    uncontended estimate for CPU runs.
    """

    network: str  # "monolayout-vehicle", "monolayout-road+vehicle", "resnet18-trunk"
    device: str
    dtype: str
    compiled: bool
    size_px: int
    batch_size: int
    iterations: int
    images_per_s: float
    ms_per_batch: float
    cpu_ms_per_batch: float
    threads: int

    def to_dict(self) -> dict:
        return asdict(self)


def _time(fn: Callable[[], object], device: torch.device, warmup: int, iterations: int, min_seconds: float
          ) -> tuple[int, float, float]:
    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(warmup):
        fn()
    sync()
    n, start, cpu_start = 0, time.perf_counter(), time.process_time()
    while n < iterations or time.perf_counter() - start < min_seconds:
        fn()
        n += 1
        if n >= 50 * max(iterations, 1):
            break
    sync()
    return n, time.perf_counter() - start, time.process_time() - cpu_start


def _bench_size(size: int, kinds_t: tuple[str, ...], name: str, batch_sizes: list[int], use_gpu: bool,
                gpu_dtypes: Sequence[str], gpu_compile: bool, warmup: int, iterations: int,
                min_seconds: float) -> list[BenchResult]:
    """The runs of :func:`bench_layout` at one input size (arguments validated there)."""
    results: list[BenchResult] = []
    torch.manual_seed(0)
    model = MonoLayout(MonoLayoutConfig(kinds=kinds_t, input_height_px=size, input_width_px=size)).eval()
    runs = [(torch.device("cpu"), "fp32", False)]
    if use_gpu:
        runs += [(torch.device("cuda"), d, False) for d in gpu_dtypes]
        if gpu_compile:
            runs.append((torch.device("cuda"), "fp16" if "fp16" in gpu_dtypes else "fp32", True))
    for device, dtype_name, compiled in runs:
        dtype = _DTYPES[dtype_name]
        model.optimise_for_inference(device=device, dtype=dtype, compile=compiled)
        trunk = model.encoder.trunk

        def trunk_fn(x: Tensor) -> Tensor:  # the trunk as the full model runs it (channels-last)
            x = ((x - INPUT_MEAN) / INPUT_STD).contiguous(memory_format=torch.channels_last)
            return trunk.forward_features(x)

        trunk_run = torch.compile(trunk_fn) if compiled else trunk_fn
        for bs in batch_sizes:
            x = torch.rand(bs, 3, size, size, device=device).to(dtype)
            for label, fn in ((name, model.logits), ("resnet18-trunk", trunk_run)):
                with torch.inference_mode():
                    n, seconds, cpu_seconds = _time(functools.partial(fn, x), device, warmup, iterations,
                                                    min_seconds)
                results.append(BenchResult(label, str(device), dtype_name, compiled, size, bs, n,
                                           n * bs / seconds, 1000 * seconds / n, 1000 * cpu_seconds / n,
                                           torch.get_num_threads()))
    return results


def bench_layout(
    sizes_px: Sequence[int] = (512,),
    *,
    batch_size: int | Sequence[int] = 1,
    kinds: str | Sequence[str] = "vehicle",
    warmup: int = 2,
    iterations: int = 10,
    min_seconds: float = 0.0,
    gpu: bool | None = None,
    gpu_dtypes: Sequence[str] = ("fp32", "fp16", "bf16"),
    gpu_compile: bool = True,
    threads: int | None = None,
) -> list[BenchResult]:
    """Time MonoLayout and its trunk → a list of :class:`BenchResult`.

    Random weights (seeded), subnormal floats flushed to zero while it runs; torch's thread
    count is restored afterwards.

    Args:
        sizes_px: square input sides, pixels (multiples of 128).
        batch_size: one or several batch sizes (images per call).
        kinds: the MonoLayout decoders (``"road"``, ``"vehicle"``, ``"road+vehicle"`` or a sequence).
        warmup: untimed calls before each timing.
        iterations: timed calls, at least.
        min_seconds: keeps timing (up to 50 × ``iterations`` calls) until that much wall-clock
            time, seconds, has passed.
        gpu: time on CUDA too; None = when CUDA is available.
        gpu_dtypes: the CUDA precisions (``"fp32"``, ``"fp16"``, ``"bf16"``).
        gpu_compile: also time fp16 (fp32 without fp16) with ``torch.compile`` on CUDA.
        threads: CPU threads (``torch.set_num_threads``), None = torch's default.

    Returns:
        One :class:`BenchResult` per size, device/dtype run, batch size and network (the
        MonoLayout, then its trunk).

    Raises:
        BevappsError: a batch size or ``iterations`` < 1, ``warmup`` < 0, an unknown dtype or kind, a
            bad size, or ``gpu=True`` without CUDA.
    """
    kinds_t = parse_kinds(kinds)
    batch_sizes = [batch_size] if isinstance(batch_size, int) else list(batch_size)
    if not batch_sizes or min(batch_sizes) < 1 or iterations < 1 or warmup < 0:
        raise BevappsError("batch_size and iterations must be >= 1, warmup >= 0")
    bad = [d for d in gpu_dtypes if d not in _DTYPES]
    if bad:
        raise BevappsError(f"unknown dtype(s) {bad}; valid: {', '.join(_DTYPES)}")
    for s in sizes_px:
        check_input_size(s, s, "bench size")
    use_gpu = torch.cuda.is_available() if gpu is None else gpu
    if use_gpu and not torch.cuda.is_available():
        raise BevappsError("GPU benchmark requested but CUDA is not available")
    name = "monolayout-" + "+".join(kinds_t)
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    # Random weights can push activations into subnormal floats, which CPUs compute up to 10x
    # slower: seed the weights and flush subnormals to zero, as inference on the CPU should.
    flush = torch.set_flush_denormal(True)
    results: list[BenchResult] = []
    try:
        for size in sizes_px:
            results += _bench_size(size, kinds_t, name, batch_sizes, use_gpu, gpu_dtypes, gpu_compile,
                                   warmup, iterations, min_seconds)
    finally:
        torch.set_num_threads(old_threads)
        if flush:
            torch.set_flush_denormal(False)
    return results


def format_bench(results: Sequence[BenchResult]) -> str:
    """A plain-text table of results, one line each under a header and a rule.

    Args:
        results: the rows of :func:`bench_layout`.

    Returns:
        The table (network, device, dtype, compiled, size, batch, images/s, ms/batch, CPU
        ms/batch, threads), no trailing newline.
    """
    head = f"{'network':<26} {'device':<7} {'dtype':<5} {'compiled':<8} {'size':>5} {'batch':>5} " \
           f"{'images/s':>9} {'ms/batch':>9} {'CPU ms/batch':>12} {'threads':>7}"
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(f"{r.network:<26} {r.device:<7} {r.dtype:<5} {str(r.compiled):<8} {r.size_px:>5} "
                     f"{r.batch_size:>5} {r.images_per_s:>9.2f} {r.ms_per_batch:>9.1f} "
                     f"{r.cpu_ms_per_batch:>12.1f} {r.threads:>7}")
    return "\n".join(lines)
