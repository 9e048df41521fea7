"""Arguments shared by several sub-commands, and their checks."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path

from bevapps.kitti import SOURCES, KittiTracking, normalise_sequence, sample_root
from bevcore.errors import BevappsError
from bevcore.files import check_output_dir, check_output_file


def add_kitti_args(p: argparse.ArgumentParser, source: bool = True) -> None:
    p.add_argument(
        "--kitti-root",
        type=Path,
        default=None,
        help="KITTI tracking root (label_02/, calib/ … or training/…); default: the bundled sample",
    )
    p.add_argument(
        "--seq",
        action="append",
        default=None,
        metavar="NNNN",
        help="sequence to process; repeat for several; default: every sequence of the root",
    )
    if source:
        p.add_argument("--source", choices=SOURCES, default="labels", help="objects to use (default: labels)")


def open_dataset(args: argparse.Namespace) -> tuple[KittiTracking, list[str]]:
    root = args.kitti_root if args.kitti_root is not None else sample_root()
    dataset = KittiTracking(root)
    available = dataset.sequences()
    if args.seq:
        seqs = unique_sequences(args.seq)
        missing = [s for s in seqs if s not in available]
        if missing:
            raise BevappsError(
                f"--seq {', '.join(missing)} not in {dataset.base}; available: {', '.join(available) or 'none'}"
            )
    else:
        seqs = available
    return dataset, seqs


def check_outputs(args: argparse.Namespace, out: str | None = None, out_suffix: str | None = None) -> None:
    """Check a command's outputs before it does any work (:mod:`bevcore.files`): ``--out`` as a
    folder (``out="dir"``) or a file (``out="file"``, with ``out_suffix``), and ``--json`` and
    ``--rrd`` files when given. Raises naming the option and the path."""
    value = getattr(args, "out", None)
    if out == "dir" and value is not None:
        check_output_dir(value, "--out")
    elif out == "file" and value is not None:
        check_output_file(value, "--out", suffix=out_suffix)
    if getattr(args, "json", None) is not None:
        check_output_file(args.json, "--json")
    if getattr(args, "rrd", None) is not None:
        check_output_file(args.rrd, "--rrd", suffix=".rrd")


def unique_sequences(given: list[str], flag: str = "--seq") -> list[str]:
    """Normalised sequence names; one given twice (``0`` and ``0000``) is an error, as both would
    write the same output file."""
    seen: dict[str, str] = {}
    for s in given:
        n = normalise_sequence(s)
        if n in seen:
            raise BevappsError(f"{flag} {n} given twice ({seen[n]!r} and {s!r}): both would write the same output")
        seen[n] = s
    return list(seen)


# -- argument values: one place for their ranges and why ------------------------------------------


def cpu_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           allow_inf: bool = False, why: str = "") -> Callable[[str], float]:
    """argparse ``type=``: a float, never NaN, finite unless ``allow_inf``, in ``[lo, hi]``
    (``(lo, hi]`` with ``lo_open``)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if lo_open else '>='} {lo:g}, got {text}"
                                             + (f" ({why})" if why else ""))
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be at most {hi:g}, got {text}" + (f" ({why})" if why else ""))
        return v

    parse.__name__ = "number"
    return parse


def count(lo: int = 1, hi: int | Callable[[], int] | None = None, why: str = "") -> Callable[[str], int]:
    """argparse ``type=``: an integer in ``[lo, hi]``; ``hi`` (a value or a function of the machine)
    comes with ``why``, the reason for the bound, which the error states."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be at least {lo}, got {v}")
        top = hi() if callable(hi) else hi
        if top is not None and v > top:
            raise argparse.ArgumentTypeError(f"must be at most {top}, got {v}" + (f": {why}" if why else ""))
        return v

    parse.__name__ = "integer"
    return parse


#: ``--threads``: no more than the cores this process may use (more only compete for them; a huge
#: value makes torch start that many threads and run out of memory).
THREADS = count(1, cpu_cores, "the CPU cores this process may use (more threads only compete for them)")
#: ``--workers``: processes of one thread each, no more than the cores this process may use
WORKERS = count(1, cpu_cores, "the CPU cores this process may use (more processes only compete for them)")
#: ``--batch-size`` of the networks
BATCH_SIZE = count(1, 4096, "a larger batch does not fit in memory at the networks' input sizes")
#: ``--grid-size``: see :data:`layout.grid.MAX_GRID_SIZE`
GRID_SIZE = count(1, 4096, "cells per side (layout.grid.MAX_GRID_SIZE): 4096 cells over 40 m are 1 cm cells, "
                           "finer than any layout network predicts (MonoLayout: 128 or 256)")
#: ``--seed`` / ``--noise-seed``
SEED = count(0, 2**63 - 1, "seeds are 64-bit")
#: ``--repeat``, ``--iterations`` … of the benchmarks
REPEATS = count(1, 10_000, "a benchmark needs a few repeats, not days of them")
#: a frame rate in Hz
RATE_HZ = number(0, 1000, lo_open=True, why="a frame rate in Hz")
#: a distance in metres that must be positive (gates, thresholds)
POSITIVE_M = number(0, 1000, lo_open=True, why="metres")


def torch_device(name: str, flag: str = "--device"):
    """``torch.device(name)`` for a device this machine has; anything else (an unknown name, CUDA
    without a GPU or a CUDA build, a GPU index past the last, MPS off a Mac) is an error naming
    ``flag``. Imports torch."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, ValueError, TypeError):
        raise BevappsError(f"{flag} {name!r}: not a device; expected cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "this PyTorch has no CUDA support" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise BevappsError(f"{flag} {name!r}: CUDA is not available ({why}); use --device cpu")
        n = torch.cuda.device_count()
        if device.index is not None and device.index >= n:
            raise BevappsError(f"{flag} {name!r}: this machine has {n} CUDA device(s), cuda:0 … cuda:{n - 1}")
    elif device.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise BevappsError(f"{flag} {name!r}: Apple MPS is not available on this machine; use --device cpu")
    elif device.type != "cpu":
        raise BevappsError(f"{flag} {name!r}: device type {device.type!r} is not supported; use cpu, cuda or cuda:N")
    return device


WEIGHTS_HELP = ("official MonoLayout weights folder or bevapps checkpoint (.pt); default: the packaged "
                "road+vehicle model trained on synthetic renders (layout/weights/MODEL_CARD.md)")


FLIP_AVERAGE_HELP = ("average each layout with that of the mirrored image (test-time flip, twice the layout "
                     "network's time; layout.network.flip_average); default: on for the packaged model, which was "
                     "trained on mirrored images too, off for --weights")


def load_layout_model(weights: Path | None, kind: str | None = None, device: str = "cpu",
                      flip_average: bool | None = None):
    """The MonoLayout of ``--weights``, or the packaged one (:meth:`layout.MonoLayout.pretrained`),
    in eval mode with the fused inference decoders (:meth:`layout.MonoLayout.optimise_for_inference`),
    averaging with the mirror image's layouts if ``flip_average`` (``--flip-average``; None: for the
    packaged model only, which was trained on mirrored images)."""
    from layout import MonoLayout
    from layout.model_config import parse_kinds

    if weights is None:
        model = MonoLayout.pretrained(device=device)
        missing = [k for k in parse_kinds(kind) or () if k not in model.kinds]
        if missing:
            raise BevappsError(f"the packaged model predicts {'+'.join(model.kinds)}, not {'+'.join(missing)}")
    else:
        model = MonoLayout.from_weights(weights, kind, device=device)
    model.flip_average = weights is None if flip_average is None else flip_average
    return model.optimise_for_inference()
