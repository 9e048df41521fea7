"""``bevapps rasterise``: KITTI boxes → BEV vehicle occupancy ``.npz`` files."""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

from bevapps.commands.common import GRID_SIZE, add_kitti_args, check_outputs, number, open_dataset
from bevapps.io import save_sequence_raster
from bevapps.sources import RasterConfig, rasterise_sequence
from bevcore.files import check_only_ours, check_output_names, staged_outputs
from layout.grid import BevGrid
from layout.raster import RASTER_MODES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rasterise",
        help="rasterise KITTI labels or detections into BEV vehicle occupancy (.npz)",
        description="Rasterise ground-truth boxes or 3D detections into the BEV grid. Writes "
        "OUT/NNNN.npz per sequence (vehicle (T,N,N) float32, label_image (T,N,N) int32, "
        "object_* arrays), or OUT/NNNN/FFFFFF.npz per frame with --per-frame.",
    )
    add_kitti_args(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--grid-size", type=GRID_SIZE, default=128, help="cells per side (default 128)")
    p.add_argument("--range-m", type=number(0, 1000, lo_open=True, why="metres in front of the camera"),
                   default=40.0, help="side of the grid in metres (default 40)")
    p.add_argument("--classes", default="Car,Van,Truck", help="comma-separated object types (default Car,Van,Truck)")
    p.add_argument("--min-score", type=number(allow_inf=True), default=float("-inf"),
                   help="drop detections scoring below this")
    p.add_argument("--mode", choices=RASTER_MODES, default="subcell", help="rasterisation mode (default subcell)")
    p.add_argument("--per-frame", action="store_true", help="write one .npz per frame instead of per sequence")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    grid = BevGrid(args.grid_size, args.range_m)
    config = RasterConfig(
        classes=tuple(c.strip() for c in args.classes.split(",") if c.strip()),
        min_score=args.min_score,
        mode=args.mode,
    )
    dataset, seqs = open_dataset(args)
    check_outputs(args, out="dir")
    t0 = time.perf_counter()
    if args.per_frame:  # each sequence folder is replaced as a whole: it may hold only our frames
        for seq in seqs:
            check_only_ours(args.out / seq, _FRAME_NAME.fullmatch, "--out")
    else:
        check_output_names(args.out, [(f"{seq}.npz", f"sequence {seq}") for seq in seqs], "--out")
    # staged and renamed together at the end: an interrupt leaves the earlier grids whole (docs/conventions.md)
    with staged_outputs(args.out, "--out") as outs:
        total_frames = _rasterise_all(args, dataset, seqs, grid, config, outs)
    elapsed = time.perf_counter() - t0
    print(f"rasterised {total_frames} frames of {len(seqs)} sequence(s) in {elapsed:.2f} s "
          f"({total_frames / max(elapsed, 1e-9):.0f} frames/s, writing included) → {args.out}")
    return 0


#: the files of a ``--per-frame`` sequence folder
_FRAME_NAME = re.compile(r"[0-9]{6}\.npz")


def _rasterise_all(args, dataset, seqs, grid, config, outs) -> int:
    """Rasterise and write (into ``outs``) every sequence; print a line each; return the frames."""
    total_frames = 0
    for seq in seqs:
        raster = rasterise_sequence(dataset, seq, args.source, grid, config, progress=True)
        if args.per_frame:
            folder = outs.path(seq)
            folder.mkdir(exist_ok=True)
            for t in range(raster.num_frames):
                save_sequence_raster(folder / f"{t:06d}.npz", raster, frames=slice(t, t + 1), within=outs.stage)
        else:
            save_sequence_raster(outs.path(f"{seq}.npz"), raster, within=outs.stage)
        occupied = (raster.vehicle > 0.5).sum(axis=(1, 2)).mean() * grid.cell_area_m2
        print(
            f"{seq}: {raster.num_frames} frames, {len(raster.objects)} {args.source} boxes, "
            f"mean occupied area {occupied:.1f} m² per frame"
        )
        total_frames += raster.num_frames
    return total_frames
