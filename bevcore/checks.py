"""Array validation for the ``__post_init__`` of the stage containers, in one place.

In the style of kornia's ``KORNIA_CHECK_SHAPE``: a shape is a tuple whose entries are an
exact size (``int``) or a name (``str``) that matches any size, and names repeated within one
call must agree — ``check_shape("centre_xz_m", a, ("K", 2))``. Every failure raises
:class:`~bevcore.errors.BevappsError` naming the argument, what was expected and what was found.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from bevcore.errors import BevappsError

__all__ = ["check_dtype_kind", "check_shape", "format_shape"]

Shape = Sequence[int | str]


def format_shape(shape: Shape) -> str:
    """``(3, 4)`` → ``"(3, 4)"``, ``("K", 2)`` → ``"(K, 2)"``, ``(5,)`` → ``"(5,)"`` (as Python writes tuples).

    Args:
        shape: one entry per dimension, an ``int`` size or a ``str`` name.

    Returns:
        The entries, parenthesised and comma-separated, with a trailing comma for one entry.
    """
    parts = [str(d) for d in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_shape(name: str, value: Any, shape: Shape, *, detail: str = "") -> np.ndarray:
    """``value`` must be a numpy array of ``shape``.

    Args:
        name: the argument or field, as messages name it (``"KittiObjects.frame"``).
        value: the array to check.
        shape: one entry per dimension: an ``int`` is an exact size, a ``str`` names a size
            that may be anything but must be the same wherever the name recurs.
        detail: words added after the expected shape (``"for BevGrid(...)"``,
            ``"of (x, z) metres"``).

    Returns:
        ``value``, unchanged.

    Raises:
        BevappsError: ``"{name} must have shape {shape} {detail}, got {found}"`` if ``value`` is
            not an array, has another number of dimensions, or a size differs.
    """
    got = value.shape if isinstance(value, np.ndarray) else None
    ok = got is not None and len(got) == len(shape)
    sizes: dict[str, int] = {}
    for want, have in zip(shape, got or (), strict=False):
        if not ok:
            break
        if isinstance(want, str):
            ok = sizes.setdefault(want, have) == have
        else:
            ok = want == have
    if not ok:
        found = got if got is not None else type(value).__name__
        expected = format_shape(shape) + (f" {detail}" if detail else "")
        raise BevappsError(f"{name} must have shape {expected}, got {found}")
    return value


def check_dtype_kind(name: str, value: np.ndarray, kind: type, what: str) -> np.ndarray:
    """``value.dtype`` must be a sub-type of ``kind`` (``np.integer``, ``np.floating`` …).

    Args:
        name: the argument or field, for the message.
        value: a numpy array.
        kind: a numpy abstract scalar type.
        what: the words for ``kind`` in the message (``"integers"``).

    Returns:
        ``value``, unchanged.

    Raises:
        BevappsError: ``"{name} must hold {what}, got dtype {dtype}"``.
    """
    if not np.issubdtype(value.dtype, kind):
        raise BevappsError(f"{name} must hold {what}, got dtype {value.dtype}")
    return value
