"""The official MonoLayout weight files (``manila95/monolayout``): their key names, reading an
official folder into our modules and writing one.

An official folder holds ``encoder.pth`` (``resnet_encoder.encoder.*``, ``conv1.conv.*``,
``conv2.conv.*`` and integer ``height`` / ``width`` entries) and ``decoder.pth`` — or
``static_decoder.pth`` / ``dynamic_decoder.pth`` — (``decoder.0.*`` … ``decoder.25.conv.*``);
``discriminator.pth`` holds ``main.*``. Our module names are our own; the ``_to_official_*`` /
``_from_official_*`` functions map between the two. Every file is read with
:func:`bevcore.checkpoints.load_weights_file` (``weights_only=True``).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from os import PathLike
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import Tensor

from bevcore.checkpoints import load_checked, load_weights_file
from bevcore.errors import BevappsError, InputFormatError
from layout.network.blocks import PatchDiscriminator
from layout.model_config import KINDS, MonoLayoutConfig, parse_kinds


__all__ = ["OFFICIAL_KIND_NAMES", "load_official_discriminator", "load_official_folder",
           "official_state_dicts", "save_official"]

OFFICIAL_KIND_NAMES = {"road": "static", "vehicle": "dynamic"}

#: A :class:`~layout.network.monolayout.MonoLayout` (typed by its base so that this module, which
#: MonoLayout's checkpoint methods call, does not import it back).
Model = TypeVar("Model", bound=torch.nn.Module)

_DECODER_PARTS = {"conv1": 0, "bn1": 1, "conv2": 3, "bn2": 4}  # official index within a stage of 5
_DECODER_STAGE_RE = re.compile(r"stages\.(\d+)\.(conv1|bn1|conv2|bn2)\.(.+)")
_OFFICIAL_DECODER_RE = re.compile(r"decoder\.(\d+)\.(.+)")
_OFFICIAL_HEAD_INDEX = 25


def _to_official_encoder_key(key: str) -> str:
    return "resnet_encoder.encoder." + key[len("trunk."):] if key.startswith("trunk.") else key


def _from_official_encoder_key(key: str) -> str:
    prefix = "resnet_encoder.encoder."
    return "trunk." + key[len(prefix):] if key.startswith(prefix) else key


def _to_official_decoder_key(key: str) -> str:
    m = _DECODER_STAGE_RE.fullmatch(key)
    if m:
        return f"decoder.{5 * int(m[1]) + _DECODER_PARTS[m[2]]}.{m[3]}"
    if key.startswith("head."):
        return f"decoder.{_OFFICIAL_HEAD_INDEX}.{key[len('head.'):]}"
    return key


def _from_official_decoder_key(key: str) -> str:
    m = _OFFICIAL_DECODER_RE.fullmatch(key)
    if not m:
        return key  # e.g. conv_mu.* of old checkpoints: stays unknown, then filtered
    index, rest = int(m[1]), m[2]
    if index == _OFFICIAL_HEAD_INDEX:
        return f"head.{rest}"
    stage, part = divmod(index, 5)
    names = {v: k for k, v in _DECODER_PARTS.items()}
    if stage < 5 and part in names:
        return f"stages.{stage}.{names[part]}.{rest}"
    return key


def _renamed(state: Mapping[str, Any], rename: Callable[[str], str]) -> dict[str, Any]:
    return {rename(k): v for k, v in state.items()}


def _integer_entry(state: dict[str, Any], key: str, path: Path) -> int:
    if key not in state:
        raise InputFormatError(f"missing the integer '{key}' entry (the input size the model was "
                               "trained at) that official encoder.pth files carry", path)
    v = state.pop(key)
    if isinstance(v, Tensor) and v.numel() == 1 and not v.is_floating_point():
        v = int(v.item())
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputFormatError(f"'{key}' must be an integer, found {type(v).__name__} {v!r}", path)
    return v


def load_official_discriminator(path: str | PathLike) -> PatchDiscriminator:
    """A :class:`PatchDiscriminator` from an official ``discriminator.pth`` (``main.*`` keys).

    Args:
        path: the official ``discriminator.pth`` file.

    Returns:
        A new :class:`PatchDiscriminator` (training mode, CPU) holding the file's weights.

    Raises:
        InputFormatError: naming the file if it cannot be loaded safely (see
            :func:`bevcore.checkpoints.load_weights_file`), or has missing or mis-shaped keys.
    """
    disc = PatchDiscriminator()
    load_checked(disc, load_weights_file(path), path, "discriminator")
    return disc


def load_official_folder(build: Callable[[MonoLayoutConfig], Model], folder: str | PathLike,
                         kind: str | Sequence[str] | None = None, *, range_m: float = 40.0) -> Model:
    """Read an official MonoLayout weights folder into a new model (see
    :meth:`layout.network.monolayout.MonoLayout.from_official`, which calls this with ``build=MonoLayout``).

    Args:
        build: makes the (untrained) model of a config.
        folder: the official folder.
        kind: ``"road"`` / ``"vehicle"`` for a ``decoder.pth`` (the file does not say which),
            or the kinds to load of a road+vehicle folder (None: all present).
        range_m: side of the square the layouts cover, metres.

    Returns:
        The model (training mode, CPU), with ``ignored_keys`` {file name: unused keys}.

    Raises:
        InputFormatError: naming the file, for a missing folder or file, a missing
            ``height`` / ``width`` entry, or missing or mis-shaped keys (official names).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFormatError("official MonoLayout weights folder not found (expected encoder.pth "
                               "and decoder.pth, or static_decoder.pth and dynamic_decoder.pth)", folder)
    kinds = parse_kinds(kind)
    pair = {k: folder / f"{OFFICIAL_KIND_NAMES[k]}_decoder.pth" for k in KINDS}
    single = folder / "decoder.pth"
    if kinds is None:
        present = tuple(k for k in KINDS if pair[k].is_file())
        if present:
            kinds = present
        elif single.is_file():
            raise InputFormatError("decoder.pth holds one kind of layout and does not say which: "
                                   "pass kind='road' or kind='vehicle' (--kind on the command line)", single)
        else:
            raise InputFormatError("no decoder file: expected decoder.pth, or static_decoder.pth "
                                   "and/or dynamic_decoder.pth", folder / "decoder.pth")
    decoder_files = {}
    for k in kinds:
        if pair[k].is_file():
            decoder_files[k] = pair[k]
        elif single.is_file() and len(kinds) == 1:
            decoder_files[k] = single
        elif len(kinds) == 1:
            raise InputFormatError(f"no decoder file for kind '{k}': expected decoder.pth or {pair[k].name}",
                                   single)
        else:
            raise InputFormatError(f"no decoder file for kind '{k}' of a road+vehicle model: expected "
                                   f"{pair[k].name}"
                                   + (" (decoder.pth holds only one kind)" if single.is_file() else ""), pair[k])
    encoder_path = folder / "encoder.pth"
    encoder_state = load_weights_file(encoder_path)
    height = _integer_entry(encoder_state, "height", encoder_path)
    width = _integer_entry(encoder_state, "width", encoder_path)
    try:
        config = MonoLayoutConfig(kinds=kinds, input_height_px=height, input_width_px=width, range_m=range_m)
    except BevappsError as exc:
        raise InputFormatError(str(exc), encoder_path) from None
    model = build(config)
    ignored = {encoder_path.name: load_checked(
        model.encoder, _renamed(encoder_state, _from_official_encoder_key), encoder_path,
        "official encoder", _to_official_encoder_key)}
    for k, path in decoder_files.items():
        ignored[path.name] = load_checked(
            model.decoders[k], _renamed(load_weights_file(path), _from_official_decoder_key), path,
            f"official {OFFICIAL_KIND_NAMES[k]} ({k}) decoder", _to_official_decoder_key)
    model.ignored_keys = ignored
    return model



def official_state_dicts(model: torch.nn.Module) -> dict[str, dict[str, Any]]:
    """{file name: state dict} of ``model`` in the official layout (``encoder.pth`` with height/width …).

    Args:
        model: the MonoLayout to convert.

    Returns:
        ``{"encoder.pth": …, "decoder.pth": …}`` for a one-kind model, or ``encoder.pth`` with
        ``static_decoder.pth`` / ``dynamic_decoder.pth`` for road+vehicle; keys renamed to the
        official ones, ``encoder.pth`` also holding the integer ``height`` / ``width`` input size, px.
    """
    encoder = _renamed(model.encoder.state_dict(), _to_official_encoder_key)
    encoder["height"] = model.config.input_height_px
    encoder["width"] = model.config.input_width_px
    files = {"encoder.pth": encoder}
    for kind, decoder in model.decoders.items():
        name = "decoder.pth" if len(model.kinds) == 1 else f"{OFFICIAL_KIND_NAMES[kind]}_decoder.pth"
        files[name] = _renamed(decoder.state_dict(), _to_official_decoder_key)
    return files


def save_official(model: torch.nn.Module, folder: str | PathLike) -> list[Path]:
    """Write ``model`` in the official folder layout (readable by the official test.py); returns the files.

    Args:
        model: the MonoLayout to write.
        folder: the output folder (created with its parents if missing); files of the same names
            in it are overwritten.

    Returns:
        The paths written, one per entry of :func:`official_state_dicts` (tensors moved to CPU).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, state in official_state_dicts(model).items():
        torch.save({k: (v.detach().cpu() if isinstance(v, Tensor) else v) for k, v in state.items()},
                   folder / name)
        written.append(folder / name)
    return written
