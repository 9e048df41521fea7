"""``bevapps eval-track``: score KITTI tracking results on the BEV ground plane."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bevapps.commands.common import POSITIVE_M, add_kitti_args, check_outputs, open_dataset
from bevapps.evaluation import evaluate_sequences, format_table, read_results_dir
from bevapps.kitti import atomic_write_text
from bevapps.viz import Recorder, add_viz_args
from layout.errors import BevappsError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval-track",
        help="MOTA, MOTP, IDF1, ID switches and BEV errors of KITTI tracking results",
        description="Protocol: ground truth = Car objects with x in [-20, 20] m and z in [0, 40] m; "
        "Van, Truck and DontCare are ignored (a prediction on one is neither TP nor FP); "
        "predictions outside the region are dropped; matches by BEV centre distance, 2 m gate.",
    )
    add_kitti_args(p, source=False)
    p.add_argument("--results", type=Path, required=True, help="folder of NNNN.txt results (e.g. from bevapps track)")
    p.add_argument("--gate-m", type=POSITIVE_M, default=2.0, help="match gate in metres (default 2)")
    p.add_argument("--json", type=Path, default=None, help="also write the metrics to this JSON file")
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
    accumulators: dict = {}
    metrics = evaluate_sequences(dataset, results, args.gate_m, accumulators)
    print(format_table(metrics))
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
        atomic_write_text(args.json, json.dumps(metrics, indent=2) + "\n")
        print(f"metrics → {args.json}")
    return 0
