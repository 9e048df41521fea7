"""``bevapps demo``: the whole chain on the bundled sample, no arguments needed."""

from __future__ import annotations

import argparse
import os
import re
import time
from pathlib import Path

from bevapps.commands.common import THREADS, WORKERS, check_outputs, cpu_cores, load_layout_model
from bevapps.viz import Recorder, add_viz_args
from bevcore.errors import BevappsError
from bevcore.files import check_only_ours, check_output_names, staged_outputs

FORECAST_EVERY = 10  # one forecast per target per second keeps the demo under a minute on 2 cores
# The synthetic camera scene: a seed never used to train or select the packaged layout network
# (its training, validation and test scenes are seeds 1000, 2000 and 3000; layout/weights/MODEL_CARD.md).
CAMERA_SEED = 7
CAMERA_FRAMES = 80
#: the folders of OUT that a run writes, each replaced as a whole when the new outputs are complete
FOLDERS = ("raster", "tracks", "forecasts", "camera")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole chain on the bundled KITTI sample and print the results",
                       description="On the bundled KITTI sample: rasterise the ground truth and the PointRCNN "
                       "detections into BEV occupancy, track vehicles on both (default preset), forecast every "
                       f"tracked vehicle 3 s ahead once a second (ConvLSTM-ENet through the INFER-style "
                       "adapter, on the detections), and print the tracking and forecasting tables. Then the "
                       "camera chain on a short seeded synthetic scene: rendered camera images → the packaged "
                       "MonoLayout → tracking → forecasting, scored against the scene's ground truth beside the "
                       "oracle layout. Writes everything under --out, with a Rerun replay OUT/demo.rrd, renamed "
                       "into place together at the end: an error or an interrupt leaves an earlier run's outputs "
                       "as they were.")
    p.add_argument("--kitti-root", type=Path, default=None, help="KITTI root (default: the bundled sample)")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default ./demo_out)")
    add_viz_args(p)
    p.add_argument("--no-rrd", action="store_true", help="do not write OUT/demo.rrd")
    p.add_argument("--threads", type=THREADS, default=1,
                   help="torch CPU threads for the networks (default 1: more threads on a busy machine were "
                   "many times slower)")
    p.add_argument("--workers", type=WORKERS, default=None,
                   help="processes for the layout network of the camera chain, one torch thread each (default: "
                   "2 where this process may use 2 cores or more, else 1; the layouts are the same)")
    p.add_argument("--no-camera", action="store_true", help="skip the synthetic camera-image chain")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from bevapps.kitti import KittiTracking, sample_root
    from bevapps.tracking_run import RUN_PRESETS
    from layout.grid import BevGrid

    dataset = KittiTracking(args.kitti_root or sample_root())
    grid = BevGrid()
    config = RUN_PRESETS["default"]
    t0 = time.perf_counter()
    print(f"KITTI root: {dataset.root}  grid: {grid.size}×{grid.size} cells, {grid.res_m} m/cell")
    if args.rrd is None and not args.no_rrd:
        args.rrd = args.out / "demo.rrd"
    rrd_name = _check_earlier(args, dataset.sequences())
    check_outputs(args, out="dir")
    rrd = args.rrd
    # everything is staged and renamed into OUT together at the end: an error, Ctrl-C or SIGTERM
    # leaves an earlier demo's outputs whole (docs/conventions.md)
    with staged_outputs(args.out, "--out") as outs:
        if rrd_name is not None:
            args.rrd = outs.path(rrd_name)
        with Recorder.from_args(args, "bevapps_demo", grid=grid) as recorder:
            _tracking(args, outs.stage, dataset, grid, config)
            offset = _forecasting(args, outs.stage, dataset, grid, config, recorder)
            if not args.no_camera:
                _camera(args, outs.stage, grid, config, recorder, offset)
    args.rrd = rrd
    if args.rrd:
        print(f"replay → {args.rrd}  (bevapps replay {args.rrd})")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    return 0


def _check_earlier(args: argparse.Namespace, seqs: list[str]) -> str | None:
    """Refuse, before any work, an OUT whose replaced folders hold a file the demo does not write;
    return the name of ``--rrd`` when it lies directly in OUT (staged with the rest), else None."""
    from bevapps.synth.writer import SYNTH_FILE

    seq = "|".join([r"[0-9]{4}", *map(re.escape, seqs)])
    own = re.compile(rf"raster/(labels|detections)/({seq})\.npz|tracks/(labels|detections)/({seq})\.txt"
                     rf"|forecasts/({seq})\.jsonl|camera/forecasts/[0-9]{{4}}\.jsonl")

    def ours(rel: str) -> bool:
        if rel.startswith("camera/") and (rel == "camera/synth.json" or SYNTH_FILE.fullmatch(rel[7:])):
            return True  # the synthetic scene's dataset
        return own.fullmatch(rel) is not None

    for name in FOLDERS:
        check_only_ours(args.out / name, lambda rel, top=name: ours(f"{top}/{rel}"), "--out", recursive=True)
    check_output_names(args.out, [("forecast_metrics.json", "the forecast metrics")], "--out")
    if not args.rrd:
        return None
    out, rrd = Path(os.path.realpath(args.out)), Path(os.path.realpath(args.rrd))
    if rrd.parent == out:
        return rrd.name
    if out in rrd.parents and rrd.relative_to(out).parts[0] in FOLDERS:
        raise BevappsError(f"--rrd {args.rrd}: inside {args.out / rrd.relative_to(out).parts[0]}, which the demo "
                           "replaces as a whole; name a file directly in --out or outside it")
    return None


def _tracking(args, root, dataset, grid, config) -> None:
    from bevapps.evaluation import evaluate_sequences, format_table
    from bevapps.io import save_sequence_raster
    from bevapps.kitti import write_results
    from bevapps.sources import rasterise_sequence
    from bevapps.tracking_run import track_sequence

    for source in ("labels", "detections"):
        results = {}
        for seq in dataset.sequences():
            raster = rasterise_sequence(dataset, seq, source, grid, config.raster, progress=True)
            save_sequence_raster(root / "raster" / source / f"{seq}.npz", raster, within=root)
            run_ = track_sequence(dataset, seq, source, config, grid, progress=True, raster=raster)
            write_results(root / "tracks" / source / f"{seq}.txt", run_.results)
            results[seq] = run_.results
            print(f"  {seq} {source:10s}: {raster.num_frames:4d} frames, {len(raster.objects):5d} boxes rasterised, "
                  f"{len(set(run_.results.track_id.tolist())):3d} tracks "
                  f"({raster.num_frames / max(run_.track_seconds, 1e-9):.0f} frames/s tracking)")
        print(f"\ntracking {source} (default preset) → {args.out / 'tracks' / source}")
        print(format_table(evaluate_sequences(dataset, results)))
        print()


def _forecasting(args, root, dataset, grid, config, recorder) -> int:
    from bevapps.commands.train_forecast import run_eval_forecast
    from bevapps.forecasting.run import ForecastRunConfig, forecast_sequence, make_forecaster

    _torch_threads(args.threads)
    forecaster = make_forecaster("model")
    offset = 0
    print(f"forecasting 3 s ahead every {FORECAST_EVERY} frames on the tracked detections "
          f"(ConvLSTM-ENet, packaged weights) → {args.out / 'forecasts'}")
    runs = {}
    for seq in dataset.sequences():
        result = forecast_sequence(dataset, seq, "detections", forecaster, out_dir=root / "forecasts",
                                   track_config=config, run=ForecastRunConfig(every=FORECAST_EVERY), grid=grid,
                                   recorder=recorder, frame_offset=offset, progress=True)
        runs[seq] = {"model": result}
        offset += result.num_frames
        print(f"  {seq}: {len(result.forecasts)} forecasts of {result.targets} vehicles, "
              f"{1000 * result.forecast_seconds / max(result.model_calls, 1):.0f} ms per batched model call")
    from bevapps.commands.train_forecast import seen_sequences
    from bevapps.forecasting.online_eval import ONLINE_BASELINES, OnlineEvalConfig, evaluate_online
    from bevapps.forecasting.online_report import format_online_report

    # the headline: the forecasts just made (and the baselines on the same tracks), against the labels
    print("\nthese forecasts, as users get them (tracked detections → forecaster), against the labelled vehicles:")
    online = evaluate_online(dataset, dataset.sequences(), "detections",
                             {"model": forecaster, **{b: make_forecaster(b) for b in ONLINE_BASELINES}},
                             track_config=config, config=OnlineEvalConfig(every=FORECAST_EVERY), given=runs)
    print(format_online_report(online))
    seen = [s for s in dataset.sequences() if s in seen_sequences()]
    print("\nupper bound: forecasting windows of the ground-truth tracks (1 s observed + 3 s future), model vs "
          "baselines; "
          + (f"NOTE: sequence(s) {', '.join(seen)} were used to train or select the packaged model (training "
             "data, not a test)" if seen else "none of these sequences was used to train or select the packaged "
             "model (they are in its test split)"))
    run_eval_forecast(argparse.Namespace(
        kitti_root=dataset.root, seq=dataset.sequences(), checkpoint=None, config=None, batch_size=16, top_k=5,
        miss_threshold_m=2.0, threads=max(1, args.threads), json=root / "forecast_metrics.json",
        no_progress=False, online=None, preset=None))
    print()
    return offset


def _torch_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(max(1, threads))
    torch.set_flush_denormal(True)  # as `bevapps forecast` runs it: subnormal activations slow CPU convolutions


def _camera(args, root, grid, config, recorder, offset: int) -> None:
    from bevapps.camera_chain import run_camera_chain
    from bevapps.evaluation import format_table
    from bevapps.forecasting.run import ForecastRunConfig, make_forecaster
    from bevapps.tracking_run import RUN_PRESETS

    _torch_threads(args.threads)
    model = load_layout_model(None, "road+vehicle")  # the packaged model, as `bevapps track` runs it
    if model.grid != grid:
        raise BevappsError(f"the packaged layout model's grid {model.grid} is not the demo's {grid}")
    out = args.out / "camera"  # written in root / "camera"
    print(f"camera chain on a synthetic scene (bevapps synth seed {CAMERA_SEED}, {CAMERA_FRAMES} frames, "
          f"never used in training): rendered image → packaged MonoLayout (512 px, road+vehicle) → "
          f"tracking → forecasting → {out}")
    result = run_camera_chain(root / "camera", model, make_forecaster("model"), seed=CAMERA_SEED, frames=CAMERA_FRAMES,
                              track_config=RUN_PRESETS["monolayout"], oracle_config=config,
                              run=ForecastRunConfig(every=FORECAST_EVERY),
                              recorder=recorder, frame_offset=offset, progress=True,
                              workers=args.workers or min(2, cpu_cores()))
    secs = ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items())
    print(f"  {result.num_frames} frames ({secs}); {len(result.forecast.forecasts)} forecasts of "
          f"{result.forecast.targets} vehicles")
    print("\nlayout network on the rendered images vs the scene's BEV ground truth (per-frame IoU, cells > 0.5):")
    for kind, s in result.layout.items():
        print(f"  {kind:8s} mIoU {s.iou:.3f}  pooled IoU {s.iou_pooled:.3f}  precision {s.precision_pooled:.3f}  "
              f"recall {s.recall_pooled:.3f}  ({s.frames_iou} frames scored)")
    print("\ntracking on the predicted vehicle layout (camera → MonoLayout → tracker, preset monolayout):")
    print(format_table(result.tracking))
    print("\ntracking on the rasterised ground truth of the same scene (the oracle layout):")
    print(format_table(result.oracle))
    print()
