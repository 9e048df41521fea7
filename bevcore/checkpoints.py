"""Checkpoint files of the project's networks: safe reading, strict state-dict checks, atomic writes.

* :func:`load_weights_file` reads any weights file with ``torch.load(..., map_location="cpu",
  weights_only=True)``: a file that holds pickled code is refused, with a message naming the
  file (:func:`unpickler_reason`, :func:`refused_pickle` explain why).
* :func:`check_state_dict` / :func:`load_checked` match a state dict against a module's:
  missing, mis-shaped or non-tensor entries are an error listing them; unused extras are
  returned (and logged).
* :func:`checkpoint_payload` / :func:`save_torch_atomic` write our one-file checkpoints
  (format tag, version, config, state dict) through a temporary file and a rename;
  :func:`quantise_state_dict` / :func:`dequantise_state_dict` store weights as int8.

``import bevcore`` does not import torch; this module does.
"""

from __future__ import annotations

import logging
import pickle
import re
from collections.abc import Callable, Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from bevcore.errors import InputFormatError
from bevcore.files import atomic_write, check_input_file

__all__ = [
    "INT8_STORAGE",
    "check_state_dict",
    "checkpoint_payload",
    "dequantise_state_dict",
    "load_checked",
    "load_weights_file",
    "quantise_state_dict",
    "refused_pickle",
    "save_torch_atomic",
    "unpickler_reason",
]

log = logging.getLogger(__name__)


def checkpoint_payload(fmt: str, version: int, config: Mapping[str, Any], module: nn.Module) -> dict[str, Any]:
    """The one-file checkpoint payload of a network.

    Args:
        fmt: the format tag (``"bevapps.monolayout"``).
        version: the format version.
        config: the network's config as plain data.
        module: the network.

    Returns:
        ``{"format", "format_version", "config", "state_dict"}``, the state dict on the CPU.
    """
    return {
        "format": fmt,
        "format_version": version,
        "config": dict(config),
        "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()},
    }


def save_torch_atomic(payload: Mapping[str, Any], path: str | PathLike,
                      extra: Mapping[str, Any] | None = None) -> Path:
    """``torch.save`` of ``payload`` through a temporary file in the same folder and a rename, so
    an interrupted write never leaves a truncated checkpoint (:func:`bevcore.files.atomic_write`).

    Args:
        payload: the checkpoint (see :func:`checkpoint_payload`).
        path: the output file.
        extra: more entries (plain data or tensors) merged into the payload.

    Returns:
        ``path`` as a Path.

    Raises:
        BevappsError: if ``path`` is a folder, a link or a special file, or cannot be written.
    """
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
    of the float32 size; :func:`dequantise_state_dict` inverts it (error ≤ scale / 2 per weight).

    Args:
        state: a state dict.

    Returns:
        ``{"storage": INT8_STORAGE, "values": {name: tensor}, "scales": {name: (C_out,) float32}}``.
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
    """The float32 state dict of a :func:`quantise_state_dict` result.

    Args:
        packed: what :func:`quantise_state_dict` returned.

    Returns:
        ``{name: tensor}``, the quantised weights as float32.

    Raises:
        ValueError: if ``packed`` is not an int8 state dict or an entry's scales do not match it.
    """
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


# -- reading weight files ------------------------------------------------------------------------


def load_weights_file(path: str | PathLike) -> dict[str, Any]:
    """``torch.load`` a weights file safely: CPU, ``weights_only=True``, must hold a mapping.

    Args:
        path: the weights file (a regular file; any size).

    Returns:
        Its content as a dict.

    Raises:
        InputFormatError: naming the file if it is missing, unreadable, not a PyTorch file, holds
            pickled code (refused, with :func:`unpickler_reason`) or is not a mapping.
    """
    path = Path(path)
    check_input_file(path, "weights file", max_bytes=None)  # a regular file: not a folder, FIFO, device
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if not refused_pickle(exc, path):  # garbage bytes, not a refused object
            raise InputFormatError(f"cannot read PyTorch weights (not a PyTorch file, or corrupt): "
                                   f"{unpickler_reason(exc)}", path) from None
        raise InputFormatError(
            "refused: the file holds pickled objects other than tensors and plain containers "
            f"(possibly code); it is only ever loaded with weights_only=True ({unpickler_reason(exc)})",
            path) from None
    except Exception as exc:  # corrupt zip, truncated file, not a torch file, ...
        detail = f"{type(exc).__name__}: {exc}" if str(exc) else f"{type(exc).__name__} (empty or truncated file)"
        raise InputFormatError(f"cannot read PyTorch weights: {detail}", path) from None
    if not isinstance(obj, Mapping):
        raise InputFormatError(f"expected a state dict (a mapping), found {type(obj).__name__}", path)
    return dict(obj)


def unpickler_reason(exc: Exception) -> str:
    """The informative line of a weights-only unpickling error (it is many lines long), without
    PyTorch's advice to load the file with ``weights_only=False`` (which would run its code).

    Args:
        exc: the error ``torch.load(..., weights_only=True)`` raised.

    Returns:
        One line (``"unsupported global os.system"`` …).
    """
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))
    m = re.search(r"unsupported global:? (?:GLOBAL )?([\w.]+)(?: whose module (\S+) is blocked)?", text, flags=re.I)
    if m:
        return f"unsupported global {m[1]}" + (f", module {m[2]} is blocked" if m[2] else "")
    m = re.search(r"WeightsUnpickler error:\s*(.+?)\s*(?:\n\s*\n|Check the documentation|$)", text, flags=re.S)
    if m:
        return " ".join(m[1].split())
    boilerplate = ("Weights only load failed", "Please file an issue", "Check the documentation", "In PyTorch 2.6")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith(boilerplate)]
    return lines[0] if lines else type(exc).__name__


def refused_pickle(exc: Exception, path: str | PathLike) -> bool:
    """Whether a weights-only load failed because the file holds pickled objects it refuses (code,
    classes: "unsupported global", or opcodes such as INST that only build objects), as opposed to
    bytes that are no pickle at all (a corrupt or foreign file).

    Args:
        exc: the error ``torch.load(..., weights_only=True)`` raised.
        path: the file (its pickle stream is scanned, not run).

    Returns:
        True for a refused pickle, False for garbage.
    """
    if re.search(r"unsupported global", str(exc), flags=re.I):
        return True
    import pickletools
    import zipfile

    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                name = next(n for n in z.namelist() if n.endswith("data.pkl"))
                data = z.read(name)
        else:
            data = Path(path).read_bytes()
        for _ in pickletools.genops(data):  # a well-formed pickle stream, up to its STOP
            pass
    except Exception:  # noqa: BLE001 - anything that is not a readable pickle
        return False
    return True


def load_checked(
    module: nn.Module,
    state: Mapping[str, object],
    path: str | PathLike,
    what: str,
    file_key: Callable[[str], str] | None = None,
) -> list[str]:
    """Strictly load ``state`` into ``module``; unused keys are dropped, logged and returned.

    Args:
        module: the network (or part) to load into.
        state: the state dict read from ``path``.
        path: the file, for messages.
        what: how messages name the state dict (``"official encoder"``).
        file_key: maps a module key to its name in the file (renamed, e.g. official, checkpoints).

    Returns:
        The sorted names of the unused keys.

    Raises:
        InputFormatError: as :func:`check_state_dict`.
    """
    filtered, unused = check_state_dict(module, state, path, what=what, file_key=file_key)
    module.load_state_dict(filtered, strict=True)
    if unused:
        log.info("%s: ignored %d unused key(s) of %s: %s", path, len(unused), what,
                 ", ".join(unused[:8]) + (" …" if len(unused) > 8 else ""))
    return unused


# -- state-dict checking -------------------------------------------------------------------------

_OPTIONAL_SUFFIXES = ("num_batches_tracked",)  # absent from checkpoints older than PyTorch 0.4.1


def check_state_dict(
    module: nn.Module,
    state: Mapping[str, object],
    path: str | PathLike | None,
    *,
    what: str = "checkpoint",
    file_key: Callable[[str], str] | None = None,
    refuse_unused: bool = False,
) -> tuple[dict[str, Tensor], list[str]]:
    """Match a state dict against a module's, strictly but tolerant of unused extras.

    Args:
        module: the network whose ``state_dict()`` is the reference.
        state: the state dict to check.
        path: the file it came from, for messages (None: none).
        what: how messages name it.
        file_key: maps a module key to the name it has in the file (for messages about renamed,
            e.g. official, checkpoints).
        refuse_unused: keys the module does not have are a mismatch too, listed with the other
            problems, instead of extras that are dropped.

    Returns:
        ``(filtered, unused)``: the entries the module expects (plus zero-filled optional
        ``num_batches_tracked`` buffers where the file has none) and the sorted names of the extra
        keys that were dropped (none with ``refuse_unused``).

    Raises:
        InputFormatError: naming ``path`` and listing every missing, mis-shaped or non-tensor key
            (and every unknown key with ``refuse_unused``), or every key holding a non-finite
            (NaN, ±inf) value.
    """
    name = file_key or (lambda k: k)
    expected = module.state_dict()
    filtered: dict[str, Tensor] = {}
    missing, misshaped, not_tensor, non_finite = [], [], [], []
    for key, ref in expected.items():
        if key not in state:
            if key.endswith(_OPTIONAL_SUFFIXES):
                filtered[key] = torch.zeros_like(ref)
            else:
                missing.append(name(key))
            continue
        value = state[key]
        if not isinstance(value, Tensor):
            not_tensor.append(f"{name(key)} ({type(value).__name__})")
        elif tuple(value.shape) != tuple(ref.shape):
            misshaped.append(f"{name(key)}: file {tuple(value.shape)}, expected {tuple(ref.shape)}")
        else:
            filtered[key] = value
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                non_finite.append(name(key))
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {_listing(missing)}")
    if misshaped:
        problems.append(f"{len(misshaped)} mis-shaped key(s): {_listing(misshaped)}")
    if not_tensor:
        problems.append(f"{len(not_tensor)} non-tensor value(s): {_listing(not_tensor)}")
    unused = sorted(name(k) for k in state if k not in expected)
    if refuse_unused and unused:
        problems.append(f"{len(unused)} unknown key(s): {_listing(unused)}")
    if problems:
        raise InputFormatError(f"{what} does not match the model: " + "; ".join(problems), path)
    if non_finite:
        raise InputFormatError(f"{what} holds non-finite weights (NaN or inf; a diverged or damaged file) in "
                               f"{len(non_finite)} key(s): {_listing(non_finite, 4)}", path)
    return filtered, unused


def _listing(items: list[str], limit: int = 12) -> str:
    shown = ", ".join(items[:limit])
    return shown if len(items) <= limit else f"{shown}, … (+{len(items) - limit} more)"
