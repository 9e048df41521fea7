"""The command line: every sub-command registers, and parsing imports neither torch nor rerun."""

from __future__ import annotations

import subprocess
import sys

from bevapps.cli import COMMAND_MODULES, build_parser


def test_help_lists_every_command():
    parser = build_parser()
    names = set(parser._subparsers._group_actions[0].choices)
    for expected in ("demo", "rasterise", "track", "eval-track", "bench", "replay"):
        assert expected in names


def test_parsing_imports_neither_torch_nor_rerun():
    code = ("import sys; from bevapps.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", f"importing the commands pulled in {out.strip()} ({COMMAND_MODULES})"


def test_export_infer_sources_match_the_library():
    from bevapps.commands import export_infer
    from bevapps.forecast_data import TRACK_SOURCES

    assert export_infer.TRACK_SOURCES == TRACK_SOURCES
