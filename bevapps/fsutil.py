"""Atomic file replacement that leaves files with the usual permissions."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["publish"]


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Rename the finished temporary file ``tmp`` onto ``path`` (atomic on one file system),
    first giving it the mode a plain ``open(path, "w")`` would (``mkstemp`` makes 0600)."""
    os.chmod(tmp, _default_mode())
    os.replace(tmp, path)
    return Path(path)
