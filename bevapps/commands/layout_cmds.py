"""``bevapps layout``, ``bevapps train-layout``, ``bevapps eval-layout``, and the ``bench layout`` target.

Handlers turn the parsed namespace into plain arguments for :mod:`layout`; torch is only
imported when a handler runs, so ``bevapps --help`` stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from bevapps.commands.common import (
    BATCH_SIZE,
    FLIP_AVERAGE_HELP,
    RATE_HZ,
    REPEATS,
    SEED,
    THREADS,
    WEIGHTS_HELP,
    check_outputs,
    count,
    cpu_cores,
    load_layout_model,
    number,
    torch_device,
)
from bevapps.viz import Recorder, add_viz_args
from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import (
    atomic_write,
    atomic_write_text,
    check_input_file,
    check_output_dir,
    check_output_names,
    read_npz,
)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm")
DEFAULT_CONFIG = Path("configs/layout.toml")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "layout", help="predict road / vehicle BEV layouts from images with MonoLayout",
        description="Run MonoLayout on image files; write one .npz layout (arrays road, vehicle, "
                    "float32 probabilities, plus frame, time_s, grid_size, range_m) and one PNG preview each.")
    p.add_argument("--images", required=True, type=Path, help="an image file or a folder of images")
    p.add_argument("--weights", type=Path, default=None, help=WEIGHTS_HELP)
    p.add_argument("--flip-average", action=argparse.BooleanOptionalAction, default=None, help=FLIP_AVERAGE_HELP)
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--kind", default=None, help="road, vehicle or road+vehicle (needed for a decoder.pth folder)")
    p.add_argument("--batch-size", type=BATCH_SIZE, default=8)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 …")
    p.add_argument("--half", action="store_true", help="float16 inference (CUDA only)")
    p.add_argument("--compile", action="store_true", help="torch.compile the network")
    p.add_argument("--frame-rate-hz", type=RATE_HZ, default=KITTI_FRAME_RATE_HZ,
                   help="time_s = frame / rate (KITTI: 10)")
    add_viz_args(p)
    p.set_defaults(handler=run_layout)

    t = subparsers.add_parser(
        "train-layout", help="train MonoLayout on (image, road, vehicle) pairs",
        description="Train MonoLayout as configured in a TOML file (see configs/layout.toml); "
                    "flags override it. Under torchrun it trains with DistributedDataParallel.")
    t.add_argument("--config", type=Path, default=None, help=f"TOML config (default {DEFAULT_CONFIG} if present)")
    t.add_argument("--data", default=None, help="dataset root ([data] root)")
    t.add_argument("--out", default=None, help="checkpoint folder ([train] out_dir)")
    t.add_argument("--kinds", default=None, help="road, vehicle or road+vehicle ([model] kinds)")
    t.add_argument("--input-size", type=count(128, 4096, "input sides beyond 4096 px do not fit in memory"),
                   default=None, help="square input side, px (multiple of 128)")
    t.add_argument("--epochs", type=count(1, 100_000), default=None)
    t.add_argument("--batch-size", type=BATCH_SIZE, default=None)
    t.add_argument("--lr", type=number(0, 10, lo_open=True, why="a learning rate"), default=None)
    t.add_argument("--seed", type=SEED, default=None)
    t.add_argument("--device", default=None, help="auto, cpu, cuda …")
    t.add_argument("--num-workers", type=count(0, 64, "data-loading processes; each holds a copy of the dataset "
                                                "index and more than a few do not load faster"), default=None)
    t.add_argument("--pretrained-trunk", default=None, help="torchvision resnet18 state dict (.pth) for the trunk")
    t.add_argument("--init-weights", default=None, help="official folder or bevapps checkpoint to start from")
    t.add_argument("--resume", type=Path, default=None, help="continue from a last.pt checkpoint")
    t.add_argument("--train-list", default=None,
                   help="training IDs, one per line, relative to the dataset root ([data] train_list)")
    t.add_argument("--val-data", default=None, help="validation dataset root, all of its IDs ([data] val_root)")
    t.add_argument("--extra-train-data", action="append", default=None, metavar="ROOT",
                   help="another dataset root whose IDs are all training (repeatable; [data] extra_train_roots)")
    t.add_argument("--precision", default=None, choices=["fp32", "bf16"],
                   help="bf16 = autocast with channels-last tensors ([train] precision)")
    t.add_argument("--time-limit-min", type=number(0, 525_600, lo_open=True, why="minutes; a year at most"),
                   default=None,
                   help="stop after this many minutes, saving last.pt to --resume from ([train] time_limit_min)")
    t.add_argument("--threads", type=count(0, cpu_cores, "the CPU cores this process may use (more threads only "
                                                   "compete for them)"), default=None,
                   help="CPU threads (0 = torch's default)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(handler=run_train_layout)

    e = subparsers.add_parser(
        "eval-layout", help="IoU / precision of layouts against ground truth",
        description="Score MonoLayout (or saved .npz predictions) on a dataset in the train-layout format. "
                    "Prints clean scores and those under the official evaluation's empty-frame rules.")
    e.add_argument("--data", required=True, help="dataset root")
    src = e.add_mutually_exclusive_group()
    src.add_argument("--weights", type=Path, help=WEIGHTS_HELP)
    src.add_argument("--predictions", type=Path, help="folder of ID.npz layouts (as `bevapps layout` writes)")
    e.add_argument("--kind", default=None, help="road, vehicle or road+vehicle (default: the model's kinds)")
    e.add_argument("--flip-average", action=argparse.BooleanOptionalAction, default=None, help=FLIP_AVERAGE_HELP)
    e.add_argument("--split", default="val", choices=["train", "val", "all"])
    e.add_argument("--config", type=Path, default=None, help="TOML config whose [data] names the sub-folders")
    e.add_argument("--batch-size", type=BATCH_SIZE, default=8)
    e.add_argument("--device", default="cpu")
    e.add_argument("--json", type=Path, default=None, help="also write the scores as JSON")
    e.set_defaults(handler=run_eval_layout)
    _register_export(subparsers)


def _register_export(subparsers: argparse._SubParsersAction) -> None:
    x = subparsers.add_parser(
        "export-layout", help="write a MonoLayout checkpoint: one file, or the weight average of several",
        description="Load bevapps MonoLayout checkpoints of one configuration and write their uniform "
                    "weight average (weights and batch-norm statistics; one file: that model) without "
                    "the training state; --int8 writes the packaged file's format.")
    x.add_argument("weights", nargs="+", type=Path, help="checkpoint files (.pt, e.g. train-layout's best.pt)")
    x.add_argument("--out", required=True, type=Path, help="the checkpoint file to write")
    x.add_argument("--int8", action="store_true",
                   help="store the weights as int8 with a per-output-channel scale (MonoLayout.save_compact)")
    x.set_defaults(handler=run_export_layout)


def register_bench_target(targets: argparse._SubParsersAction) -> None:
    """Add ``layout`` to the sub-commands of ``bevapps bench`` (called by :mod:`bevapps.commands.bench`)."""
    p = targets.add_parser(
        "layout", help="images/s of MonoLayout and of its bare ResNet-18 trunk",
        description="Time MonoLayout (random weights; speed does not depend on them) and its ResNet-18 trunk "
                    "at each size: CPU fp32, and on CUDA (when available) fp32, fp16, bf16 and fp16 compiled. "
                    "The paper reports 32 fps at 512² on a GTX 1080 Ti.")
    add_bench_layout_arguments(p)
    p.set_defaults(handler=run_bench_layout)


# -- bevapps layout -------------------------------------------------------------------------------


def _image_paths(source: Path) -> list[Path]:
    if source.is_dir():
        paths = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not paths:
            raise InputFormatError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in the folder", source)
        return paths
    if not os.path.lexists(source):
        raise InputFormatError("no such image file or folder", source)
    check_input_file(source, "image file", max_bytes=None)  # a FIFO, device or dangling link: named
    return [source]


def image_frames(paths: list[Path]) -> list[int]:
    """The frame number of each image: the number its name is (``000012.png`` → 12), never its position.

    A folder of numbered images is a sequence: a name that is not a number there is refused,
    and gaps are warned about (those frames are skipped; the others keep their numbers). Where
    no name is a number (``a.png``, ``0000_000012.png``) the frames are the sorted positions.

    Args:
        paths: the images, sorted by name.

    Returns:
        One frame number per path.

    Raises:
        InputFormatError: some names are numbers and this one (named) is not, or two images
            have one number (``7.png``, ``000007.png``).
    """
    numbered = [p for p in paths if p.stem.isascii() and p.stem.isdigit()]
    if not numbered:
        return list(range(len(paths)))
    seen: dict[int, Path] = {}
    for p in paths:
        if p not in numbered:
            raise InputFormatError("not a frame number: in a folder of numbered images (FFFFFF.png) every name is "
                                   "the image's frame number", p)
        if int(p.stem) in seen:
            raise InputFormatError(f"frame {int(p.stem)} twice (also {seen[int(p.stem)].name})", p)
        seen[int(p.stem)] = p
    frames = [int(p.stem) for p in paths]
    order = sorted(frames)
    missing = sorted(set(range(order[0], order[-1] + 1)) - set(frames))
    if missing:
        from bevapps.kitti import describe_frames

        warnings.warn(f"{paths[0].parent}: no image for frame(s) {describe_frames(missing)}; skipped, the other "
                      "frames keep their numbers", stacklevel=2)
    return frames


def preview_rgb(road: np.ndarray, vehicle: np.ndarray) -> np.ndarray:
    """(N, N) probabilities → (N, N, 3) uint8: road grey by probability, occupied vehicle cells red."""
    rgb = np.repeat((np.clip(road, 0, 1) * 140)[..., None], 3, axis=2)
    rgb[vehicle > 0.5] = (230, 40, 30)
    return rgb.astype(np.uint8)


def run_layout(args: argparse.Namespace) -> int:
    import torch
    from PIL import Image

    from bevapps.io import save_npz_atomic

    paths = _image_paths(args.images)
    frames = image_frames(paths)
    check_outputs(args, out="dir")
    # one .npz and one .png per image: two images with one stem (a.png, a.jpg) would overwrite each other
    check_output_names(args.out, [(f"{p.stem}{ext}", p) for p in paths for ext in (".npz", ".png")], "--out")
    device = torch_device(args.device)
    if args.half and device.type != "cuda":
        raise BevappsError(f"--half needs a CUDA device (float16 convolutions are not supported on {device.type})")
    model = load_layout_model(args.weights, args.kind, device=device, flip_average=args.flip_average)
    model.optimise_for_inference(dtype=torch.float16 if args.half else None, compile=args.compile)
    n = 0
    with Recorder.from_args(args, "bevapps_layout", grid=model.grid) as recorder:
        for start in range(0, len(paths), args.batch_size):
            chunk = paths[start:start + args.batch_size]
            layouts = model.predict(chunk, batch_size=args.batch_size, frames=frames[start:start + len(chunk)],
                                    frame_rate_hz=args.frame_rate_hz)
            for path, lay in zip(chunk, layouts):
                save_npz_atomic(args.out / f"{path.stem}.npz", road=lay.road, vehicle=lay.vehicle,
                                frame=np.int64(lay.frame), time_s=np.float64(lay.time_s),
                                grid_size=np.int64(lay.grid.size), range_m=np.float64(lay.grid.range_m),
                                kinds=np.array(model.kinds))
                with atomic_write(args.out / f"{path.stem}.png", "wb") as f:
                    Image.fromarray(preview_rgb(lay.road, lay.vehicle)).save(f, format="PNG")
                if recorder.enabled:
                    with Image.open(path) as im:
                        recorder.log_image(lay.frame, lay.time_s, np.asarray(im.convert("RGB")))
                    recorder.log_layout(lay.frame, lay.time_s, lay.road, lay.vehicle, lay.grid)
                n += 1
    print(f"wrote {n} layout(s) ({'+'.join(model.kinds)}, {model.grid.size}² cells) to {args.out}")
    if args.rrd:
        print(f"replay → {args.rrd}")
    return 0


# -- bevapps train-layout ------------------------------------------------------------------------------


def run_train_layout(args: argparse.Namespace) -> int:
    from layout.train import load_train_config, train_layout

    config_path = args.config if args.config is not None else (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    model: dict[str, Any] = {"kinds": args.kinds}
    if args.input_size is not None:
        model.update(input_height_px=args.input_size, input_width_px=args.input_size)
    overrides = {
        "model": model,
        "data": {"root": args.data, "val_root": args.val_data, "train_list": args.train_list,
                 "extra_train_roots": args.extra_train_data},
        "train": {"out_dir": args.out, "epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr,
                  "seed": args.seed, "device": args.device, "num_workers": args.num_workers,
                  "pretrained_trunk": args.pretrained_trunk, "init_weights": args.init_weights,
                  "progress": False if args.no_progress else None, "precision": args.precision,
                  "time_limit_min": args.time_limit_min, "threads": args.threads},
    }
    config = load_train_config(config_path, overrides)
    check_output_dir(config.train.out_dir, "--out" if args.out is not None else "[train] out_dir")
    history = train_layout(config, resume=args.resume)
    if history and os.environ.get("RANK", "0") == "0":  # under torchrun, rank 0 reports
        last = history[-1]
        summary = ", ".join(f"{k} mIoU {_num(v['iou'])}" for k, v in last.val.items())
        print(f"done: epoch {last.epoch}, loss {last.loss:.4f}, {summary}; checkpoints in {config.train.out_dir}")
    return 0


# -- bevapps export-layout -------------------------------------------------------------------------------


def run_export_layout(args: argparse.Namespace) -> int:
    from layout.network.averaging import average_checkpoints

    model = average_checkpoints(args.weights)
    path = model.save_compact(args.out) if args.int8 else model.save(args.out)
    what = "the average of " + ", ".join(map(str, args.weights)) if len(args.weights) > 1 else str(args.weights[0])
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB{', int8' if args.int8 else ''}): {what}")
    return 0


# -- bevapps eval-layout ---------------------------------------------------------------------------------


def _num(v: float | None) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


def run_eval_layout(args: argparse.Namespace) -> int:
    from layout.metrics import LayoutScorer
    from layout.model_config import parse_kinds
    from layout.train import (
        DataSection,
        LayoutDataset,
        dataset_split_ids,
        evaluate_on_dataset,
        load_train_config,
    )

    check_outputs(args)
    data = load_train_config(args.config).data if args.config is not None else DataSection()
    data = dataclasses.replace(data, root=args.data)
    ids = dataset_split_ids(data, args.split)
    if args.predictions is None:
        model = load_layout_model(args.weights, args.kind, device=torch_device(args.device),
                                  flip_average=args.flip_average)
        kinds = parse_kinds(args.kind) or model.kinds
        dataset = LayoutDataset(data, ids, dataclasses.replace(model.config, kinds=kinds), with_visibility=True)
        scores = evaluate_on_dataset(model, dataset, kinds=kinds, batch_size=args.batch_size, progress=True)
    else:
        kinds = parse_kinds(args.kind) or ("road", "vehicle")
        scores = _score_predictions(args.predictions, data, ids, kinds, LayoutScorer)
    rows = {}
    print(f"{'kind':<8} {'frames':>6} {'mIoU':>7} {'IoU pooled':>10} {'precision':>9} "
          f"{'mIoU (official)':>15} {'prec (official)':>15} {'occluded IoU':>12}")
    for k, v in scores.items():
        c, o = v["clean"], v["official"]
        print(f"{k:<8} {c.frames:>6} {_num(c.iou):>7} {_num(c.iou_pooled):>10} {_num(c.precision):>9} "
              f"{_num(o.iou):>15} {_num(o.precision):>15} {_num(c.iou_occluded):>12}")
        rows[k] = {"clean": c.to_dict(), "official": o.to_dict()}
    if args.json is not None:
        atomic_write_text(args.json, json.dumps({"split": args.split, "frames": len(ids), "scores": rows}, indent=2)
                          + "\n")
    return 0


def _score_predictions(folder: Path, data: Any, ids: list[str], kinds: tuple[str, ...], scorer_cls: Any) -> dict:
    from layout.train import LAYOUT_EXTENSIONS, find_file, read_layout_file

    if not folder.is_dir():
        raise InputFormatError("predictions folder not found", folder)
    root = Path(data.root)
    scorers = {k: {"clean": scorer_cls(), "official": scorer_cls(empty_frames_score_one=True)} for k in kinds}
    for id_ in ids:
        pred_path = folder / f"{id_}.npz"
        if not pred_path.is_file():
            raise InputFormatError(f"no prediction for ID {id_!r}", pred_path)
        _check_predicted_kinds(pred_path, kinds)
        vis_path = find_file(root / data.visible_dir, id_, LAYOUT_EXTENSIONS)
        for k in kinds:
            pred = read_layout_file(pred_path, key=k)
            true_path = find_file(root / getattr(data, f"{k}_dir"), id_, LAYOUT_EXTENSIONS)
            if true_path is None:
                raise InputFormatError(f"no {k} ground truth for ID {id_!r}", root / getattr(data, f"{k}_dir"))
            true = read_layout_file(true_path, pred.shape[0], key=k)
            vis = read_layout_file(vis_path, pred.shape[0], key="visible") if vis_path is not None else None
            for s in scorers[k].values():
                s.update(pred, true, vis)
    return {k: {n: s.result() for n, s in v.items()} for k, v in scorers.items()}


def _check_predicted_kinds(path: Path, kinds: tuple[str, ...]) -> None:
    """`bevapps layout` writes all-zero grids for kinds its model does not predict, and says which it
    predicted in a ``kinds`` entry: refuse to score those zeros."""
    z = read_npz(path, "prediction file")
    predicted = [str(k) for k in z["kinds"]] if "kinds" in z else None
    if predicted is not None:
        absent = [k for k in kinds if k not in predicted]
        if absent:
            raise InputFormatError(f"predictions hold {'+'.join(predicted)} only, not {'+'.join(absent)} "
                                   "(pass --kind)", path)


# -- bevapps bench layout (a target of bevapps.commands.bench) ------------------------------------------------


def add_bench_layout_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bevapps bench layout`` options to ``parser``."""
    parser.add_argument("--sizes", type=count(1, 4096, "input sides beyond 4096 px do not fit in memory"), nargs="+",
                        default=[512], help="square input sides, px (512 1024)")
    parser.add_argument("--batch-size", type=BATCH_SIZE, nargs="+", default=[1], help="batch size(s), e.g. 1 8")
    parser.add_argument("--kind", default="vehicle", help="road, vehicle or road+vehicle")
    parser.add_argument("--iterations", type=REPEATS, default=10)
    parser.add_argument("--warmup", type=count(0, 10_000), default=2)
    parser.add_argument("--threads", type=THREADS, default=None, help="CPU threads (default: torch's)")
    parser.add_argument("--no-gpu", action="store_true", help="CPU only even when CUDA is available")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile GPU run")
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON")


def run_bench_layout(args: argparse.Namespace) -> int:
    """Handler for ``bevapps bench layout`` (options from :func:`add_bench_layout_arguments`)."""
    from bevapps.bench import bench_layout, format_bench

    check_outputs(args)
    results = bench_layout(args.sizes, batch_size=args.batch_size, kinds=args.kind, warmup=args.warmup,
                           iterations=args.iterations, gpu=False if args.no_gpu else None,
                           gpu_compile=not args.no_compile, threads=args.threads)
    print(format_bench(results))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps([r.to_dict() for r in results], indent=2) + "\n")
    return 0
