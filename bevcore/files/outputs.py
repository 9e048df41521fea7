"""Atomic outputs, checked before any work: every file is written to a temporary file in its
folder and renamed onto its name, so an interrupted run never leaves a half-written file and never
writes through a symbolic link; an existing file where a folder is expected, a folder where a file
is expected, a location that cannot be written, a name that is a link and two inputs mapping to
one output name are refused with :class:`~bevcore.errors.BevappsError` (docs/conventions.md,
"Errors, inputs and outputs")."""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from bevcore.errors import BevappsError
from bevcore.files.inputs import describe_mode, os_reason

__all__ = [
    "atomic_link",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_dir",
    "check_output_file",
    "check_output_names",
    "make_dirs",
    "publish",
    "temp_file_beside",
]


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
        raise BevappsError(f"{_name(what, path)}: cannot use it as an output ({os_reason(exc)})") from None
    if stat.S_ISLNK(st.st_mode):
        raise BevappsError(f"{_name(what, path)}: is a symbolic link; outputs are never written through one "
                           "(give the real path, or remove the link)")
    if stat.S_ISDIR(st.st_mode):
        raise BevappsError(f"{_name(what, path)}: is a folder, expected a file name")
    if not stat.S_ISREG(st.st_mode):
        raise BevappsError(f"{_name(what, path)}: is {describe_mode(st.st_mode)}, expected a file name")


def make_dirs(folder: str | os.PathLike, within: str | os.PathLike | None = None, what: str | None = None) -> Path:
    """Create ``folder`` (and its parents).

    Args:
        folder: the folder to create (an existing one is fine).
        within: the output root: no folder from ``within`` down to ``folder`` may be a symbolic
            link (an output tree is never written through one).
        what: how messages name it (``"--out"``).

    Returns:
        ``folder`` as a Path.

    Raises:
        BevappsError: if ``folder`` is not inside ``within``, a part of it is a link, a file, or
            cannot be created.
    """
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
        raise BevappsError(f"{_name(what, folder)}: cannot create the folder ({os_reason(exc)})") from None
    return folder


def _probe(folder: Path, what: str | None, shown: Path) -> None:
    """Create and remove a temporary file in ``folder``: the only reliable test that files can
    be written there (permissions, read-only and virtual file systems such as /proc or /sys)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".bevapps-probe.", dir=folder)
    except OSError as exc:
        raise BevappsError(f"{_name(what, shown)}: cannot write in {folder} ({os_reason(exc)})") from None
    os.close(fd)
    os.unlink(tmp)


def check_output_dir(folder: str | os.PathLike, what: str | None = "--out") -> Path:
    """An output folder: new (created now) or an existing folder that can be written in.

    Args:
        folder: the folder; a symbolic link to a folder is accepted (the user named it).
        what: how messages name it.

    Returns:
        ``folder`` as a Path.

    Raises:
        BevappsError: if it exists and is not a folder, or cannot be created or written in.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise BevappsError(f"{_name(what, folder)}: exists and is not a folder")
    make_dirs(folder, what=what)
    _probe(folder, what, folder)
    return folder


def check_output_file(path: str | os.PathLike, what: str | None = None, *, suffix: str | None = None) -> Path:
    """An output file, checked before any work: its name must be free or a regular file and its
    folder writable (created now if missing).

    Args:
        path: the output file.
        what: how messages name it (``"--json"``).
        suffix: the ending the name must have (``".rrd"``), if any.

    Returns:
        ``path`` as a Path.

    Raises:
        BevappsError: for a wrong suffix, a folder, symbolic link or special file at ``path``,
            or a folder that cannot be created or written in.
    """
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
    """Output names of one folder, checked before any work.

    Args:
        folder: the output folder.
        names: ``(output file name, the input it comes from)`` pairs.
        what: how messages name the folder.

    Returns:
        The output paths, in the order of ``names``.

    Raises:
        BevappsError: if two inputs map to one output name (one would silently overwrite the
            other), or an existing output is a folder, a link or a special file.
    """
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
    """Rename the finished temporary file ``tmp`` onto ``path`` (atomic on one file system), first
    giving it the mode a plain ``open(path, "w")`` would (``mkstemp`` makes 0600).

    Args:
        tmp: the temporary file, in the folder of ``path``.
        path: the final name.

    Returns:
        ``path`` as a Path.

    Raises:
        BevappsError: if ``path`` is a folder, a symbolic link or a special file (the temporary
            file is then removed); OSError if the rename fails (likewise).
    """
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
    """``with atomic_write(path) as f: f.write(...)``: the file is written to a temporary file in
    the same folder and renamed onto ``path`` when the block ends without an error; on an error
    or an interrupt the temporary file is removed and ``path`` is left as it was.

    Args:
        path: the output file.
        mode: ``"w"`` (text, ``\\n`` line ends) or ``"wb"``.
        encoding: the text encoding (mode ``"w"``).
        within: the output root; folders from it down to ``path`` are created and must not be
            symbolic links (see :func:`make_dirs`).

    Returns:
        A context manager giving the open temporary file.

    Raises:
        BevappsError: for another mode, an output that is a folder, link or special file, or a
            folder that cannot be written in.
    """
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
        raise BevappsError(f"{path}: cannot write in {path.parent} ({os_reason(exc)})") from None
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
    """Write ``text`` to ``path`` through a temporary file and a rename (:func:`atomic_write`).

    Args:
        path: the output file.
        text: its content.
        encoding: the text encoding.
        within: the output root (see :func:`atomic_write`).

    Returns:
        ``path`` as a Path.

    Raises:
        BevappsError: as :func:`atomic_write`.
    """
    with atomic_write(path, "w", encoding=encoding, within=within) as f:
        f.write(text)
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, within: str | os.PathLike | None = None) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename (:func:`atomic_write`).

    Args:
        path: the output file.
        data: its content.
        within: the output root (see :func:`atomic_write`).

    Returns:
        ``path`` as a Path.

    Raises:
        BevappsError: as :func:`atomic_write`.
    """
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
