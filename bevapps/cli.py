"""The ``bevapps`` command line: a thin layer that parses arguments and calls library code.

Each sub-command lives in a module of :mod:`bevapps.commands` exposing
``register(subparsers)``; the module's handler receives the parsed namespace and turns it
into plain typed arguments for the library (namespaces are never passed further down).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from layout.errors import BevappsError

# Sub-command modules, in the order `bevapps --help` lists them.
COMMAND_MODULES = [
    "bevapps.commands.demo",
    "bevapps.commands.rasterise",
    "bevapps.commands.track",
    "bevapps.commands.eval_track",
    "bevapps.commands.bench",
    "bevapps.commands.layout_cmds",
    "bevapps.commands.export_infer",
    "bevapps.commands.train_forecast",
    "bevapps.commands.forecast",
    "bevapps.commands.synth",
    "bevapps.commands.replay",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except BevappsError as exc:
        print(f"bevapps {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bevapps {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
