"""``bevapps synth``: write synthetic driving scenes as a KITTI tracking dataset + BEV ground truth."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from bevapps.commands.common import GRID_SIZE, SEED, check_outputs, count, number
from bevapps.kitti import MAX_FRAMES, KittiTracking
from bevapps.viz import add_viz_args
from bevcore.errors import BevappsError

DEFAULT_CONFIG = Path("configs/synth.toml")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate synthetic driving scenes (KITTI tracking layout + BEV layouts)",
        description="Simulate seeded road scenes with traffic and render them with KITTI's camera. Writes "
        "OUT/label_02, calib, ego_pose_orbslam3, image_02/NNNN/*.png (a KITTI tracking root) and "
        "OUT/bev/{images,road,vehicle,visible}/ID.png with train.txt/val.txt (the train-layout format).",
    )
    p.add_argument("--scenes", type=count(1, 10_000, "sequence names have 4 digits"), required=True,
                   help="number of scenes (sequences 0000 …)")
    p.add_argument("--frames", type=count(1, MAX_FRAMES, "the longest sequence the KITTI readers accept"),
                   required=True, help="frames per scene (10 Hz)")
    p.add_argument("--seed", type=SEED, default=0, help="random seed (default 0); same seed, same bytes")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--config", type=Path, default=None,
                   help=f"TOML with [world], [render], [output] (default {DEFAULT_CONFIG} if present)")
    p.add_argument("--image-scale", type=number(0, 4, lo_open=True, why="4 × KITTI's images are 4968×1500 px"),
                   default=None, help="image size relative to KITTI's 1242×375")
    p.add_argument("--grid-size", type=GRID_SIZE, default=None, help="BEV cells per side (default 128)")
    p.add_argument("--val-scenes", type=count(0, 10_000), default=None,
                   help="scenes held out in bev/val.txt (default 1)")
    p.add_argument("--no-images", action="store_true", help="labels, poses and BEV layouts only (faster)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_viz_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from bevapps.synth.config import load_synth_config
    from bevapps.synth.stats import dataset_statistics
    from bevapps.synth.writer import write_dataset

    check_outputs(args)  # --rrd; --out is checked by write_dataset before any work
    path = args.config if args.config is not None else (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    config = load_synth_config(path)
    render, output = config.render, config.output
    try:
        if args.image_scale is not None:
            render = dataclasses.replace(render, image_scale=args.image_scale)
        if args.grid_size is not None:
            output = dataclasses.replace(output, grid_size=args.grid_size)
        if args.val_scenes is not None:
            output = dataclasses.replace(output, val_scenes=args.val_scenes)
        if args.no_images:
            output = dataclasses.replace(output, images=False)
    except BevappsError as exc:
        raise BevappsError(f"bad option: {exc}") from None
    config = dataclasses.replace(config, render=render, output=output)
    for name in ("scenes", "frames"):
        if getattr(args, name) < 1:
            raise BevappsError(f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.seed < 0:
        raise BevappsError(f"--seed must be a non-negative integer, got {args.seed}")
    if args.val_scenes and args.val_scenes >= args.scenes:  # the default (1) quietly gives 0 for one scene
        raise BevappsError(f"--val-scenes {args.val_scenes} must be below --scenes {args.scenes}: the last "
                           "--val-scenes scenes are the validation list, and at least one scene must be left to train on")
    summary = write_dataset(args.out, args.scenes, args.frames, seed=args.seed, config=config,
                            progress=not args.no_progress)
    if ".." in args.out.parts:  # "NEW/../ds": the folder written, as write_dataset resolved it
        args.out = summary.out
    stats = dataset_statistics(KittiTracking(args.out), classes=("Car",))
    print(f"wrote {summary.scenes} scene(s) × {args.frames} frames = {summary.frames} frames, "
          f"{summary.label_lines} label lines, {summary.images} images → {args.out}")
    print(f"  KITTI tracking root: {args.out} (label_02/, calib/, ego_pose_orbslam3/"
          f"{', image_02/' if summary.images else ''})")
    if config.output.bev:
        folders = ("images/, " if summary.images else "") + "road/, vehicle/, visible/, train.txt, val.txt"
        print(f"  BEV layouts ({config.output.grid_size}² cells, {config.output.range_m:g} m): {args.out / 'bev'} "
              f"({folders})")
    print(f"  cars: {stats.format()}")
    print(f"  {summary.seconds:.1f} s in all, {summary.frames_per_s:.1f} frames/s (simulation "
          f"{summary.simulate_seconds:.1f} s, rendering {summary.render_seconds:.1f} s, the rest writing)")
    if getattr(args, "rrd", None) or getattr(args, "spawn", False) or getattr(args, "serve", False):
        _replay_written(args, config)
    return 0


def _replay_written(args: argparse.Namespace, config) -> None:
    """Log what was written (camera renders, BEV road and vehicle layouts, vehicles per frame),
    scenes one after the other on the timelines, read back from disk."""
    import numpy as np
    from PIL import Image

    from bevapps.viz import Recorder
    from layout.grid import BevGrid

    grid = BevGrid(config.output.grid_size, config.output.range_m)
    dataset = KittiTracking(args.out)
    offset = 0
    with Recorder.from_args(args, "bevapps_synth", grid=grid) as recorder:
        for seq in dataset.sequences():
            n = dataset.num_frames(seq)
            counts = np.bincount(dataset.labels(seq).frame, minlength=n)[:n]
            recorder.log_text(f"scene {seq}: frames {offset}…{offset + n - 1}", frame=offset, time_s=offset / 10)
            images = dataset.image_frames(seq)  # keyed by frame number
            for t in range(n):
                f, ts = offset + t, (offset + t) / 10
                if t in images:
                    with Image.open(images[t]) as im:
                        recorder.log_image(f, ts, np.asarray(im.convert("RGB")))
                bev = [args.out / "bev" / kind / f"{seq}_{t:06d}.png" for kind in ("road", "vehicle")]
                if all(p.is_file() for p in bev):
                    road, vehicle = ((np.asarray(Image.open(p).convert("L")) >= 128).astype(np.float32) for p in bev)
                    recorder.log_layout(f, ts, road, vehicle, grid)
                recorder.log_scalar("synth/vehicles", f, ts, float(counts[t]))
            offset += n
    print(f"replay → {args.rrd}" if args.rrd else "replay streamed")
