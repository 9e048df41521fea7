"""Files in and out, safely: the one place where inputs are opened and outputs are written.

Inputs (:func:`check_input_file`, :func:`read_bytes`, :func:`read_text`, :func:`text_lines`):
a file must be a regular file (not a folder, FIFO, device or socket, which would hang or never
end) of at most :data:`MAX_TEXT_BYTES`, checked before a byte is read; text parsers split lines
on ``\\n`` (and ``\\r\\n``) only and refuse other control characters, which ``str.splitlines``
would silently treat as line breaks.

Outputs (:func:`check_output_file`, :func:`check_output_dir`, :func:`check_output_names`,
:func:`atomic_write`, :func:`publish`): commands check every output before any work (an
existing file where a folder is expected, a folder where a file is expected, a location that
cannot be written, a name that is a symbolic link, two inputs mapping to one output name), and
every file is written to a temporary file in its folder and renamed onto its name, so an
interrupted run never leaves a half-written file and never writes through a symbolic link.

Problems raise :class:`~bevcore.errors.BevappsError` / :class:`~bevcore.errors.InputFormatError`
naming the file. This module lives in :mod:`bevcore` so that every package can use it;
:mod:`bevapps.fsutil` and :mod:`layout.fsutil` re-export it.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from bevcore.errors import BevappsError, InputFormatError

__all__ = [
    "MAX_TEXT_BYTES",
    "atomic_link",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_input_file",
    "check_output_dir",
    "check_output_file",
    "check_output_names",
    "make_dirs",
    "publish",
    "read_bytes",
    "read_text",
    "temp_file_beside",
    "text_lines",
]

#: Largest input text file read (labels, detections, poses, calibration, configs, ID lists).
#: The biggest real one is a few MB (KITTI's longest label file is ~1 MB); a file past this is
#: not a dataset file, and reading it whole would exhaust memory.
MAX_TEXT_BYTES = 1 << 30


def _kind(mode: int) -> str:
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


def _os_reason(exc: OSError) -> str:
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
    return f"cannot read the {what} ({_os_reason(exc)})"


# -- inputs ---------------------------------------------------------------------------------------


def check_input_file(path: str | os.PathLike, what: str = "file", *, max_bytes: int | None = MAX_TEXT_BYTES
                     ) -> os.stat_result:
    """``path`` must be a readable regular file of at most ``max_bytes``; returns its stat.

    ``what`` names it in the message (``"calibration file"``, ``"weights file"`` …).
    """
    try:
        st = os.stat(path)
    except OSError as exc:
        raise InputFormatError(_open_error(what, exc), path) from None
    _check_stat(st, path, what, max_bytes)
    return st


def _check_stat(st: os.stat_result, path: str | os.PathLike, what: str, max_bytes: int | None) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise InputFormatError(f"expected a regular {what}, found {_kind(st.st_mode)}", path)
    if max_bytes is not None and st.st_size > max_bytes:
        raise InputFormatError(f"{what} is {_size(st.st_size)}; inputs are limited to {_size(max_bytes)} "
                               "(this is not a dataset file)", path)


def read_bytes(path: str | os.PathLike, what: str = "file", *, max_bytes: int | None = MAX_TEXT_BYTES) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (checked on the opened file, so a
    FIFO or device is refused without blocking on it)."""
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
        raise InputFormatError(f"cannot read the {what} ({_os_reason(exc)})", path) from None
    finally:
        os.close(fd)
    if max_bytes is not None and len(data) > max_bytes:  # grew while being read
        raise InputFormatError(f"{what} is larger than {_size(max_bytes)}", path)
    return data


def read_text(path: str | os.PathLike, what: str = "file", *, encoding: str = "utf-8",
              max_bytes: int | None = MAX_TEXT_BYTES) -> str:
    """:func:`read_bytes`, decoded; a decoding error names the line and byte."""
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
    dropped). Any other control character (form feed, vertical tab, the separators ``\\x1c``–
    ``\\x1f``, a lone ``\\r``, NUL …) is an error naming its line: ``str.splitlines`` would
    take many of them for line breaks and ``str.split`` for field separators."""
    m = _CONTROL.search(text)
    if m is not None:
        c = m.group(0)
        name = _CONTROL_NAMES.get(c, "control character")
        raise InputFormatError(f"{name} (U+{ord(c):04X}) in the line; only tabs, spaces and LF / CRLF line ends "
                               "are allowed", path, text.count("\n", 0, m.start()) + 1)
    for i, line in enumerate(text.split("\n"), start=1):
        yield i, line[:-1] if line.endswith("\r") else line


# -- outputs --------------------------------------------------------------------------------------


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _name(what: str | None, path: Path) -> str:
    return f"{what} {path}" if what else str(path)


def _refuse_existing(path: Path, what: str | None) -> None:
    """A file output may be new or a regular file to replace; nothing else."""
    try:
        st = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # a parent that is a file is reported by the caller
        return
    except OSError as exc:
        raise BevappsError(f"{_name(what, path)}: cannot use it as an output ({_os_reason(exc)})") from None
    if stat.S_ISLNK(st.st_mode):
        raise BevappsError(f"{_name(what, path)}: is a symbolic link; outputs are never written through one "
                           "(give the real path, or remove the link)")
    if stat.S_ISDIR(st.st_mode):
        raise BevappsError(f"{_name(what, path)}: is a folder, expected a file name")
    if not stat.S_ISREG(st.st_mode):
        raise BevappsError(f"{_name(what, path)}: is {_kind(st.st_mode)}, expected a file name")


def make_dirs(folder: str | os.PathLike, within: str | os.PathLike | None = None, what: str | None = None) -> Path:
    """Create ``folder`` (and its parents). With ``within``, no folder from ``within`` down to
    ``folder`` may be a symbolic link (an output tree is never written through one)."""
    folder = Path(folder)
    if within is not None:
        root = Path(within)
        try:
            rel = folder.relative_to(root)
        except ValueError:
            raise BevappsError(f"{folder} is not inside the output {root}") from None
        cur = root
        for part in rel.parts:
            cur = cur / part
            if cur.is_symlink():
                raise BevappsError(f"{_name(what, cur)}: is a symbolic link inside the output {root}; outputs are "
                                   "never written through one")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise BevappsError(f"{_name(what, folder)}: exists and is not a folder") from None
    except NotADirectoryError:
        raise BevappsError(f"{_name(what, folder)}: a part of the path is a file, not a folder") from None
    except OSError as exc:
        raise BevappsError(f"{_name(what, folder)}: cannot create the folder ({_os_reason(exc)})") from None
    return folder


def _probe(folder: Path, what: str | None, shown: Path) -> None:
    """Create and remove a temporary file in ``folder``: the only reliable test that files can
    be written there (permissions, read-only and virtual file systems such as /proc or /sys)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".bevapps-probe.", dir=folder)
    except OSError as exc:
        raise BevappsError(f"{_name(what, shown)}: cannot write in {folder} ({_os_reason(exc)})") from None
    os.close(fd)
    os.unlink(tmp)


def check_output_dir(folder: str | os.PathLike, what: str | None = "--out") -> Path:
    """An output folder: new (created now) or an existing folder that can be written in. An
    existing file is an error; a symbolic link to a folder is accepted (the user named it)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise BevappsError(f"{_name(what, folder)}: exists and is not a folder")
    make_dirs(folder, what=what)
    _probe(folder, what, folder)
    return folder


def check_output_file(path: str | os.PathLike, what: str | None = None, *, suffix: str | None = None) -> Path:
    """An output file: its name must be free or a regular file (not a folder, a link, a FIFO …)
    and its folder writable (created now if missing). Call before any work."""
    path = Path(path)
    if suffix is not None and path.suffix != suffix:
        raise BevappsError(f"{_name(what, path)}: expected a file name ending in {suffix}")
    _refuse_existing(path, what)
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise BevappsError(f"{_name(what, path)}: cannot write in {parent}: it is a file, not a folder")
    make_dirs(parent, what=what)
    _probe(parent, what, path)
    return path


def check_output_names(folder: str | os.PathLike, names: Iterable[tuple[str, object]], what: str | None = None
                       ) -> list[Path]:
    """``names``: ``(output file name, the input it comes from)`` pairs. Two inputs that map to one
    output name are an error (one would silently overwrite the other), and so is an existing
    output that is a folder, a link or a special file. Returns the output paths."""
    folder = Path(folder)
    seen: dict[str, object] = {}
    out = []
    for name, source in names:
        if name in seen:
            raise BevappsError(f"{_name(what, folder)}: {seen[name]} and {source} would both be written to "
                               f"{folder / name}")
        seen[name] = source
        _refuse_existing(folder / name, what)
        out.append(folder / name)
    return out


def publish(tmp: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Rename the finished temporary file ``tmp`` onto ``path`` (atomic on one file system),
    first giving it the mode a plain ``open(path, "w")`` would (``mkstemp`` makes 0600).
    A ``path`` that is a folder, a symbolic link or a special file is refused (the temporary
    file is then removed)."""
    path = Path(path)
    try:
        _refuse_existing(path, None)
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def temp_file_beside(path: str | os.PathLike, *, suffix: str = ".tmp") -> Path:
    """Create an empty temporary file ``.<name>.<random><suffix>`` in the folder of ``path`` (the
    folder is created), for a writer that needs a file name rather than a file object (a Rerun
    ``FileSink``); :func:`publish` later renames it onto ``path``.

    Args:
        path: the final output file.
        suffix: the temporary file's ending (``".partial"``).

    Returns:
        The temporary file's path (mode 0600 until :func:`publish`).

    Raises:
        OSError: if the folder cannot be created or written in.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    return Path(tmp)


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", *, encoding: str = "utf-8",
                 within: str | os.PathLike | None = None) -> Iterator[IO]:
    """``with atomic_write(path) as f: f.write(...)``: the file is written to a temporary file
    in the same folder and renamed onto ``path`` when the block ends without an error; on an
    error or an interrupt the temporary file is removed and ``path`` is left as it was.

    mode: ``"w"`` (text, ``\\n`` line ends) or ``"wb"``. within: the output root; folders from
    it down to ``path`` are created and must not be symbolic links (see :func:`make_dirs`)."""
    if mode not in ("w", "wb"):
        raise BevappsError(f"atomic_write: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    if within is not None:
        make_dirs(path.parent, within)
    else:
        make_dirs(path.parent)
    _refuse_existing(path, None)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise BevappsError(f"{path}: cannot write in {path.parent} ({_os_reason(exc)})") from None
    try:
        if mode == "w":
            f = os.fdopen(fd, "w", encoding=encoding, newline="\n")
        else:
            f = os.fdopen(fd, "wb")
        with f:
            yield f
        publish(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8",
                      within: str | os.PathLike | None = None) -> Path:
    """Write ``text`` to ``path`` through a temporary file and a rename (:func:`atomic_write`)."""
    with atomic_write(path, "w", encoding=encoding, within=within) as f:
        f.write(text)
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, within: str | os.PathLike | None = None) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename (:func:`atomic_write`)."""
    with atomic_write(path, "wb", within=within) as f:
        f.write(data)
    return Path(path)


def atomic_link(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Make ``dst`` a copy of the finished file ``src``, atomically: a hard link where the file
    system allows one (no second write), else a copy, made under ``.<name>.tmp`` beside ``dst`` and
    renamed onto it.

    Args:
        src: an existing regular file (``last.pt``).
        dst: the name to give it as well (``best.pt``), in a folder that exists.

    Returns:
        ``dst``.

    Raises:
        OSError: if neither a link nor a copy can be made, or the rename fails.
    """
    dst = Path(dst)
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    tmp.replace(dst)
    return dst
