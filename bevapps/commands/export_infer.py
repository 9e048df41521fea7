"""``bevapps export-infer``: INFER's on-disk training layout from KITTI tracks."""

from __future__ import annotations

import argparse
from pathlib import Path

from bevapps.choices import TRACK_ORIGINS
from bevapps.commands.common import add_kitti_args, check_outputs, count, open_dataset


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export-infer",
        help="write INFER's training layout (per-frame PNG channels + CSV) from KITTI tracks",
        description="Make forecasting windows (1 s observed + 3 s future by default) from KITTI "
        "ground-truth tracks or tracker results and write them in the folder layout of the official "
        "INFER code (talsperre/INFER): lane/ obstacles/ road/ NNNN/FFFFFF.png, target/ targetGT/ "
        "non-gaussian/ vehicles/ NNNN/FFFFFF/VVVVVV.png (256x256 at 0.5 m, 8-bit) and windows.csv "
        "(sequence vehicleId startFrame endFrame numFrames). Lane and obstacles are zeros; road too unless "
        "the root has bev/road/NNNN_FFFFFF.png layouts (bevapps synth writes them).",
    )
    add_kitti_args(p, source=False)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="forecast config (TOML; its [adapter] and [windows] tables are used)",
    )
    p.add_argument(
        "--tracks",
        choices=TRACK_ORIGINS,
        default="labels",
        help="target tracks: ground truth (labels, default) or tracker results (results)",
    )
    p.add_argument(
        "--results-dir",
        type=Path,
        default=None,
        help="folder of NNNN.txt KITTI tracking results (with --tracks results)",
    )
    p.add_argument(
        "--stride", type=count(1, 100_000, "frames (the longest sequence a reader accepts)"), default=None,
        help="frames between window starts (overrides the config)"
    )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from bevapps.forecasting.data import export_infer, load_forecast_data_config

    dataset, seqs = open_dataset(args)
    adapter, windows = load_forecast_data_config(args.config)
    check_outputs(args, out="dir")
    if args.stride is not None:
        windows = replace(windows, stride_frames=args.stride)
    summary = export_infer(
        dataset,
        seqs,
        args.out,
        adapter,
        windows,
        source=args.tracks,
        results_dir=args.results_dir,
        progress=True,
    )
    print(
        f"exported {summary.windows} windows of {len(seqs)} sequence(s): {summary.frame_pngs} per-frame and "
        f"{summary.vehicle_pngs} per-vehicle PNGs in {summary.seconds:.1f} s → {summary.out_dir}"
    )
    return 0
