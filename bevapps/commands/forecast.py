"""``bevapps forecast``: track a KITTI sequence and forecast every confirmed track 3 s ahead, online.

torch is imported only when the handler runs (``bevapps --help`` stays light).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bevapps.choices import FORECAST_SOURCES
from bevapps.commands.common import FLIP_AVERAGE_HELP, THREADS, WEIGHTS_HELP, add_kitti_args, check_outputs, count, load_layout_model, \
    open_dataset, torch_device
from bevcore.files import check_output_names, staged_outputs
from bevapps.viz import Recorder, add_viz_args
from bevapps.forecasting.forecasters import FORECAST_METHODS
from bevcore.errors import BevappsError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "forecast",
        help="track vehicles and forecast each confirmed track 3 s ahead, online; writes OUT/NNNN.jsonl",
        description="Rasterise the chosen source of each sequence, track it frame by frame (default tracking "
        "preset) and, at every K-th frame, forecast 3 s (30 steps at 10 Hz) for every confirmed track with at "
        "least 1 s (10 frames) of history, using only frames up to the current one. Writes OUT/NNNN.jsonl, one "
        'line per forecast: {"frame": F, "track_id": ID, "centre_xz_m": [x, z], "future_xz_m": [[x, z], ... 30]}, '
        "every position in the camera frame of F (ego-compensated with the root's poses; without poses the "
        "history stays in each frame's own camera frame and a note says so). Targets with less history are "
        "skipped and counted.",
    )
    add_kitti_args(p, source=False)
    p.add_argument("--source", choices=FORECAST_SOURCES, required=True,
                   help="labels (rasterised ground truth), detections (rasterised PointRCNN detections) or "
                   "monolayout (the layout network on image_02 frames: its vehicle layout is tracked and its "
                   "road layout fills the road channel)")
    p.add_argument("--weights", type=Path, default=None, help="for --source monolayout: " + WEIGHTS_HELP)
    p.add_argument("--flip-average", action=argparse.BooleanOptionalAction, default=None, help=FLIP_AVERAGE_HELP)
    p.add_argument("--method", choices=FORECAST_METHODS, default="model",
                   help="model (ConvLSTM-ENet, default) or a baseline on the same compensated history: "
                   "cv-least-squares (velocity fitted over the observed second), constant-velocity (last "
                   "displacement), kalman-cv, ctrv (constant turn rate)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="forecaster checkpoint for --method model (default: the packaged "
                   "forecast/weights/convlstm_enet_default.pt)")
    p.add_argument("--every", type=count(1, 100_000, "frames (the longest sequence a reader accepts)"), default=1,
                   metavar="K", help="forecast at every K-th frame (default 1)")
    p.add_argument("--out", type=Path, default=Path("forecasts"), help="output folder for NNNN.jsonl "
                   "(default ./forecasts)")
    p.add_argument("--threads", type=THREADS, default=1,
                   help="torch CPU threads (default 1: more threads on a busy machine were many times slower)")
    p.add_argument("--device", default="cpu", help="torch device of the model (default cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_viz_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.every < 1:
        raise BevappsError(f"--every must be a positive integer, got {args.every}")
    if args.threads < 1:
        raise BevappsError(f"--threads must be >= 1, got {args.threads}")
    if args.checkpoint is not None and args.method != "model":
        raise BevappsError(f"--checkpoint is only used with --method model, not --method {args.method}")
    if (args.weights is not None or args.flip_average is not None) and args.source != "monolayout":
        raise BevappsError("--weights and --flip-average are only used with --source monolayout")
    dataset, seqs = open_dataset(args)
    check_outputs(args, out="dir")
    check_output_names(args.out, [(f"{seq}.jsonl", f"sequence {seq}") for seq in seqs], "--out")
    import torch

    from bevapps.forecasting.run import ForecastRunConfig, forecast_sequence, make_forecaster

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    device = torch_device(args.device)
    forecaster = make_forecaster(args.method, args.checkpoint, device)
    model = None
    if args.source == "monolayout":
        model = load_layout_model(args.weights, "road+vehicle", device, args.flip_average)
    run_cfg = ForecastRunConfig(history_frames=forecaster.history_frames, every=args.every)
    total_frames, total_s, t0 = 0, 0.0, time.perf_counter()
    # the JSONL files are staged and renamed together at the end (docs/conventions.md)
    with staged_outputs(args.out, "--out") as outs, Recorder.from_args(args, "bevapps_forecast") as recorder:
        for seq in seqs:
            result = forecast_sequence(dataset, seq, args.source, forecaster, out_dir=outs.stage, run=run_cfg,
                                       recorder=recorder, frame_offset=total_frames, progress=not args.quiet,
                                       model=model)
            total_frames += result.num_frames
            total_s += result.seconds
            _report(seq, result, args.method, outs.final(f"{seq}.jsonl"))
    elapsed = time.perf_counter() - t0
    print(f"forecast ({args.method}, every {args.every} frame(s)): {total_frames} frames of {len(seqs)} "
          f"sequence(s), {total_frames / max(total_s, 1e-9):.1f} frames/s online (tracking + adapter + "
          f"forecaster), {total_frames / max(elapsed, 1e-9):.1f} frames/s whole run → {args.out}")
    if args.rrd:
        print(f"replay → {args.rrd} (bevapps replay {args.rrd})")
    return 0


def _report(seq: str, result, method: str, path) -> None:
    if not result.ego_compensated:
        print(f"{seq}: note: no ego poses in the root: history not ego-compensated (each frame in its own "
              "camera frame), so the forecasts extrapolate motion relative to the ego")
    calls = result.model_calls
    per_call = f", {1e3 * result.forecast_seconds / calls:.1f} ms per {method} call" if calls else ""
    skipped = f", {len(result.skipped_frames)} frame(s) skipped" if result.skipped_frames else ""
    print(f"{seq}: {result.num_frames} frames, {len(result.forecasts)} forecasts of {result.targets} targets "
          f"in {calls} batched calls{per_call}; skipped {result.skipped_short} target-frame(s) with < 1 s of "
          f"history ({len(result.skipped_targets)} targets); {result.frames_per_s:.1f} frames/s{skipped} "
          f"→ {path}")
