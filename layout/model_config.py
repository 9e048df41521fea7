"""What a MonoLayout network is: its layout kinds, input size and BEV extent (:class:`MonoLayoutConfig`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from os import PathLike
from typing import Any

import numpy as np

from bevcore.errors import BevappsError, InputFormatError
from bevcore.ranges import check_ranges

__all__ = ["INPUT_MULTIPLE_PX", "KINDS", "MODEL_RANGES", "MonoLayoutConfig", "check_input_size", "parse_kinds"]

KINDS = ("road", "vehicle")
INPUT_MULTIPLE_PX = 128
#: The physical range of each numeric setting (bevcore.ranges): a layout of up to 1024² cells over
#: up to a kilometre.
MODEL_RANGES = {"input_height_px": (128, 4096, "px"), "input_width_px": (128, 4096, "px"),
                "range_m": (1.0, 1000.0, "m")}


def parse_kinds(kind: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """``"road"`` / ``"vehicle"`` / ``"road+vehicle"`` / a sequence → sorted unique tuple.

    Args:
        kind: layout kind names, one string joined with ``+`` or ``,``, or a sequence of names;
            surrounding blanks are ignored.

    Returns:
        The distinct kinds in :data:`KINDS` order (``("road", "vehicle")``), or None for None.

    Raises:
        BevappsError: if a name is not in :data:`KINDS` or no name is given.
    """
    if kind is None:
        return None
    names = kind.replace(",", "+").split("+") if isinstance(kind, str) else list(kind)
    names = [str(n).strip() for n in names if str(n).strip()]
    bad = [n for n in names if n not in KINDS]
    if bad or not names:
        raise BevappsError(f"unknown layout kind(s) {bad or names!r}; valid: {', '.join(KINDS)} "
                           "(or 'road+vehicle')")
    return tuple(k for k in KINDS if k in names)


def check_input_size(height_px: int, width_px: int, what: str = "input size") -> None:
    """Raise unless both sides are positive multiples of 128 px.

    Args:
        height_px: input image height, px.
        width_px: input image width, px.
        what: what the size belongs to, for the message.

    Raises:
        BevappsError: ``"{what}: {height|width} must be a positive multiple of 128 px …"`` if a
            side is not an integer (``bool`` included), not positive or not a multiple of
            :data:`INPUT_MULTIPLE_PX`.
    """
    for name, v in (("height", height_px), ("width", width_px)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0 or v % INPUT_MULTIPLE_PX:
            raise BevappsError(
                f"{what}: {name} must be a positive multiple of {INPUT_MULTIPLE_PX} px (ResNet stride 32 "
                f"× two 2× max-pools, so that the layout side is a quarter of the input side), got {v!r} "
                f"(input {width_px}×{height_px} px)")


@dataclass(frozen=True)
class MonoLayoutConfig:
    """What a MonoLayout network is: its layout kinds, input size and BEV extent.

    Args:
        kinds: subset of ``("road", "vehicle")`` sharing one encoder (any form :func:`parse_kinds` takes).
        input_height_px: the height images are resized to, px (a multiple of 128).
        input_width_px: the width images are resized to, px (a multiple of 128).
        range_m: side of the square covered by the layout, metres (40 m in the official data).

    Raises:
        BevappsError: for an unknown kind, a side that is not a positive multiple of 128 px, or a
            value outside its range of :data:`MODEL_RANGES`.
    """

    kinds: tuple[str, ...] = ("vehicle",)
    input_height_px: int = 512
    input_width_px: int = 512
    range_m: float = 40.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "kinds", parse_kinds(self.kinds))
        check_input_size(self.input_height_px, self.input_width_px, "MonoLayoutConfig")
        if not np.isfinite(self.range_m) or self.range_m <= 0:
            raise BevappsError(f"MonoLayoutConfig.range_m must be positive, got {self.range_m!r}")
        check_ranges("MonoLayoutConfig", self, MODEL_RANGES)

    @property
    def layout_hw(self) -> tuple[int, int]:
        """(rows, cols) of the layout: a quarter of the input."""
        return self.input_height_px // 4, self.input_width_px // 4

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["kinds"] = list(self.kinds)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | PathLike | None = None) -> "MonoLayoutConfig":
        """Build a config from a dict, e.g. the ``config`` of a checkpoint or model file.

        Args:
            d: field name → value (``kinds`` as a list is accepted).
            path: the file it came from, for messages (None: none).

        Returns:
            A validated :class:`MonoLayoutConfig`.

        Raises:
            InputFormatError: naming ``path`` if ``d`` has an unknown key or a value is invalid.
        """
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputFormatError(f"unknown model config key(s) {unknown}; valid: {sorted(names)}", path)
        try:
            return cls(**{k: (tuple(v) if k == "kinds" else v) for k, v in d.items()})
        except (BevappsError, TypeError) as exc:
            raise InputFormatError(f"bad model config: {exc}", path) from None
