"""``bevapps eval-track``: score KITTI tracking results on the BEV ground plane."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bevapps.commands.common import POSITIVE_M, add_kitti_args, check_outputs, open_dataset
from bevapps.evaluation import (VEHICLE_TYPES, class_confusion, evaluate_sequences, format_confusion, format_table,
                                read_results_dir)
from bevapps.kitti import atomic_write_text
from bevapps.viz import Recorder, add_viz_args
from bevcore.errors import BevappsError


def register(sub: argparse._SubParsersAction) -> None:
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
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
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
