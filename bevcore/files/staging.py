"""Whole outputs or none, one writer at a time (docs/conventions.md, "Interrupts, re-runs and two
runs at once").

* :func:`output_lock`: a lock file ``.<name>.lock`` beside an output (created with
  ``O_CREAT | O_EXCL``, holding the pid), so that a second run writing the same output is refused
  with one line; a lock left by a process that no longer runs is taken over.
* :class:`OutputSet` / :func:`staged_outputs`: a command's files and folders are written into a
  hidden staging folder inside the output folder and renamed onto their names together at the
  end, with interrupts held back while the renames run; the earlier outputs stay whole until then,
  and an error, Ctrl-C or SIGTERM removes the staging folder and leaves them as they were.
* :func:`deferred_signals`: SIGINT and SIGTERM held back over a few renames, delivered after.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from bevcore.errors import BevappsError
from bevcore.files.inputs import os_reason

__all__ = ["OutputSet", "check_only_ours", "deferred_signals", "lock_path", "output_lock", "staged_outputs"]

#: a lock file without a readable pid is taken over once it is this old (a writer died between
#: creating it and writing its pid)
STALE_EMPTY_LOCK_S = 10.0
STAGE_PREFIX = ".bevapps-staging-"


def _name(what: str | None, path: Path) -> str:
    return f"{what} {path}" if what else str(path)


def lock_path(path: str | os.PathLike) -> Path:
    """The lock file of an output: ``.<name>.lock`` beside it (links resolved, so that two names
    of one output share one lock).

    Args:
        path: the output file or folder.

    Returns:
        The lock file's path.
    """
    real = Path(os.path.realpath(path))
    return real.with_name(f".{real.name or 'root'}.lock")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it runs
        return True
    except OSError:
        return False
    return True


def _holder(lock: Path) -> int | None:
    """The pid in ``lock`` if it names a running process (or the lock is too new to judge), else
    None (a stale lock)."""
    try:
        text = lock.read_text(encoding="ascii", errors="replace").strip()
        age = time.time() - lock.stat().st_mtime
    except FileNotFoundError:
        return None
    except OSError:
        return -1  # unreadable: never taken over
    if text.isdigit() and int(text) > 0:
        return int(text) if _pid_alive(int(text)) else None
    return -1 if age < STALE_EMPTY_LOCK_S else None


@contextlib.contextmanager
def output_lock(path: str | os.PathLike, what: str | None = None) -> Iterator[Path]:
    """Hold the lock of the output ``path`` for the ``with`` block.

    Args:
        path: the output file or folder (its folder must exist).
        what: how messages name it (``"--out"``).

    Returns:
        A context manager giving the lock file's path; the lock is removed when the block ends,
        however it ends.

    Raises:
        BevappsError: if another running process holds the lock (one line naming the output, the
            pid and the lock file), or the lock cannot be created.
    """
    path = Path(path)
    lock = lock_path(path)
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pid = _holder(lock)
            if pid is not None:
                who = f"pid {pid}" if pid > 0 else "another process"
                raise BevappsError(f"{_name(what, path)}: another bevapps run ({who}) is writing it (lock {lock}); "
                                   "wait for it to end, or remove the lock if no such run exists") from None
            with contextlib.suppress(FileNotFoundError):  # stale: its process has ended
                os.unlink(lock)
            continue
        except OSError as exc:
            raise BevappsError(f"{_name(what, path)}: cannot create the lock {lock} ({os_reason(exc)})") from None
        break
    else:
        raise BevappsError(f"{_name(what, path)}: another bevapps run is taking its lock {lock} over; try again")
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(f"{os.getpid()}\n")
        yield lock
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock)


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """SIGINT and SIGTERM received inside the block are delivered when it ends (in the main
    thread; elsewhere the block runs as it is), so that a few renames are done all or not at all.

    Returns:
        A context manager.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        for s in dict.fromkeys(got):
            signal.raise_signal(s)


def check_only_ours(folder: str | os.PathLike, ours: Callable[[str], bool], what: str | None = None, *,
                    recursive: bool = False) -> None:
    """An existing output folder that a run replaces as a whole must be a real folder (no link,
    no file) and hold only files the command writes (a user's file there would be deleted with it).

    Args:
        folder: the folder (missing is fine).
        ours: whether an entry name is one the command writes.
        what: how messages name it.
        recursive: check every file below ``folder`` instead, ``ours`` then given its path
            relative to ``folder`` (``"labels/0000.txt"``); a special file is never ours, a link
            (removed as a link) is judged by its name.

    Raises:
        BevappsError: ``folder`` is a symbolic link or not a folder, or naming the first entry
            that is not ours.
    """
    folder = Path(folder)
    if folder.is_symlink():
        raise BevappsError(f"{_name(what, folder)}: is a symbolic link inside the output {folder.parent}; outputs are "
                           "never written through one")
    if not folder.exists():
        return
    if not folder.is_dir():
        raise BevappsError(f"{_name(what, folder)}: exists and is not a folder")
    foreign = _foreign_below(folder, ours) if recursive else sorted(e for e in os.listdir(folder) if not ours(e))
    if foreign:
        raise BevappsError(f"{_name(what, folder / foreign[0])}: not a file this command writes; refusing to "
                           f"replace {folder} (move it away first)")


def _foreign_below(folder: Path, ours: Callable[[str], bool]) -> list[str]:
    """The first file below ``folder`` (as a relative path) that is not ours, in a list; or []."""
    for top, dirs, files in os.walk(folder):
        dirs.sort()
        for entry in sorted(files) + [d for d in dirs if os.path.islink(os.path.join(top, d))]:
            path = Path(top) / entry
            rel = path.relative_to(folder).as_posix()
            if not ours(rel) or not (path.is_symlink() or path.is_file()):
                return [rel]
    return []


class OutputSet:
    """The outputs of one run in one folder, staged in ``<folder>/.bevapps-staging-*/`` and renamed
    onto their names together by :meth:`commit` (a folder output replaces the earlier folder as a
    whole, a file output the earlier file); :meth:`discard` removes the staging folder.

    Args:
        folder: the output folder (it exists).
        what: how messages name it.

    Raises:
        BevappsError: if the staging folder cannot be created.
    """

    def __init__(self, folder: str | os.PathLike, what: str | None = "--out") -> None:
        self.folder = Path(folder)
        self.what = what
        try:
            self.stage = Path(tempfile.mkdtemp(prefix=STAGE_PREFIX, dir=self.folder))
        except OSError as exc:
            raise BevappsError(f"{_name(what, self.folder)}: cannot write in it ({os_reason(exc)})") from None

    def path(self, name: str) -> Path:
        """Where to write the output ``name`` (a relative path) during the run.

        Args:
            name: the output's path relative to the folder (``"0000.txt"``, ``"0000"``).

        Returns:
            Its staged path (its parent folder is created).
        """
        staged = self.stage / name
        staged.parent.mkdir(parents=True, exist_ok=True)
        return staged

    def final(self, name: str) -> Path:
        """The path the output ``name`` has after :meth:`commit`.

        Args:
            name: as :meth:`path`.

        Returns:
            ``folder / name``.
        """
        return self.folder / name

    def commit(self) -> list[Path]:
        """Rename every staged top-level entry onto its name, interrupts held back meanwhile; an
        earlier entry of that name is moved aside first and removed once all are in place (put
        back if a rename fails).

        Returns:
            The final paths.

        Raises:
            OSError: if a rename fails (the earlier outputs are then put back).
        """
        aside = self.stage / ".earlier"
        names = sorted(e for e in os.listdir(self.stage) if e != ".earlier")
        done: list[tuple[str, bool]] = []
        with deferred_signals():
            try:
                for name in names:
                    dst = self.folder / name
                    had = os.path.lexists(dst)
                    if had:
                        aside.mkdir(exist_ok=True)
                        os.rename(dst, aside / name)
                    done.append((name, had))
                    os.rename(self.stage / name, dst)
            except BaseException:
                for name, had in reversed(done):
                    with contextlib.suppress(OSError):
                        if not os.path.lexists(self.stage / name):  # the new one is in place: take it back
                            os.rename(self.folder / name, self.stage / name)
                        if had:
                            os.rename(aside / name, self.folder / name)
                raise
            finally:
                self.discard()
        return [self.folder / n for n in names]

    def discard(self) -> None:
        """Remove the staging folder and what it holds (idempotent)."""
        shutil.rmtree(self.stage, ignore_errors=True)


@contextlib.contextmanager
def staged_outputs(folder: str | os.PathLike, what: str | None = "--out", *, lock: bool = True) -> Iterator[OutputSet]:
    """``with staged_outputs(out) as outs: write(outs.path("a.txt"))``: the outputs replace the
    earlier ones together when the block ends normally; on any exception (Ctrl-C, SIGTERM raised
    as ``SystemExit`` included) the staging folder is removed and the folder is left as it was.

    Args:
        folder: the output folder (it exists: see :func:`~bevcore.files.check_output_dir`).
        what: how messages name it.
        lock: hold :func:`output_lock` of ``folder`` for the block.

    Returns:
        A context manager giving the :class:`OutputSet`.

    Raises:
        BevappsError: another run holds the lock, or the staging folder cannot be created.
    """
    with output_lock(folder, what) if lock else contextlib.nullcontext():
        outs = OutputSet(folder, what)
        try:
            yield outs
        except BaseException:
            outs.discard()
            raise
        outs.commit()
