"""``bevapps demo``: the whole chain on the bundled sample, no arguments needed."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bevapps.commands.common import bundled_kitti_root
from bevapps.evaluation import evaluate_sequences, format_table
from bevapps.io import save_sequence_raster
from bevapps.kitti import KittiTracking, write_results
from bevapps.sources import rasterise_sequence
from bevapps.tracking_run import RUN_PRESETS, track_sequence
from bevapps.viz import Recorder, add_viz_args
from layout.grid import BevGrid


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline on the bundled KITTI sample and print the results",
                       description="Rasterise the bundled KITTI sample's ground truth and PointRCNN detections "
                       "into BEV occupancy, track vehicles on both with the default preset, and print the "
                       "tracking metrics. Everything is written under --out.")
    p.add_argument("--kitti-root", type=Path, default=None, help="KITTI root (default: the bundled sample)")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default ./demo_out)")
    add_viz_args(p)
    p.add_argument("--no-rrd", action="store_true", help="do not write OUT/demo.rrd")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    dataset = KittiTracking(args.kitti_root or bundled_kitti_root())
    grid = BevGrid()
    config = RUN_PRESETS["default"]
    t0 = time.perf_counter()
    print(f"KITTI root: {dataset.root}  grid: {grid.size}×{grid.size} cells, {grid.res_m} m/cell")
    if args.rrd is None and not args.no_rrd:
        args.rrd = args.out / "demo.rrd"
    with Recorder.from_args(args, "bevapps_demo", grid=grid) as recorder:
        _run(args, dataset, grid, config, recorder)
    if args.rrd:
        print(f"replay → {args.rrd}  (bevapps replay {args.rrd})")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return 0


def _run(args, dataset, grid, config, recorder) -> None:
    offset = 0
    for source in ("labels", "detections"):
        results = {}
        for seq in dataset.sequences():
            raster = rasterise_sequence(dataset, seq, source, grid, config.raster, progress=True)
            save_sequence_raster(args.out / "raster" / source / f"{seq}.npz", raster)
            # the replay shows the detections run (real inputs); sequences follow each other
            rec = recorder if source == "detections" else None
            run_ = track_sequence(dataset, seq, source, config, grid, progress=True, raster=raster,
                                  recorder=rec, frame_offset=offset)
            offset += raster.num_frames if rec is not None else 0
            write_results(args.out / "tracks" / source / f"{seq}.txt", run_.results)
            results[seq] = run_.results
            print(f"  {seq} {source:10s}: {raster.num_frames:4d} frames, {len(raster.objects):5d} boxes rasterised, "
                  f"{len(set(run_.results.track_id.tolist())):3d} tracks "
                  f"({raster.num_frames / max(run_.track_seconds, 1e-9):.0f} frames/s tracking)")
        print(f"\ntracking {source} (default preset) → {args.out / 'tracks' / source}")
        print(format_table(evaluate_sequences(dataset, results)))
        print()
