"""TOML configuration files → frozen dataclasses; unknown keys are an error.

:func:`load_toml` reads a file, :func:`merge_tables` lays one table over another (presets,
command-line overrides), :func:`coerce_value` checks one value against a type hint and
:func:`dataclass_from_dict` builds a (nested) config dataclass from a table. The config
files themselves are described in docs/ (tracking.md, forecasting.md, layout.md, synthetic.md).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from bevcore.errors import InputFormatError
from bevcore.ranges import MAX_MAGNITUDE
from bevcore.files import read_text

T = TypeVar("T")

__all__ = ["coerce_value", "dataclass_from_dict", "load_toml", "merge_tables", "refuse_nan"]


def load_toml(path: str | Path, what: str = "configuration file") -> dict[str, Any]:
    """A TOML file as a dict.

    Args:
        path: the file; a regular UTF-8 file of sane size (:func:`bevcore.files.read_text`).
        what: how messages name it.

    Returns:
        The parsed tables.

    Raises:
        InputFormatError: naming the file, if it is missing, unreadable or not valid TOML.
    """
    path = Path(path)
    text = read_text(path, what, encoding="utf-8")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputFormatError(f"invalid TOML: {exc}", path) from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise InputFormatError("invalid TOML: arrays or tables nested too deeply", path) from None


def merge_tables(base: Mapping[str, Any], override: Mapping[str, Any], *, skip_none: bool = False
                 ) -> dict[str, Any]:
    """``base`` with ``override`` laid over it, table by table (nested tables are merged, other
    values replaced); neither argument is modified.

    Args:
        base: the tables underneath (a preset, a config's current values).
        override: the tables on top (a file's tables, command-line options).
        skip_none: leave a key of ``base`` as it is where ``override`` gives ``None`` (an
            option that was not given on the command line).

    Returns:
        The merged tables (new dicts for every merged table).
    """
    out = dict(base)
    for key, value in override.items():
        if skip_none and value is None:
            continue
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_tables(out[key], value, skip_none=skip_none)
        elif isinstance(value, Mapping) and skip_none:
            out[key] = merge_tables({}, value, skip_none=True)
        else:
            out[key] = value
    return out


def coerce_value(value: Any, hint: Any, where: str, path: Path | str | None = None) -> Any:
    """``value`` read from a TOML file, checked against the type hint of its field.

    Args:
        value: what the file holds (int, float, bool, str, list, table).
        hint: the field's type: ``float`` (an int is accepted and converted), ``int``, ``bool``,
            ``str``, ``tuple[X, ...]`` (a list or tuple of X), ``X | None``, or a dataclass (a table).
        where: the key as messages name it (``"tracker.sigma_iou"``, ``"[train] lr"``).
        path: the file, for messages.

    Returns:
        The value as the field's type (a tuple for a list, a dataclass for a table).

    Raises:
        InputFormatError: naming ``where`` and the file, if the value has another type.
    """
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
        if not isinstance(value, (list, tuple)):
            raise InputFormatError(f"{where} must be a list, got {value!r}", path)
        (item,) = [a for a in typing.get_args(hint) if a is not Ellipsis][:1] or [Any]
        return tuple(coerce_value(v, item, f"{where}[{i}]", path) for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce_value(value, a, where, path)
            except InputFormatError:
                continue
        raise InputFormatError(f"{where} has the wrong type: {value!r}", path)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise InputFormatError(f"{where} must be a table, got {value!r}", path)
        return dataclass_from_dict(hint, value, path, prefix=f"{where}.")
    return value


def dataclass_from_dict(cls: type[T], data: dict[str, Any], path: Path | None = None, prefix: str = "") -> T:
    """Build dataclass ``cls`` from the table ``data``, every value checked by :func:`coerce_value`.

    Args:
        cls: a dataclass (its fields' type hints are the schema).
        data: the table.
        path: the file, for messages.
        prefix: the table's name with a dot (``"tracker."``), for messages.

    Returns:
        ``cls(**data)``, values coerced.

    Raises:
        InputFormatError: for an unknown key (the message lists the valid ones), a value of the
            wrong type, a non-finite float, a number beyond ±:data:`bevcore.ranges.MAX_MAGNITUDE`,
            or a value ``cls`` refuses (its physical ranges included).
    """
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise InputFormatError(
            f"unknown key(s) {', '.join(prefix + u for u in unknown)}; valid keys: {', '.join(names)}", path
        )
    kwargs = {}
    for name, value in data.items():
        v = coerce_value(value, hints[name], prefix + name, path)
        # NaN never means anything; -inf is how TOML writes "no threshold" for min_score
        if isinstance(v, float) and not math.isfinite(v) and not (name == "min_score" and v == -math.inf):
            raise InputFormatError(f"{prefix}{name} must be finite, got {value!r}", path)
        big = [x for x in (v if isinstance(v, tuple) else (v,))
               if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and abs(x) > MAX_MAGNITUDE]
        if big:  # the backstop for a key without its own range (bevcore.ranges)
            raise InputFormatError(f"{prefix}{name} must be within ±{MAX_MAGNITUDE:g} (no quantity here is larger), "
                                   f"got {value!r}", path)
        kwargs[name] = v
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise InputFormatError(str(exc), path) from None


def refuse_nan(config: Any, prefix: str = "") -> None:
    """Raise naming the first float field of a (nested) dataclass that is NaN.

    A NaN threshold compares false with everything, so it silently disables whatever it guards.

    Args:
        config: a dataclass instance; dataclass fields are searched recursively.
        prefix: written before the field name in the message (``"tracker."``); the recursion
            adds ``"{field}."`` per level.

    Raises:
        InputFormatError: ``"{prefix}{field} must be a number, got nan"`` for the first float
            field that is NaN.
    """
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            refuse_nan(v, f"{prefix}{f.name}.")
        elif isinstance(v, float) and math.isnan(v):
            raise InputFormatError(f"{prefix}{f.name} must be a number, got nan")
