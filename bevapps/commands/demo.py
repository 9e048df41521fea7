"""``bevapps demo``: the whole chain on the bundled sample, no arguments needed."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bevapps.commands.common import bundled_kitti_root
from bevapps.io import save_sequence_raster
from bevapps.kitti import KittiTracking
from bevapps.sources import RasterConfig, rasterise_sequence
from layout.grid import BevGrid


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline on the bundled KITTI sample and print a summary")
    p.add_argument("--kitti-root", type=Path, default=None, help="KITTI root (default: the bundled sample)")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default ./demo_out)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    dataset = KittiTracking(args.kitti_root or bundled_kitti_root())
    grid = BevGrid()
    t0 = time.perf_counter()
    print(f"KITTI root: {dataset.root}  grid: {grid.size}×{grid.size} cells, {grid.res_m} m/cell")
    for seq in dataset.sequences():
        for source, config in (("labels", RasterConfig()), ("detections", RasterConfig(min_score=0.0))):
            raster = rasterise_sequence(dataset, seq, source, grid, config, progress=True)
            path = save_sequence_raster(args.out / source / f"{seq}.npz", raster)
            occupied = raster.vehicle > 0.5
            on_grid = grid.contains(raster.objects.centre_xz_m).sum()
            print(
                f"  {seq} {source:10s}: {raster.num_frames:4d} frames, {len(raster.objects):5d} boxes "
                f"({on_grid} centred on the grid), mean occupancy {occupied.mean() * 100:.2f} % of cells → {path}"
            )
    print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return 0
