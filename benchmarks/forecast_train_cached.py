"""Train the forecaster's residual on cached windows (:mod:`forecast.train_cached`).

Two sub-commands, both on one thread:

    # render each split's windows once (the splits of the model card; stride 2 for training)
    python benchmarks/forecast_train_cached.py cache --kitti-root ../shared/data/kitti_tracking \\
        --synth-train out/synth_train --synth-val out/synth_val --synth-test out/synth_test --out out/cache
    # train from the CTRV prior with an offset head, select on the two validation caches
    python benchmarks/forecast_train_cached.py train --cache out/cache --out out/run/convlstm_enet.pt \\
        --offset-head 64 --offset-scale-m 0.1 --freeze-scores --lr 0.001 --batch-size 32 --time-limit-min 40

The splits are fixed (the model card's): real training 0002 0003 0004 0007 0008 (stride 2),
validation 0001 0010, test 0000 0005 0006 0009 (stride 10); synthetic training, validation and
test roots (stride 2, 10, 10). The test caches are written for evaluation only; ``train``
never opens them.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch

from bevapps.commands.train_forecast import load_forecast_configs
from bevapps.forecast_data import make_windows
from bevapps.kitti import KittiTracking
from forecast.model import ConvLSTMENet
from forecast.train_cached import CachedTrainConfig, build_cache, load_cache, save_cache, train_cached

# the CTRV prior: configs/forecast.toml's [adapter], [windows], [model] (offset_head = 0) with torch seed 0 is
# bit for bit the previous packaged model (its output layer is zero: it forecasts exactly the ctrv baseline)
PRIOR_CONFIG = Path("configs/forecast.toml")
REAL = {"real_train": (("0002", "0003", "0004", "0007", "0008"), 2), "real_val": (("0001", "0010"), 10),
        "real_test": (("0000", "0005", "0006", "0009"), 10)}


def cache(args: argparse.Namespace) -> None:
    adapter, windows, model_config, _ = load_forecast_configs(PRIOR_CONFIG)
    model = ConvLSTMENet(model_config)
    args.out.mkdir(parents=True, exist_ok=True)
    kitti = KittiTracking(args.kitti_root)
    jobs = [(name, kitti, list(seqs), stride) for name, (seqs, stride) in REAL.items()]
    for name, root, stride in (("synth_train", args.synth_train, 2), ("synth_val", args.synth_val, 10),
                               ("synth_test", args.synth_test, 10)):
        if root is not None:
            ds = KittiTracking(root)
            jobs.append((name, ds, ds.sequences(), stride))
    for name, ds, seqs, stride in jobs:
        t0 = time.monotonic()
        data = make_windows(ds, seqs, adapter, dataclasses.replace(windows, stride_frames=stride),
                            grid=model_config.grid)
        c = build_cache(model, data)
        save_cache(c, args.out / f"{name}.pt")
        print(f"{name}: {len(c)} windows of {len(seqs)} sequence(s), stride {stride}, {time.monotonic() - t0:.0f} s",
              flush=True)


def train(args: argparse.Namespace) -> None:
    adapter, windows, model_config, _ = load_forecast_configs(PRIOR_CONFIG)
    model_config = dataclasses.replace(model_config, offset_head=args.offset_head,
                                       offset_scale_m=args.offset_scale_m)
    if args.init:
        init = ConvLSTMENet.load(args.init)
    else:
        torch.manual_seed(0)
        init = ConvLSTMENet(dataclasses.replace(model_config, offset_head=0))
    torch.manual_seed(args.seed)
    model = ConvLSTMENet(model_config)
    missing = model.load_state_dict(init.state_dict(), strict=False)
    if missing.unexpected_keys:
        raise SystemExit(f"--init has keys this model lacks: {missing.unexpected_keys[:5]}")
    if args.freeze_scores:  # the decoder's scores stay zero: the heatmap is the prior at the learned centre
        for p in model.decoder.parameters():
            p.requires_grad_(False)
    parts = {"real": (load_cache(args.cache / "real_train.pt"), args.real_weight)}
    if args.synth_weight > 0:
        parts["synth"] = (load_cache(args.cache / "synth_train.pt"), args.synth_weight)
    val = {"real": load_cache(args.cache / "real_val.pt"), "synth": load_cache(args.cache / "synth_val.pt")}
    config = CachedTrainConfig(iterations=args.iterations, time_limit_min=args.time_limit_min,
                               batch_size=args.batch_size, lr=args.lr, huber_delta_m=args.huber_delta_m,
                               real_weight=args.real_weight, val_every_iterations=args.val_every, seed=args.seed,
                               train_sequences=REAL["real_train"][0], val_sequences=REAL["real_val"][0],
                               synth_train_root=str(args.synth_train_root), synth_val_root=str(args.synth_val_root))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    log_path = args.out.with_suffix(".log")
    with open(log_path, "a", encoding="utf-8") as f:
        def log(msg: str) -> None:
            line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
            print(line, flush=True)
            f.write(line + "\n")
            f.flush()

        log(f"train_cached: {', '.join(f'{k} {len(c)} windows × {w}' for k, (c, w) in parts.items())}; "
            f"val {', '.join(f'{k} {len(c)}' for k, c in val.items())}; init {args.init or 'the CTRV prior'}; "
            f"model offset_head {args.offset_head} scale {args.offset_scale_m} m; decoder frozen {args.freeze_scores}; "
            f"{config}")
        train_cached(model, parts, val, adapter, config, args.out,
                     extra={"windows": dataclasses.asdict(windows)}, log=log)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cache")
    c.add_argument("--kitti-root", type=Path, required=True)
    c.add_argument("--synth-train", type=Path)
    c.add_argument("--synth-val", type=Path)
    c.add_argument("--synth-test", type=Path)
    c.add_argument("--out", type=Path, required=True)
    t = sub.add_parser("train")
    t.add_argument("--cache", type=Path, required=True)
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--init", type=Path, default=None, help="default: the CTRV prior (seed 0, zero output layer)")
    t.add_argument("--offset-head", type=int, default=64)
    t.add_argument("--offset-scale-m", type=float, default=0.1)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--batch-size", type=int, default=32)
    t.add_argument("--iterations", type=int, default=100_000)
    t.add_argument("--time-limit-min", type=float, default=60.0)
    t.add_argument("--huber-delta-m", type=float, default=1.0)
    t.add_argument("--real-weight", type=float, default=3.0)
    t.add_argument("--synth-weight", type=float, default=1.0)
    t.add_argument("--val-every", type=int, default=50)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--freeze-scores", action="store_true",
                   help="keep the decoder (its zero output layer) fixed: only the offset head moves the forecast")
    t.add_argument("--synth-train-root", type=Path, default=Path("out/synth_train"))
    t.add_argument("--synth-val-root", type=Path, default=Path("out/synth_val"))
    args = p.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    cache(args) if args.cmd == "cache" else train(args)


if __name__ == "__main__":
    main()
