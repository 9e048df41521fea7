"""The project's error types: one base class, :class:`BevappsError`, for bad input or configuration.

They live in :mod:`bevcore`, the package every other one builds on, so that ``layout``,
``tracking``, ``forecast`` and ``bevapps`` raise the same types without importing each other.
``bevapps`` and :mod:`bevcore.errors` re-export them.
"""

from __future__ import annotations

import re
from os import PathLike

__all__ = ["BevappsError", "InputFormatError", "plain_numbers"]

# numpy >= 2 writes scalars as ``np.float64(-1.5)``; a message shows the number
_NUMPY_SCALAR = re.compile(r"\bnp\.(?:float|int|uint|complex|bool|str|bytes)\w*\(([^()]*)\)")


def plain_numbers(text: str) -> str:
    """``"got np.float64(-1.5)"`` → ``"got -1.5"`` (numpy scalar reprs as plain values).

    Args:
        text: a message that may hold numpy scalar reprs (``np.float64(...)``, ``np.int64(...)`` …).

    Returns:
        ``text`` with each such repr replaced by the value inside its parentheses.
    """
    return _NUMPY_SCALAR.sub(r"\1", text)


class BevappsError(ValueError):
    """Base class of every error bevapps raises for bad input or configuration.

    Its message shows numbers as numbers (``-1.5``, not ``np.float64(-1.5)``), whatever
    was formatted into it."""

    def __init__(self, *args: object) -> None:
        if len(args) == 1 and isinstance(args[0], str):
            args = (plain_numbers(args[0]),)
        super().__init__(*args)


class InputFormatError(BevappsError):
    """A file (or argument) does not have the expected content.

    The message names the file and, where known, the 1-based line number.

    Args:
        message: what is wrong.
        path: the file, written before the message as ``"{path}: "`` (None: none); kept as ``self.path``.
        line: the 1-based line number, written as ``"{path}:{line}: "`` (None: none; written only with a
            ``path``); kept as ``self.line``.
    """

    def __init__(self, message: str, path: str | PathLike | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)
