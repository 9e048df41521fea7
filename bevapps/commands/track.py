"""``bevapps track``: KITTI labels or detections → BEV occupancy → blob tracks → KITTI results;
``bevapps eval-track``: those results scored on the BEV ground plane."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from bevapps.choices import TRACK_SOURCES
from bevapps.commands.common import FLIP_AVERAGE_HELP, POSITIVE_M, SEED, WEIGHTS_HELP, add_kitti_args, check_outputs, \
    load_layout_model, open_dataset, torch_device
from bevapps.evaluation import (VEHICLE_TYPES, class_confusion, evaluate_sequences, format_confusion, format_table,
                                read_results_dir)
from bevcore.files import atomic_write_text, check_output_names, staged_outputs
from bevapps.kitti import write_results
from bevapps.tracking_run import RUN_PRESETS, default_preset, load_track_config, track_sequence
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
    _register_eval(sub)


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


def _register_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval-track",
        help="MOTA, MOTP, IDF1, HOTA (DetA, AssA, LocA), ID switches and BEV errors of KITTI tracking results",
        description="Protocol, for each class of --classes (default Car), in the KITTI devkit's order: ground "
        "truth = the objects of that class with x in [-20, 20] m and z in [0, 40] m; predictions outside the region "
        "are dropped; per frame, one optimal assignment (BEV centre distance, 2 m gate) of all predictions to the "
        "ground truth and the other vehicle classes first, then a prediction assigned to another class is neither "
        "TP nor FP, and so is an unassigned one of another type, on another class's object, or inside a DontCare "
        "image box. HOTA, DetA, AssA and LocA score the same predictions in BEV with the similarity 1 - d / Z, "
        "Z = 2 x gate (4 m: alpha 0.5 is the 2 m gate); this is not the KITTI leaderboard's image-box HOTA. Also "
        "prints the confusion of labelled class and predicted type.",
    )
    add_kitti_args(p, source=False)
    p.add_argument("--results", type=Path, required=True, help="folder of NNNN.txt results (e.g. from bevapps track)")
    p.add_argument("--gate-m", type=POSITIVE_M, default=2.0, help="match gate in metres (default 2)")
    p.add_argument("--classes", nargs="+", choices=VEHICLE_TYPES, default=["Car"], metavar="CLASS",
                   help=f"vehicle classes to score, one table each ({', '.join(VEHICLE_TYPES)}; default Car)")
    p.add_argument("--json", type=Path, default=None,
                   help="also write the metrics to this JSON file (the first class's rows per sequence and "
                   "'overall'; 'classes' with every class's when several; 'class_confusion')")
    add_viz_args(p)
    p.set_defaults(handler=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    check_outputs(args)
    dataset, seqs = open_dataset(args)
    if not args.seq:  # every sequence that has results
        found = sorted(p.stem for p in args.results.glob("[0-9][0-9][0-9][0-9].txt")) if args.results.is_dir() else []
        unknown = [s for s in found if s not in seqs]
        if unknown:
            if len(unknown) == len(found):
                raise BevappsError(f"{args.results}: results for sequence(s) {', '.join(unknown)} only; "
                                   f"{dataset.base} has {', '.join(seqs) or 'none'}")
            print(f"note: no ground truth for {', '.join(unknown)}; not scored")
        results = read_results_dir(args.results, [s for s in found if s in seqs] or None, dataset)
    else:
        results = read_results_dir(args.results, seqs, dataset)
    classes = list(dict.fromkeys(args.classes))
    accumulators: dict = {}
    by_class = {}
    for i, cls in enumerate(classes):
        by_class[cls] = evaluate_sequences(dataset, results, args.gate_m, accumulators if i == 0 else None, cls)
        print(f"class {cls}")
        print(format_table(by_class[cls]))
    metrics = dict(by_class[classes[0]])
    confusion = class_confusion(dataset, results, args.gate_m)
    print("boxes by labelled class (rows) and predicted type (columns), centres within the gate:")
    print(format_confusion(confusion))
    with Recorder.from_args(args, "bevapps_eval_track") as recorder:
        if recorder.enabled:  # per-frame events as scalars, sequences one after the other
            offset = 0
            for seq, acc in accumulators.items():
                n = dataset.num_frames(seq)
                recorder.log_text(f"sequence {seq}: frames {offset}…{offset + n - 1}", frame=offset, time_s=offset / 10)
                counts = acc.frame_counts(n)
                for t in range(n):
                    for name, values in counts.items():
                        recorder.log_scalar(f"eval/{name}", offset + t, (offset + t) / 10, float(values[t]))
                offset += n
    if args.json is not None:
        if len(classes) > 1:
            metrics["classes"] = by_class
        metrics["class_confusion"] = confusion
        atomic_write_text(args.json, json.dumps(metrics, indent=2) + "\n")
        print(f"metrics → {args.json}")
    return 0
