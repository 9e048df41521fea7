"""Checked inputs: a file must be a regular file (not a folder, FIFO, device or socket, which
would hang or never end) of at most :data:`MAX_TEXT_BYTES`, checked before a byte is read; text
is split on ``\\n`` (and ``\\r\\n``) only, other control characters are refused. Problems raise
:class:`~bevcore.errors.InputFormatError` naming the file (docs/conventions.md, "Errors, inputs
and outputs")."""

from __future__ import annotations

import errno
import os
import re
import stat
from collections.abc import Iterator

from bevcore.errors import InputFormatError

__all__ = ["MAX_TEXT_BYTES", "check_input_file", "describe_mode", "os_reason", "read_bytes", "read_text",
           "text_lines"]

#: Largest input text file read (labels, detections, poses, calibration, configs, ID lists).
#: The biggest real one is a few MB (KITTI's longest label file is ~1 MB); a file past this is
#: not a dataset file, and reading it whole would exhaust memory.
MAX_TEXT_BYTES = 1 << 30


def describe_mode(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, for messages (``"a folder"``, ``"a FIFO (named pipe)"`` …).

    Args:
        mode: an ``os.stat_result.st_mode``.

    Returns:
        ``"a folder"``, ``"a FIFO (named pipe)"``, ``"a character device"``, ``"a block device"``,
        ``"a socket"``, or ``"not a regular file"`` for anything else.
    """
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _size(n: int) -> str:
    return f"{n / (1 << 30):.1f} GiB" if n >= 1 << 30 else f"{n / (1 << 20):.1f} MiB"


def os_reason(exc: OSError) -> str:
    """The reason of an ``OSError``, in lower case, for messages (``"not found"``, ``"permission denied"`` …).

    Args:
        exc: the error an ``open``, ``stat`` … raised.

    Returns:
        ``"symbolic link loop"`` for ``ELOOP``, ``"not found"`` for ``ENOENT``, otherwise
        ``exc.strerror`` (or ``str(exc)``) in lower case.
    """
    if exc.errno == errno.ELOOP:
        return "symbolic link loop"
    if exc.errno == errno.ENOENT:
        return "not found"
    return (exc.strerror or str(exc)).lower()


def _open_error(what: str, exc: OSError) -> str:
    if exc.errno == errno.ENOENT:
        return f"{what} not found"
    if exc.errno == errno.ELOOP:
        return f"{what} is a symbolic link loop"
    return f"cannot read the {what} ({os_reason(exc)})"


# -- inputs ---------------------------------------------------------------------------------------


def check_input_file(path: str | os.PathLike, what: str = "file", *, max_bytes: int | None = MAX_TEXT_BYTES
                     ) -> os.stat_result:
    """``path`` must be a readable regular file of at most ``max_bytes``.

    Args:
        path: the input file.
        what: how messages name it (``"calibration file"``, ``"weights file"`` …).
        max_bytes: the largest size accepted (None: any size).

    Returns:
        Its ``os.stat`` result.

    Raises:
        InputFormatError: naming the file, if it is missing, a folder, FIFO, device or socket,
            a symbolic-link loop, unreadable, or larger than ``max_bytes``.
    """
    try:
        st = os.stat(path)
    except OSError as exc:
        raise InputFormatError(_open_error(what, exc), path) from None
    _check_stat(st, path, what, max_bytes)
    return st


def _check_stat(st: os.stat_result, path: str | os.PathLike, what: str, max_bytes: int | None) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise InputFormatError(f"expected a regular {what}, found {describe_mode(st.st_mode)}", path)
    if max_bytes is not None and st.st_size > max_bytes:
        raise InputFormatError(f"{what} is {_size(st.st_size)}; inputs are limited to {_size(max_bytes)} "
                               "(this is not a dataset file)", path)


def read_bytes(path: str | os.PathLike, what: str = "file", *, max_bytes: int | None = MAX_TEXT_BYTES) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (checked on the opened file, so a
    FIFO or device is refused without blocking on it).

    Args:
        path: the input file.
        what: how messages name it.
        max_bytes: the largest size accepted (None: any size).

    Returns:
        The file's content.

    Raises:
        InputFormatError: as :func:`check_input_file`, also if the file grows past ``max_bytes``
            while it is read.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise InputFormatError(_open_error(what, exc), path) from None
    try:
        _check_stat(os.fstat(fd), path, what, max_bytes)
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read() if max_bytes is None else f.read(max_bytes + 1)
    except OSError as exc:
        raise InputFormatError(f"cannot read the {what} ({os_reason(exc)})", path) from None
    finally:
        os.close(fd)
    if max_bytes is not None and len(data) > max_bytes:  # grew while being read
        raise InputFormatError(f"{what} is larger than {_size(max_bytes)}", path)
    return data


def read_text(path: str | os.PathLike, what: str = "file", *, encoding: str = "utf-8",
              max_bytes: int | None = MAX_TEXT_BYTES) -> str:
    """:func:`read_bytes`, decoded.

    Args:
        path: the input file.
        what: how messages name it.
        encoding: its text encoding.
        max_bytes: the largest size accepted (None: any size).

    Returns:
        The text.

    Raises:
        InputFormatError: as :func:`read_bytes`, or naming the line and byte that do not decode.
    """
    data = read_bytes(path, what, max_bytes=max_bytes)
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        label = "ASCII" if encoding.lower() in ("ascii", "us-ascii") else encoding.upper()
        raise InputFormatError(f"not {label} text: byte 0x{data[exc.start]:02x} at offset {exc.start} "
                               f"({exc.reason})", path, line) from None


_CONTROL = re.compile(r"[\x00-\x08\x0b-\x0c\x0e-\x1f\x7f]|\r(?!\n)")
_CONTROL_NAMES = {"\x00": "NUL", "\x0b": "vertical tab", "\x0c": "form feed", "\r": "carriage return",
                  "\x1c": "file separator", "\x1d": "group separator", "\x1e": "record separator",
                  "\x1f": "unit separator", "\x7f": "DEL"}


def text_lines(text: str, path: str | os.PathLike | None = None) -> Iterator[tuple[int, str]]:
    """``(1-based line number, line)`` of ``text``, split on ``\\n`` only (a ``\\r`` before it is
    dropped). ``str.splitlines`` would take many control characters for line breaks and
    ``str.split`` for field separators, so any other control character (form feed, vertical tab,
    the separators ``\\x1c``–``\\x1f``, a lone ``\\r``, NUL …) is an error.

    Args:
        text: the file's text.
        path: the file, for messages.

    Returns:
        An iterator over ``(line number, line)``.

    Raises:
        InputFormatError: naming the line of the first disallowed control character.
    """
    m = _CONTROL.search(text)
    if m is not None:
        c = m.group(0)
        name = _CONTROL_NAMES.get(c, "control character")
        raise InputFormatError(f"{name} (U+{ord(c):04X}) in the line; only tabs, spaces and LF / CRLF line ends "
                               "are allowed", path, text.count("\n", 0, m.start()) + 1)
    for i, line in enumerate(text.split("\n"), start=1):
        yield i, line[:-1] if line.endswith("\r") else line


def read_npz(path: str | os.PathLike, what: str = ".npz file") -> dict:
    """Every array of a ``.npz`` file (``numpy.savez``), read whole, pickled objects refused.

    Args:
        path: the file.
        what: how messages name it.

    Returns:
        ``{name: numpy array}``.

    Raises:
        InputFormatError: naming the file, as :func:`check_input_file` (no size limit), or when it
            is not a valid ``.npz`` (not a zip of ``.npy`` arrays, truncated, a bad checksum) or
            holds object arrays, which need pickle and are never loaded.
    """
    import zipfile
    import zlib

    import numpy as np

    check_input_file(path, what, max_bytes=None)
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            return {k: z[k] for k in z.files}
    except ValueError as exc:
        text = str(exc)
        if "Object arrays" in text:
            reason = "it holds object arrays (pickled Python objects), which are never loaded"
        elif "pickle" in text:  # numpy's guess for a file that is neither a zip nor .npy
            reason = "neither a zip archive of .npy arrays nor an .npy array"
        else:
            reason = text
        raise InputFormatError(f"not a valid .npz file: {reason}", path) from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError) as exc:
        raise InputFormatError(f"not a valid .npz file: {' '.join(str(exc).split()) or type(exc).__name__} "
                               "(damaged or truncated?)", path) from None
