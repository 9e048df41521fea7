"""``bevapps replay FILE.rrd``: open a saved replay in the Rerun viewer, or say how to.

With a display (and the ``rerun`` binary of rerun-sdk) the native viewer opens on the
file. Headless, the command prints how to open it elsewhere plus a summary of the file
(entities, timelines, frames), read with ``rerun.chunk.RrdReader``. ``--serve`` hosts the
web viewer of the file on 127.0.0.1 until Ctrl-C.
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

from bevcore.errors import BevappsError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="open a .rrd replay in the Rerun viewer (headless: print how, and what it holds)",
        description="Open FILE.rrd (written by any command's --rrd) in the native Rerun viewer when a "
        "display exists. Headless, print how to open it and a summary of its entities, timelines "
        "and frames. --serve hosts the web viewer on 127.0.0.1 only, until Ctrl-C.",
    )
    p.add_argument("file", type=Path, metavar="FILE.rrd", help="the replay to open")
    p.add_argument("--summary", action="store_true", help="only print the summary; open no viewer")
    p.add_argument("--serve", action="store_true",
                   help="host the web viewer of FILE on 127.0.0.1 (until Ctrl-C) instead of a native window")
    p.add_argument("--web-port", type=int, default=None,
                   help="port of the web viewer with --serve (default 9090, or a free one when taken)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from bevapps.viz import format_summary, has_display, plan_serve, rerun_binary, summarise_rrd

    path: Path = args.file
    summary = summarise_rrd(path)  # validates the file (BevappsError naming it otherwise)
    binary = rerun_binary()

    if args.serve:
        if binary is None:
            raise BevappsError("--serve needs the `rerun` binary of rerun-sdk "
                               "(pip install 'rerun-sdk==0.41.*')")
        plan = plan_serve(web_port=args.web_port)
        print(format_summary(summary))
        print(f"\nweb viewer of {path} on {plan.viewer_url} (this machine only; "
              f"from another machine use an SSH tunnel: ssh -L {plan.web_port}:127.0.0.1:{plan.web_port} "
              f"-L {plan.grpc_port}:127.0.0.1:{plan.grpc_port} HOST) - Ctrl-C to stop", flush=True)
        proc = subprocess.Popen(plan.web_command(binary, str(path.resolve())), stdin=subprocess.DEVNULL)
        try:
            return proc.wait()
        except KeyboardInterrupt:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
            return 0

    if not args.summary and binary is not None and has_display():
        subprocess.Popen([binary, str(path.resolve())], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
        print(f"opened {path} in the Rerun viewer ({summary.frames} frames, "
              f"{len(summary.entities)} entities)")
        return 0

    if not args.summary:
        why = ("no display (DISPLAY/WAYLAND_DISPLAY unset)" if binary is not None
               else "no `rerun` viewer binary found")
        print(f"{why}; to look at this replay:\n"
              f"  - on a machine with a display: `bevapps replay {path}` or `rerun {path}` "
              "(pip install 'rerun-sdk==0.41.*')\n"
              f"  - here, in a browser on this machine or through an SSH tunnel: "
              f"`bevapps replay {path} --serve`, then open the address it prints\n")
    print(format_summary(summary))
    return 0
