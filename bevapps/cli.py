"""The ``bevapps`` command line: a thin layer that parses arguments and calls library code.

Each sub-command lives in a module of :mod:`bevapps.commands` exposing
``register(subparsers)``; the module's handler receives the parsed namespace and turns it
into plain typed arguments for the library (namespaces are never passed further down).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import signal
import sys

# Sub-command modules, in the order `bevapps --help` lists them.
COMMAND_MODULES = [
    "bevapps.commands.demo",
    "bevapps.commands.rasterise",
    "bevapps.commands.track",
    "bevapps.commands.bench",
    "bevapps.commands.layout_cmds",
    "bevapps.commands.export_infer",
    "bevapps.commands.train_forecast",
    "bevapps.commands.forecast_residual",
    "bevapps.commands.forecast",
    "bevapps.commands.synth",
    "bevapps.commands.replay",
]


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors in the one-line form of every other error (exit 2)."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="bevapps",
        description="Tracking and forecasting of vehicles on bird's-eye-view layouts.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bevapps")
    except PackageNotFoundError:
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    """Run one command.

    Every failure ends in one line on stderr, never a traceback: bad input, bad paths and
    exhausted resources exit with status 2, an interrupt (also while starting up) with 130,
    SIGTERM with 143 (raised as :class:`Terminated`, so that every ``with`` block and ``finally``
    removes its temporary files and earlier outputs stay as they were; docs/conventions.md).
    A closed stdout (``bevapps synth … | head -1``) ends the command quietly with status 1.
    ``BEVAPPS_TRACEBACK=1`` re-raises instead (for debugging).

    Args:
        argv: the command line without the program name; None for ``sys.argv[1:]``.

    Returns:
        The exit status: the command's (0 when it returns None), 2 for a user error, 130 for
        an interrupt, 143 for SIGTERM, 1 when stdout's reader has gone.

    Raises:
        SystemExit: from ``--help``/``--version`` (0) or a bad argument (2).
        Exception: any error that is not a user error (a bug), or every error with
            ``BEVAPPS_TRACEBACK`` set.
    """
    name = "bevapps"
    previous = _on_sigterm()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)  # SystemExit: --help, --version (0), a bad argument (2, one line)
        name = f"bevapps {args.command}"
        status = int(args.handler(args) or 0)
        sys.stdout.flush()  # a reader that went away (`| head -1`) shows here, not at interpreter exit
        return status
    except BrokenPipeError:
        # the reader of stdout closed it: stop quietly, as the Python docs advise (signal.SIGPIPE note)
        _silence_stdout()
        return 1
    except Terminated:
        print(f"{name}: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        if os.environ.get("BEVAPPS_TRACEBACK"):
            raise
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if os.environ.get("BEVAPPS_TRACEBACK") or not _user_error(exc):
            raise  # a bug: the traceback is what its report needs
        print(f"{name}: error: {error_line(exc)}", file=sys.stderr)
        return 2
    finally:
        if previous is not _NOT_SET:
            signal.signal(signal.SIGTERM, previous)


class Terminated(SystemExit):
    """SIGTERM, raised where the main thread runs (exit status 143): a ``SystemExit``, so that
    ``except Exception`` does not catch it while context managers and ``finally`` blocks run."""

    def __init__(self) -> None:
        super().__init__(143)


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


_NOT_SET = object()


def _on_sigterm():
    """Make SIGTERM raise :class:`Terminated`; returns the handler it replaces (``_NOT_SET``
    where signals cannot be set: not the main thread)."""
    try:
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread
        return _NOT_SET
    return signal.SIG_DFL if previous is None else previous


def _silence_stdout() -> None:
    """Point stdout at the null device, so that flushing it again at exit cannot fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # stdout replaced (tests) or already closed
        pass


def _user_error(exc: BaseException) -> bool:
    """Errors of the input, the paths or the machine (not of the code), translated to one line."""
    from bevcore.errors import BevappsError

    return isinstance(exc, (BevappsError, OSError, UnicodeError, MemoryError))


def error_line(exc: BaseException) -> str:
    """One line saying what went wrong, naming the file where the error knows it.

    Args:
        exc: the error (``BevappsError``, ``OSError``, ``UnicodeDecodeError``, ``MemoryError``
            or anything else).

    Returns:
        The message with every run of whitespace collapsed to one space: the message of a
        ``BevappsError``; ``"<file>[ -> <file2>]: <reason>"`` for an ``OSError``; the encoding
        and the first bad byte for a decode error; ``"out of memory …"``; else
        ``"<Type>: <message>"``.
    """
    from bevcore.errors import BevappsError

    if isinstance(exc, BevappsError):
        text = str(exc)
    elif isinstance(exc, OSError):
        reason = "symbolic link loop" if exc.errno == errno.ELOOP else (exc.strerror or str(exc) or type(exc).__name__)
        files = [str(f) for f in (exc.filename, exc.filename2) if f is not None]
        text = f"{' -> '.join(files)}: {reason}" if files else reason
    elif isinstance(exc, UnicodeDecodeError):
        text = f"input is not {exc.encoding} text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})"
    elif isinstance(exc, MemoryError):
        text = f"out of memory ({exc})" if str(exc) else "out of memory"
    else:
        text = f"{type(exc).__name__}: {exc}"
    return " ".join(text.split())  # one line, whatever the message held


if __name__ == "__main__":
    sys.exit(main())
