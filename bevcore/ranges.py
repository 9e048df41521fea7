"""Physical ranges of configuration values, checked where a configuration is built.

A finite but absurd value (a frame rate of 1e308 Hz, a camera 1e300 m up, a warm-up of 1e12 s)
passes every type check and then overflows, hangs or silently changes the result. Each
configuration states the range that its quantities can physically take, with their unit, and
:func:`check_ranges` refuses a value outside it in one line naming the key, the range and the
value. :data:`MAX_MAGNITUDE` is the backstop that :func:`bevcore.tomlconfig.dataclass_from_dict`
applies to every number of every config file.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from bevcore.errors import BevappsError

__all__ = ["MAX_MAGNITUDE", "check_ranges"]

#: No quantity of this project (metres, seconds, frames, Hz, counts) comes near it.
MAX_MAGNITUDE = 1e9


def check_ranges(owner: str, config: Any, ranges: Mapping[str, tuple[float, float, str]]) -> None:
    """Refuse a field of ``config`` outside its physical range.

    Args:
        owner: how messages name the configuration (``"TrackerConfig"``).
        config: the object whose attributes are checked.
        ranges: ``{field: (lo, hi, unit)}``, both bounds inclusive; ``unit`` is written after
            the range (``"Hz"``, ``"m"``, ``"frames"``).

    Raises:
        BevappsError: ``"{owner}.{field} must be in [lo, hi] unit, got v"`` for the first field
            that is not a number in its range (NaN included).
    """
    for name, (lo, hi, unit) in ranges.items():
        v = getattr(config, name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi
        if not ok:
            raise BevappsError(f"{owner}.{name} must be in [{lo:g}, {hi:g}] {unit}, got {v!r}")
