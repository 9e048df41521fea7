"""The project's error types.

They live in the leaf package (`layout`) so that every package can raise them without
importing anything upstream. `bevapps` re-exports them.
"""

from __future__ import annotations

from os import PathLike


class BevappsError(ValueError):
    """Base class of every error bevapps raises for bad input or configuration."""


class InputFormatError(BevappsError):
    """A file (or argument) does not have the expected content.

    The message names the file and, where known, the 1-based line number.
    """

    def __init__(self, message: str, path: str | PathLike | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)
