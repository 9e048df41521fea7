"""``bevapps track``: KITTI labels or detections → BEV occupancy → blob tracks → KITTI results."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bevapps.commands.common import FLIP_AVERAGE_HELP, SEED, WEIGHTS_HELP, add_kitti_args, check_outputs, load_layout_model, \
    open_dataset, torch_device
from bevcore.files import check_output_names, staged_outputs
from bevapps.kitti import write_results
from bevapps.tracking_run import RUN_PRESETS, TRACK_SOURCES, default_preset, load_track_config, track_sequence
from bevcore.errors import BevappsError
from bevapps.viz import Recorder, add_viz_args
from layout.noise import NOISE_LEVELS, noise_level


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "track",
        help="track vehicles on rasterised BEV occupancy; writes KITTI tracking results",
        description="Rasterise the chosen source of each sequence into the BEV grid, extract "
        "vehicle blobs, track them and write OUT/NNNN.txt in KITTI tracking results format "
        "(type = the track's vehicle class Car/Van/Truck from the footprint, Car with --preset paper; x/z = "
        "blob centre, y = camera height, l/w/rotation_y from the footprint, "
        "h = box height, image fields -1, alpha -10, score = track confidence).",
    )
    add_kitti_args(p, source=False)
    p.add_argument("--source", choices=TRACK_SOURCES, default="labels",
                   help="labels (rasterised ground truth, the oracle layout), detections (rasterised PointRCNN "
                   "detections) or monolayout (the layout network on image_02 frames)")
    p.add_argument("--weights", type=Path, default=None, help="for --source monolayout: " + WEIGHTS_HELP)
    p.add_argument("--flip-average", action=argparse.BooleanOptionalAction, default=None, help=FLIP_AVERAGE_HELP)
    p.add_argument("--device", default="cpu", help="for --source monolayout: torch device (default cpu)")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML file laid over the preset (see configs/tracking.toml); unknown keys are errors")
    p.add_argument("--preset", choices=list(RUN_PRESETS), default=None,
                   help="starting configuration (default: the file's `preset` key, else 'monolayout' for "
                   "--source monolayout and 'default' for the others)")
    p.add_argument("--noise", choices=list(NOISE_LEVELS), default="none",
                   help="degrade the occupancy with the seeded layout-noise model first (robustness "
                   "studies: iou50 / iou30 = vehicle IoU about 0.5 / 0.3); default none")
    p.add_argument("--noise-seed", type=SEED, default=0, help="seed of the noise model (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output folder for NNNN.txt")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_viz_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    config = load_track_config(args.config, args.preset, fallback=default_preset(args.source))
    dataset, seqs = open_dataset(args)
    check_outputs(args, out="dir")
    check_output_names(args.out, [(f"{seq}.txt", f"sequence {seq}") for seq in seqs], "--out")
    args.model = None
    if args.source == "monolayout":
        args.model = load_layout_model(args.weights, "vehicle", device=torch_device(args.device),
                                       flip_average=args.flip_average)
    elif args.weights is not None or args.flip_average is not None:
        raise BevappsError("--weights and --flip-average are only used with --source monolayout")
    total_frames, track_s, t0 = 0, 0.0, time.perf_counter()
    # the result files are staged and renamed together at the end: an interrupt or an error leaves
    # the earlier ones whole (docs/conventions.md)
    with staged_outputs(args.out, "--out") as outs, Recorder.from_args(args, "bevapps_track") as recorder:
        for seq in seqs:
            # sequences follow each other on the replay's timelines
            result = _track_one(args, dataset, seq, config, recorder, total_frames, outs)
            total_frames += result.num_frames
            track_s += result.track_seconds
    elapsed = time.perf_counter() - t0
    print(f"tracked {total_frames} frames of {len(seqs)} sequence(s): blobs + association "
          f"{total_frames / max(track_s, 1e-9):.0f} frames/s, whole run {total_frames / max(elapsed, 1e-9):.0f} "
          f"frames/s (rasterisation and writing included) → {args.out}")
    if args.rrd:
        print(f"replay → {args.rrd} (bevapps replay {args.rrd})")
    return 0


def _track_one(args, dataset, seq, config, recorder, frame_offset, outs):
    """Track and write one sequence (staged in ``outs``); print its line."""
    noise = None if args.noise == "none" else noise_level(args.noise)
    result = track_sequence(dataset, seq, args.source, config, progress=not args.quiet, noise=noise,
                            noise_seed=args.noise_seed, recorder=recorder, frame_offset=frame_offset,
                            model=args.model)
    write_results(outs.path(f"{seq}.txt"), result.results)
    path = outs.final(f"{seq}.txt")
    ids = len(set(result.results.track_id.tolist()))
    skipped = f", {len(result.skipped_frames)} frame(s) skipped" if result.skipped_frames else ""
    print(f"{seq}: {result.num_frames} frames, {ids} tracks, {len(result.results)} boxes "
          f"({result.num_frames / max(result.track_seconds, 1e-9):.0f} frames/s tracking{skipped}) → {path}")
    return result
