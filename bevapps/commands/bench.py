"""``bevapps bench TARGET``: throughput benchmarks (figures, not tests)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bevapps.commands.common import REPEATS, THREADS, add_kitti_args, check_outputs, count, open_dataset
from bevapps.commands.layout_cmds import register_bench_target as register_layout_target
from bevcore.files import atomic_write_text


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="throughput benchmarks of each stage (frames/s on this machine)",
                       description="Throughput benchmarks. They print figures; tests never assert times.")
    targets = p.add_subparsers(dest="bench_target", metavar="TARGET", required=True)

    t = targets.add_parser("tracking", help="frames/s of blobs + association (+ Kalman) on one core",
                           description="Time the tracking stage on rasterised KITTI occupancy, pinned to one "
                           "CPU core: blobs alone (the paper's and the default preset's blob settings), + greedy "
                           "IoU (paper), + Hungarian, + Kalman and ego motion (default). The variants take turns "
                           "sequence by sequence; best of --repeat turns; wall-clock and CPU-time rates, and the "
                           "default preset's rate as a fraction of blob extraction alone.")
    add_kitti_args(t)
    t.add_argument("--repeat", type=REPEATS, default=3, help="runs per variant; the best counts (default 3)")
    t.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    t.set_defaults(handler=run_tracking)

    lg = targets.add_parser("logging", help="frames/s of Rerun logging of a typical frame to an .rrd",
                            description="Log a typical frame (layout, 5 detections and tracks with trails, "
                            "a 30-step forecast, scalars) to a temporary .rrd; wall-clock and CPU-time rates "
                            "and bytes per frame.")
    lg.add_argument("--frames", type=count(1, 100_000, "frames; a few hundred give a stable rate"), default=300,
                    help="frames to log (default 300)")
    lg.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    lg.set_defaults(handler=run_logging)

    a = targets.add_parser("all", help="every stage in one table (tracking, logging, layout, forecast)",
                           description="One table of each stage's throughput on this machine: tracking (one "
                           "pinned core), Rerun logging and its overhead on the tracking pipeline, the layout "
                           "network at 512² (CPU, and GPU when present) and, when installed, the forecaster.")
    add_kitti_args(a)
    a.add_argument("--repeat", type=REPEATS, default=2, help="runs per measurement; the best counts (default 2)")
    a.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    a.set_defaults(handler=run_all)

    fc = targets.add_parser("forecast", help="ms per call of the forecaster: 1 s pre-conditioning + 3 s roll-out",
                            description="Time the packaged ConvLSTM-ENet forecaster: 10 pre-conditioning frames "
                            "(1 s) and a 30-step roll-out (3 s) in one batched call, for each --targets batch size, "
                            "on CPU with --threads torch threads and on CUDA when available. Best of --repeat "
                            "calls (docs/forecasting.md has the figures).")
    fc.add_argument("--targets", type=count(1, 1024, "targets per batched call"), action="append", default=None,
                    metavar="B",
                    help="batch size (targets per call); repeat for several (default 1 and 8)")
    fc.add_argument("--repeat", type=REPEATS, default=10, help="calls per row; the best counts (default 10)")
    fc.add_argument("--threads", type=THREADS, default=1, help="torch CPU threads (default 1)")
    fc.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    fc.add_argument("--kitti-root", type=Path, default=None,
                    help="root of the real sequence the online row runs on (default: the bundled sample)")
    fc.add_argument("--seq", default="0000", metavar="NNNN",
                    help="sequence of the online row: bevapps forecast --every 1 --source labels on it, tracking "
                    "+ adapter + forecaster, 1 thread (default 0000)")
    fc.add_argument("--no-online", action="store_true", help="skip the online row")
    fc.set_defaults(handler=run_forecast)

    tu = targets.add_parser("tuning", help="leave-one-sequence-out cross-validation of the tracker's constants",
                            description="The tuning protocol of docs/tracking.md: the default preset's sigma_h "
                            "(= sigma_high), min_hits and max_age, each at 0.75, 1 and 1.25 times its value (27 "
                            "settings), run on every sequence (rasterised once); per held-out sequence the setting "
                            "with the best pooled MOTA (then IDF1, then the default) on the others is scored on it. "
                            "Class Car the devkit's way: only Car-typed tracks are scored. Prints the folds, their "
                            "mean and pooled held-out MOTA/IDF1/HOTA, the sensitivity table (one constant at a time, "
                            "all sequences) and the default's Car-typed against all-types MOTA. --constants rules "
                            "runs the same protocol over the last tuning round's detections rules instead: sigma_high (birth; "
                            "0 = one pass), min_hits and final_confirmation, each at its value before that round and "
                            "at the default (numbers also at +-25 %; 24 settings).")
    add_kitti_args(tu, source=False)
    tu.add_argument("--source", choices=("labels", "detections"), action="append", default=None,
                    help="source to cross-validate on; repeat for both (default labels and detections)")
    tu.add_argument("--constants", choices=("main", "rules"), default="main",
                    help="main: sigma_h, min_hits, max_age (default); rules: sigma_high, min_hits, "
                    "final_confirmation")
    tu.add_argument("--json", type=Path, default=None, help="also write the folds and sensitivity rows as JSON")
    tu.set_defaults(handler=run_tuning)

    register_layout_target(targets)  # `bench layout` lives beside the layout commands


def run_tuning(args: argparse.Namespace) -> int:
    """``bench tuning``: the cross-validation and sensitivity tables, per source."""
    from bevapps.bench import tuning
    from bevapps.tracking_run import RUN_PRESETS

    dataset, seqs = open_dataset(args)
    check_outputs(args)
    base = RUN_PRESETS["default"]
    constants, grid = tuning.GRIDS[args.constants]
    settings, base_setting = grid(base)
    out = {}
    for source in args.source or ["labels", "detections"]:
        table = tuning.score_settings(dataset, seqs, source, settings, base, constants)
        folds = tuning.leave_one_out(table, base_setting)
        sens = tuning.sensitivity(table, base_setting, constants)
        every = tuning.score_settings(dataset, seqs, source, [base_setting], base, constants,
                                      typed=False)[base_setting]
        typed_p, all_p = tuning.pooled(list(table[base_setting].values())), tuning.pooled(list(every.values()))
        print(f"\n{source}: leave-one-sequence-out over {len(seqs)} sequences, {len(settings)} settings "
              f"of {'/'.join(constants)} (default {'/'.join(f'{v:g}' for v in base_setting)})")
        print(tuning.format_folds(folds, constants))
        print(f"{source}: held-out sequences with the folds' settings (chosen) and the default (base)")
        print(tuning.format_summary(folds))
        print(f"{source}: sensitivity, all sequences, one constant at a time (* the default)")
        print(tuning.format_sensitivity(sens, base_setting, constants))
        print(f"{source}: default preset, class Car: Car-typed MOTA {typed_p['MOTA']:.4f} (IDF1 {typed_p['IDF1']:.4f}, "
              f"HOTA {typed_p['HOTA']:.4f}), all types MOTA {all_p['MOTA']:.4f} (IDF1 {all_p['IDF1']:.4f})")
        out[source] = {"constants": list(constants),
                       "folds": [{"seq": f.seq, "setting": list(f.setting), "train_MOTA": f.train_mota,
                                  "held": tuning.pooled([f.held]), "held_default": tuning.pooled([f.held_base])}
                                 for f in folds],
                       "sensitivity": [{"constant": n, "value": v, **p} for n, v, p in sens],
                       "default_car_typed": typed_p, "default_all_types": all_p}
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(out, indent=2) + "\n")
    return 0


def run_tracking(args: argparse.Namespace) -> int:
    from bevapps.bench import bench_tracking, format_rows, pin_to_one_core, tracking_ratio

    dataset, seqs = open_dataset(args)
    check_outputs(args)
    with pin_to_one_core() as note:
        rows = bench_tracking(dataset, seqs, args.source, max(1, args.repeat))
    print(f"tracking benchmark on {dataset.root} ({note})")
    print(format_rows(rows))
    wall, cpu = tracking_ratio(rows)
    print(f"default preset / blobs only: {100 * wall:.1f} % (wall), {100 * cpu:.1f} % (CPU)")
    if args.json is not None:
        atomic_write_text(args.json, json.dumps([r.to_dict() for r in rows], indent=2) + "\n")
    return 0


def run_logging(args: argparse.Namespace) -> int:
    from bevapps.bench import bench_logging

    check_outputs(args)
    figures = bench_logging(frames=args.frames)
    print(f"logging: {int(figures['frames'])} frames, {figures['frames_per_s']:.0f} frames/s "
          f"({figures['ms_per_frame']:.2f} ms/frame), {figures['frames_per_cpu_s']:.0f} frames/CPU-s, "
          f"{figures['bytes_per_frame'] / 1024:.1f} KB/frame in the .rrd")
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(figures, indent=2) + "\n")
    return 0


def run_all(args: argparse.Namespace) -> int:
    """``bench all``: one table, one row per measured figure."""
    from bevapps import bench
    from bevapps.bench import bench_logging

    dataset, seqs = open_dataset(args)
    check_outputs(args)
    repeat = max(1, args.repeat)
    rows: list[dict] = []
    with bench.pin_to_one_core() as note:
        for r in bench.bench_tracking(dataset, seqs, "labels", repeat):
            rows.append({"stage": "tracking", "what": r.what, "rate": r.frames_per_cpu_s, "unit": "frames/CPU-s",
                         "notes": f"{r.frames_per_s:.0f} frames/s wall; {note}"})
    figures = bench_logging(frames=300)
    rows.append({"stage": "logging", "what": "typical frame to .rrd", "rate": figures["frames_per_s"],
                 "unit": "frames/s", "notes": f"{figures['bytes_per_frame'] / 1024:.1f} KB/frame"})
    overhead = bench.bench_logging_overhead(dataset, seqs, repeat=repeat)
    rows.append({"stage": "logging", "what": "overhead on the tracking pipeline (--rrd)",
                 "rate": 100 * overhead["overhead_fraction"], "unit": "% wall time",
                 "notes": f"{overhead['pipeline_s']:.2f} s → {overhead['pipeline_with_rrd_s']:.2f} s for "
                          f"{overhead['frames']} frames; {overhead['rrd_bytes_per_frame'] / 1024:.1f} KB/frame"})
    from bevapps.bench import bench_layout

    for r in bench_layout([512], batch_size=[1], iterations=3, warmup=1, gpu_compile=False):
        rows.append({"stage": "layout", "what": f"{r.network} {r.size_px}² batch {r.batch_size} {r.dtype}",
                     "rate": r.images_per_s, "unit": f"images/s ({r.device})", "notes": ""})
    for r in bench.bench_forecast((1, 8), repeat=5 * repeat):
        rows.append({"stage": "forecast", "what": f"1 s + 3 s roll-out, {r.targets} target(s), {r.threads} threads",
                     "rate": r.ms_per_call, "unit": f"ms/call ({r.device})",
                     "notes": f"{r.targets_per_s:.1f} targets/s; median {r.ms_per_call_median:.1f} ms"})
    width = max(len(r["what"]) for r in rows)
    print(f"{'stage':9s} {'what':{width}s} {'rate':>10s}  unit")
    for r in rows:
        print(f"{r['stage']:9s} {r['what']:{width}s} {r['rate']:10.1f}  {r['unit']}  {r['notes']}")
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(rows, indent=2) + "\n")
    return 0


def run_forecast(args: argparse.Namespace) -> int:
    from bevcore.errors import BevappsError

    targets = tuple(args.targets or (1, 8))
    if min(targets) < 1 or args.repeat < 1 or args.threads < 1:
        raise BevappsError(f"--targets, --repeat and --threads must be >= 1, got {targets}, {args.repeat}, "
                           f"{args.threads}")
    from bevapps.bench import bench_forecast, format_forecast_rows

    check_outputs(args)
    rows = bench_forecast(targets, args.repeat, args.threads)
    print("forecast benchmark: ConvLSTM-ENet (packaged weights), 1 s pre-conditioning + 3 s roll-out per call")
    print(format_forecast_rows(rows))
    out = [r.to_dict() for r in rows]
    if not args.no_online:
        from bevapps.bench import bench_forecast_online, format_online_row
        from bevapps.kitti import KittiTracking, normalise_sequence, sample_root

        dataset = KittiTracking(args.kitti_root if args.kitti_root is not None else sample_root())
        seq = normalise_sequence(args.seq)
        if seq not in dataset.sequences():
            raise BevappsError(f"--seq {seq} not in {dataset.base}; available: {', '.join(dataset.sequences())}")
        online = bench_forecast_online(dataset, seq)
        print(format_online_row(online))
        out.append({"online": online.to_dict()})
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(out, indent=2) + "\n")
    return 0
