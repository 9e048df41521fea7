"""The logging options of the commands: ``--rrd``, ``--spawn``, ``--serve`` (no rerun import)."""

from __future__ import annotations

import argparse
from pathlib import Path

from bevapps.viz.viewer import DEFAULT_WEB_PORT, LOCALHOST

__all__ = ["add_viz_args"]


def add_viz_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--rrd FILE``, ``--spawn`` and ``--serve`` to a command's parser (no rerun import).

    They go into an argument group "logging (Rerun)"; :meth:`Recorder.from_args` reads them.

    Args:
        parser: the command's parser, changed in place.
    """
    g = parser.add_argument_group("logging (Rerun)")
    g.add_argument("--rrd", type=Path, default=None, metavar="FILE",
                   help="save a replay of the run to FILE.rrd (written atomically when the run ends; "
                   "open it with `bevapps replay FILE.rrd`)")
    g.add_argument("--spawn", action="store_true",
                   help="stream the run live to a Rerun viewer window (when a display exists)")
    g.add_argument("--serve", action="store_true",
                   help=f"serve the web viewer on {LOCALHOST} only (http://{LOCALHOST}:{DEFAULT_WEB_PORT}, "
                   "or a free port when taken) while the run lasts and until Ctrl-C after it")
