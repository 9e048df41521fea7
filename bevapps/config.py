"""TOML configuration files → frozen dataclasses; unknown keys are an error."""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from bevapps.fsutil import read_text
from layout.errors import InputFormatError

T = TypeVar("T")

__all__ = ["dataclass_from_dict", "load_toml", "refuse_nan"]


def load_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict: a regular UTF-8 file of sane size (:func:`bevapps.fsutil.read_text`);
    every problem raises :class:`InputFormatError` naming the file."""
    path = Path(path)
    text = read_text(path, "configuration file", encoding="utf-8")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputFormatError(f"invalid TOML: {exc}", path) from None


def _coerce(value: Any, hint: Any, where: str, path: Path | None) -> Any:
    origin = typing.get_origin(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputFormatError(f"{where} must be a number, got {value!r}", path)
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputFormatError(f"{where} must be an integer, got {value!r}", path)
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise InputFormatError(f"{where} must be true or false, got {value!r}", path)
        return value
    if hint is str:
        if not isinstance(value, str):
            raise InputFormatError(f"{where} must be a string, got {value!r}", path)
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise InputFormatError(f"{where} must be a list, got {value!r}", path)
        (item,) = [a for a in typing.get_args(hint) if a is not Ellipsis][:1] or [Any]
        return tuple(_coerce(v, item, f"{where}[{i}]", path) for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where, path)
            except InputFormatError:
                continue
        raise InputFormatError(f"{where} has the wrong type: {value!r}", path)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise InputFormatError(f"{where} must be a table, got {value!r}", path)
        return dataclass_from_dict(hint, value, path, prefix=f"{where}.")
    return value


def dataclass_from_dict(cls: type[T], data: dict[str, Any], path: Path | None = None, prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys raise an error listing the valid ones."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise InputFormatError(
            f"unknown key(s) {', '.join(prefix + u for u in unknown)}; valid keys: {', '.join(names)}", path
        )
    kwargs = {}
    for name, value in data.items():
        v = _coerce(value, hints[name], prefix + name, path)
        # NaN never means anything; -inf is how TOML writes "no threshold" for min_score
        if isinstance(v, float) and not math.isfinite(v) and not (name == "min_score" and v == -math.inf):
            raise InputFormatError(f"{prefix}{name} must be finite, got {value!r}", path)
        kwargs[name] = v
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise InputFormatError(str(exc), path) from None


def refuse_nan(config: Any, prefix: str = "") -> None:
    """Raise naming the first float field of a (nested) dataclass that is NaN: a NaN threshold
    compares false with everything, so it silently disables whatever it guards."""
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            refuse_nan(v, f"{prefix}{f.name}.")
        elif isinstance(v, float) and math.isnan(v):
            raise InputFormatError(f"{prefix}{f.name} must be a number, got nan")
