"""``bevapps train-forecast`` and ``bevapps eval-forecast``: the ConvLSTM-ENet forecaster on KITTI.

The handlers read ``configs/forecast.toml`` (``[adapter]``, ``[windows]``, ``[model]``,
``[train]``; unknown keys are errors), build the adapter's windows from KITTI sequences
and call :mod:`forecast.train.heatmap`; torch is only imported when a handler runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from bevapps.choices import FORECAST_SOURCES
from bevapps.commands.common import BATCH_SIZE, SEED, THREADS, check_outputs, count, number
from bevapps.tracking_run import RUN_PRESETS, default_preset
from bevcore.errors import BevappsError
from bevcore.files import atomic_write_text, check_output_file

DEFAULT_CONFIG = Path("configs/forecast.toml")


def register(subparsers: argparse._SubParsersAction) -> None:
    t = subparsers.add_parser(
        "train-forecast", help="train the ConvLSTM-ENet forecaster on KITTI windows",
        description="Train the forecaster (1 s pre-conditioning, 3 s roll-out) on windows of the INFER-style "
                    "adapter, validating by sequence after each epoch and keeping the best checkpoint at --out "
                    "(plus NAME.last.pt to resume, NAME.log and NAME.toml, the config used). Options override "
                    "the config's [train] table.")
    t.add_argument("--kitti-root", type=Path, default=None, help="KITTI tracking root (default: the bundled sample)")
    t.add_argument("--seq", action="append", default=None, metavar="NNNN",
                   help="training sequence; repeat for several ([train] train_sequences)")
    t.add_argument("--val-seq", action="append", default=None, metavar="NNNN",
                   help="validation sequence; repeat for several ([train] val_sequences)")
    t.add_argument("--config", type=Path, default=None, help=f"TOML config (default {DEFAULT_CONFIG} if present)")
    t.add_argument("--out", type=Path, required=True, help="checkpoint file for the best model (.pt)")
    t.add_argument("--resume", type=Path, default=None, help="continue from a NAME.last.pt file")
    t.add_argument("--epochs", type=count(1, 100_000), default=None)
    t.add_argument("--batch-size", type=BATCH_SIZE, default=None)
    t.add_argument("--lr", type=number(0, 10, lo_open=True, why="a learning rate"), default=None)
    t.add_argument("--seed", type=SEED, default=None)
    t.add_argument("--threads", type=THREADS, default=None, help="torch CPU threads ([train] threads, default 2)")
    t.add_argument("--time-limit-min", type=number(0, 525_600, lo_open=True, why="minutes; a year at most"),
                   default=None, help="stop cleanly after this many minutes")
    t.add_argument("--max-train-windows", type=count(1), default=None, help="train on a seeded subset per epoch")
    t.add_argument("--synth-root", type=Path, default=None,
                   help="bevapps synth root: all its sequences are training windows too ([train] synth_train_root)")
    t.add_argument("--synth-val-root", type=Path, default=None,
                   help="bevapps synth root of validation scenes ([train] synth_val_root)")
    t.add_argument("--init", type=Path, default=None, help="start from these weights (fine-tuning; [train] "
                   "init_checkpoint)")
    t.add_argument("--no-progress", action="store_true", help="no progress bars")
    t.set_defaults(handler=run_train_forecast)

    e = subparsers.add_parser(
        "eval-forecast", help="ADE / FDE / miss rate / INFER top-5 of the forecaster vs baselines",
        description="Roll the forecaster out on the windows of the given sequences (autoregressive, context as "
                    "the adapter config says) and print one table per window set: the model (top-1 and best of "
                    "its top-k candidates), constant velocity fitted over the observed second (cv-least-squares), "
                    "the last displacement (constant-velocity), a constant-velocity Kalman filter and a "
                    "constant-turn-rate model (ctrv), on all windows, on the windows whose whole future stays on "
                    "the grid and on the turning windows; each table ends with the model's ratio to the "
                    "strongest baseline. With --online SOURCE: the forecasts users get from bevapps forecast, "
                    "scored against the labelled vehicles they track.")
    e.add_argument("--kitti-root", type=Path, default=None, help="KITTI tracking root (default: the bundled sample)")
    e.add_argument("--seq", action="append", default=None, metavar="NNNN",
                   help="sequence to evaluate; repeat (default: the checkpoint's validation sequences, or every "
                   "sequence of a root without them; with --online every sequence of the root)")
    e.add_argument("--all-sequences", action="store_true",
                   help="evaluate every sequence of the root (e.g. a bevapps synth root of test scenes)")
    e.add_argument("--checkpoint", type=Path, default=None,
                   help="forecaster checkpoint (default: the packaged forecast/weights/convlstm_enet_default.pt)")
    e.add_argument("--config", type=Path, default=None,
                   help="TOML whose [adapter] and [windows] are used (default: those the checkpoint was trained with)")
    e.add_argument("--batch-size", type=BATCH_SIZE, default=16)
    e.add_argument("--top-k", type=count(1, 100, "heatmap peaks; INFER reports top-5"), default=5,
                   help="heatmap peaks for INFER's metric")
    e.add_argument("--miss-threshold-m", type=number(0, 1000, lo_open=True, why="metres"), default=2.0)
    e.add_argument("--threads", type=THREADS, default=1)
    e.add_argument("--json", type=Path, default=None, help="also write the tables as JSON")
    e.add_argument("--online", choices=FORECAST_SOURCES, default=None,
                   help="score the online path instead (bevapps forecast --source SOURCE, a forecast at every "
                   "frame): the model and the ctrv, cv-least-squares and constant-velocity baselines on the same "
                   "tracks, each forecast tied to a labelled Car/Van/Truck within 2 m at its frame, on the windows "
                   "(sequence, frame, vehicle) every method forecast, the vehicle labelled and on the grid over "
                   "its 1 s + 3 s; tables on all, stationary, straight and turning windows (default sequences: "
                   "every sequence of the root; monolayout runs the packaged layout network on image_02)")
    e.add_argument("--preset", choices=list(RUN_PRESETS), default=None,
                   help="tracking preset of --online (default: 'monolayout' for monolayout, else 'default')")
    e.add_argument("--leaving-grid", action="store_true",
                   help="with --online: also count the windows whose vehicle leaves the grid within the 3 s (on "
                        "the grid over the observed second only; the truth is the label beyond the grid)")
    e.add_argument("--raw-history", action="store_true",
                   help="the network on the centres as observed: no fitted history, no stationary gate "
                   "(forecast.network.conditioning; on by default, as bevapps forecast runs the model)")
    e.add_argument("--pool-sigma-mps", type=number(0, 100, why="a speed in m/s"), default=None, metavar="SIGMA",
                   help="the pull of a frame's standing targets towards their shared motion (m/s; 0: each target its "
                   "own line; default: the packaged 0.2; forecast.network.conditioning)")
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(handler=run_eval_forecast)


# -- configuration ---------------------------------------------------------------------------------


def load_forecast_configs(path: Path | None) -> tuple[Any, Any, Any, Any]:
    """``[adapter]``, ``[windows]``, ``[model]``, ``[train]`` of a forecast TOML (defaults without one)."""
    from bevcore.tomlconfig import dataclass_from_dict, load_toml
    from bevapps.forecasting.data import load_forecast_data_config
    from forecast.network.config import ForecastModelConfig
    from forecast.train.config import ForecastTrainConfig

    adapter, windows = load_forecast_data_config(path)
    data = load_toml(path) if path is not None else {}
    model = dataclass_from_dict(ForecastModelConfig, data.get("model", {}), path, prefix="model.")
    train = dataclass_from_dict(ForecastTrainConfig, data.get("train", {}), path, prefix="train.")
    return adapter, windows, model, train


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise BevappsError(f"cannot write {v!r} to TOML")


def config_toml(sections: dict[str, dict[str, Any]]) -> str:
    """Flat tables → TOML text (what ``tomllib`` reads back to the same values)."""
    out = []
    for name, values in sections.items():
        out.append(f"[{name}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in values.items() if v is not None)
        out.append("")
    return "\n".join(out)


def checked_sequences(dataset: Any, seqs: list[str] | tuple[str, ...], what: str) -> list[str]:
    """``seqs`` normalised (``"1"`` → ``"0001"``); every one must be in ``dataset``.

    Raises:
        BevappsError: naming ``what``, the missing sequences, the root and those available.
    """
    from bevapps.kitti import normalise_sequence

    out = [normalise_sequence(s) for s in seqs]
    available = dataset.sequences()
    missing = [s for s in out if s not in available]
    if missing:
        raise BevappsError(f"{what} {', '.join(missing)} not in {dataset.base}; available: {', '.join(available)}")
    return out


def native_windows(dataset: Any, seqs: list[str], adapter: Any, windows: Any, model_config: Any) -> Any:
    """The forecasting windows of ``seqs`` on the model's grid (:func:`bevapps.forecasting.data.make_windows`).

    Raises:
        BevappsError: if the adapter's grid is not the native one the forecaster runs on.
    """
    from bevapps.forecasting.data import make_windows

    if adapter.grid != "native":
        raise BevappsError(f"the forecaster runs on the adapter's native grid; [adapter] grid = {adapter.grid!r}")
    return make_windows(dataset, seqs, adapter, windows, grid=model_config.grid)


# -- bevapps train-forecast ------------------------------------------------------------------------


def _training_windows(dataset, train_seqs, val_seqs, adapter, windows, model_config, train):
    """train-forecast's training set, validation sets and a description of them (real, then synthetic)."""
    from torch.utils.data import ConcatDataset

    from bevapps.kitti import KittiTracking

    train_parts = []
    real_train = native_windows(dataset, train_seqs, adapter,
                                dataclasses.replace(windows, stride_frames=train.train_stride_frames), model_config)
    train_parts += [real_train] * train.real_repeat
    val_sets = {"real": native_windows(dataset, val_seqs, adapter, windows, model_config)}
    msg = [f"{len(real_train)} real training (stride {train.train_stride_frames}, served "
           f"×{train.real_repeat})", f"{len(val_sets['real'])} real validation (stride {windows.stride_frames})"]
    if train.synth_train_root:
        synth = KittiTracking(train.synth_train_root)
        part = native_windows(synth, synth.sequences(), adapter,
                              dataclasses.replace(windows, stride_frames=train.synth_train_stride_frames), model_config)
        train_parts.append(part)
        msg.append(f"{len(part)} synthetic training from {len(synth.sequences())} scenes of {synth.base} "
                   f"(stride {train.synth_train_stride_frames})")
    if train.synth_val_root:
        synth_val = KittiTracking(train.synth_val_root)
        val_sets["synth"] = native_windows(synth_val, synth_val.sequences(), adapter, windows, model_config)
        msg.append(f"{len(val_sets['synth'])} synthetic validation from {len(synth_val.sequences())} scenes "
                   f"of {synth_val.base}")
    train_set = train_parts[0] if len(train_parts) == 1 else ConcatDataset(train_parts)
    return train_set, val_sets, msg


def run_train_forecast(args: argparse.Namespace) -> int:
    from bevapps.kitti import KittiTracking, sample_root
    from forecast.train.heatmap import last_path, train_forecaster

    out = Path(args.out)
    outputs = {out: "--out", out.with_suffix(".toml"): "its config", out.with_suffix(".log"): "its log",
               last_path(out): "its resume state"}
    if len(outputs) < 4:
        raise BevappsError(f"--out {out}: the checkpoint, its .toml, .log and .last.pt would share a name; "
                           "give a name ending in .pt")
    for path, what in outputs.items():  # all four before any work: no folder, link or special file there
        check_output_file(path, "--out" if what == "--out" else f"--out ({what})")
    config_path = args.config if args.config is not None else (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    adapter, windows, model_config, train = load_forecast_configs(config_path)
    overrides = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
                 "threads": args.threads, "time_limit_min": args.time_limit_min,
                 "max_train_windows": args.max_train_windows,
                 "synth_train_root": str(args.synth_root) if args.synth_root else None,
                 "synth_val_root": str(args.synth_val_root) if args.synth_val_root else None,
                 "init_checkpoint": str(args.init) if args.init else None,
                 "train_sequences": tuple(args.seq) if args.seq else None,
                 "val_sequences": tuple(args.val_seq) if args.val_seq else None,
                 "progress": False if args.no_progress else None}
    try:
        train = dataclasses.replace(train, **{k: v for k, v in overrides.items() if v is not None})
    except (TypeError, ValueError) as exc:
        raise BevappsError(str(exc)) from None
    dataset = KittiTracking(args.kitti_root if args.kitti_root is not None else sample_root())
    train_seqs = checked_sequences(dataset, train.train_sequences, "training sequence(s)")
    val_seqs = checked_sequences(dataset, train.val_sequences, "validation sequence(s)")
    train = dataclasses.replace(train, train_sequences=tuple(train_seqs), val_sequences=tuple(val_seqs))

    log_path = out.with_suffix(".log")
    sections = {"adapter": dataclasses.asdict(adapter), "windows": dataclasses.asdict(windows),
                "model": model_config.to_dict(), "train": train.to_dict()}
    atomic_write_text(out.with_suffix(".toml"),
                      f"# config of the run that wrote {out.name} (bevapps train-forecast)\n" + config_toml(sections))
    with open(log_path, "a", encoding="utf-8") as log_file:

        def log(msg: str) -> None:
            line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
            print(line, flush=True)
            log_file.write(line + "\n")
            log_file.flush()

        log(f"bevapps train-forecast: train {', '.join(train_seqs)}; validate {', '.join(val_seqs)}; "
            f"root {dataset.base}; config {config_path or 'defaults'}")
        t0 = time.monotonic()
        train_set, val_sets, msg = _training_windows(dataset, train_seqs, val_seqs, adapter, windows, model_config, train)
        log(f"windows: {'; '.join(msg)}; built in {time.monotonic() - t0:.1f} s")
        history = train_forecaster(model_config, train, adapter, train_set, val_sets, out, resume=args.resume,
                                   extra={"windows": dataclasses.asdict(windows)}, log=log)
        best = [r for r in history if r.best]
        if best:
            b = best[-1]
            log(f"done: best at epoch {b.epoch} ({b.iterations} iterations into it), val score {b.score:.4f}; "
                f"{'; '.join(f'{k}: ADE {v[0]:.3f} FDE {v[1]:.3f} m' for k, v in b.val.items())} → {out}; "
                f"resume state {last_path(out)}")
    return 0


# -- bevapps eval-forecast -------------------------------------------------------------------------


def seen_sequences(checkpoint: Path | None = None) -> set[str]:
    """The sequences a forecaster checkpoint (default: the packaged one) was trained or
    selected on (its ``[train]`` train and validation sequences)."""
    from forecast.network.checkpoint import DEFAULT_WEIGHTS
    from bevcore.checkpoints import load_weights_file

    cfg = load_weights_file(checkpoint or DEFAULT_WEIGHTS).get("train_config", {})
    return {str(s) for s in (*cfg.get("train_sequences", []), *cfg.get("val_sequences", []))}



def conditioning(args: argparse.Namespace) -> Any:
    """The model's history conditioning for ``--raw-history`` (off) or by default (the packaged one),
    with ``--pool-sigma-mps`` where given."""
    from forecast.network.conditioning import RAW, HistoryConditioning

    c = RAW if getattr(args, "raw_history", False) else HistoryConditioning()
    sigma = getattr(args, "pool_sigma_mps", None)
    return c if sigma is None else dataclasses.replace(c, pool_sigma_mps=sigma)


def describe(c: Any) -> str:
    """One phrase for a :class:`forecast.network.conditioning.HistoryConditioning`."""
    fit = "as observed" if c.fit_order is None else f"fitted (order-{c.fit_order} least squares)"
    gate = f", stationary below {c.stationary_mps:g} m/s" if c.stationary_mps > 0 else ""
    pool = f", standing motion shared (sigma {c.pool_sigma_mps:g} m/s)" if gate and c.pool_sigma_mps > 0 else ""
    return fit + gate + pool


def run_eval_forecast(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from bevcore.tomlconfig import dataclass_from_dict
    from bevapps.forecasting.data import load_forecast_data_config
    from bevapps.kitti import KittiTracking, sample_root
    from forecast.inputs.windows import WindowConfig
    from forecast.inputs.adapter import AdapterConfig
    from forecast.evaluation.metrics import format_metric_table, format_ratio_line, metrics_json, turning_windows
    from forecast.network.checkpoint import DEFAULT_WEIGHTS
    from forecast.network.model import ConvLSTMENet
    from forecast.evaluation.evaluate import evaluate_methods, predict_windows
    from bevcore.checkpoints import load_weights_file

    if args.online is not None:
        return run_eval_forecast_online(args)
    if args.preset is not None:
        raise BevappsError("--preset is only used with --online")
    check_outputs(args)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    ckpt = args.checkpoint if args.checkpoint is not None else DEFAULT_WEIGHTS
    payload = load_weights_file(ckpt)
    model = ConvLSTMENet.from_checkpoint(payload, ckpt).eval()
    if args.config is not None:
        adapter, windows = load_forecast_data_config(args.config)
    else:
        def table(name: str) -> dict[str, Any]:
            return {k: list(v) if isinstance(v, tuple) else v for k, v in dict(payload.get(name, {})).items()}

        adapter = dataclass_from_dict(AdapterConfig, table("adapter"), ckpt, prefix="adapter.")
        windows = dataclass_from_dict(WindowConfig, table("windows"), ckpt, prefix="windows.")
    dataset = KittiTracking(args.kitti_root if args.kitti_root is not None else sample_root())
    val = [str(v) for v in payload.get("train_config", {}).get("val_sequences", [])]
    # default: the checkpoint's validation sequences, or every sequence of a root that lacks them (synthetic)
    if getattr(args, "all_sequences", False):
        if args.seq:
            raise BevappsError("--all-sequences and --seq exclude each other")
        seqs = dataset.sequences()
    else:
        seqs = args.seq or (val if val and set(val) <= set(dataset.sequences()) else dataset.sequences())
    seqs = checked_sequences(dataset, seqs, "sequence(s)")
    data = native_windows(dataset, seqs, adapter, windows, model.config)
    if len(data) == 0:
        raise BevappsError(f"no forecasting windows in sequence(s) {', '.join(seqs)}")
    t0 = time.monotonic()
    pred = predict_windows(model, data, adapter, batch_size=args.batch_size, top_k=args.top_k,
                           progress=not args.no_progress, conditioning=conditioning(args))
    seconds = time.monotonic() - t0
    kw = {"frame_rate_hz": model.config.frame_rate_hz, "miss_threshold_m": args.miss_threshold_m}
    in_grid = pred.future_in_grid.all(axis=1)
    turning = turning_windows(pred.history_xz_m, pred.true_xz_m, frame_rate_hz=model.config.frame_rate_hz)
    subsets = {"all": np.arange(len(data))}
    if in_grid.any():
        subsets["future-in-grid"] = np.flatnonzero(in_grid)
    if turning.any():
        subsets["turning"] = np.flatnonzero(turning)
    tables = {name: evaluate_methods(pred, windows=idx, **kw) for name, idx in subsets.items()}
    print(f"checkpoint {ckpt}; sequences {', '.join(seqs)}; {len(data)} windows "
          f"({windows.history_frames} observed + {windows.future_frames} future frames, stride "
          f"{windows.stride_frames}); context {adapter.context}; ego compensation {adapter.ego_compensation}; "
          f"positions {model.config.position}; history {describe(conditioning(args))}; rolled out in "
          f"{seconds:.1f} s")
    print(f"turning windows (heading change >= 15 deg over the 3 s, 3-frame headings above 1.7 m/s): "
          f"{int(turning.sum())} of {len(data)} ({turning.mean():.1%})")
    for name, table in tables.items():
        print(f"\n[{name}: {len(subsets[name])} windows]")
        print(format_metric_table(table, args.miss_threshold_m, args.top_k))
        print(format_ratio_line(table))
    if args.json is not None:
        meta = {"checkpoint": str(ckpt), "root": str(dataset.base), "sequences": seqs, "windows": len(data),
                "context": adapter.context, "top_k": args.top_k, "miss_threshold_m": args.miss_threshold_m,
                "turning_windows": int(turning.sum())}
        atomic_write_text(args.json, json.dumps({name: json.loads(metrics_json(t, **meta))
                                                 for name, t in tables.items()}, indent=2) + "\n")
    return 0


def run_eval_forecast_online(args: argparse.Namespace) -> int:
    """``eval-forecast --online SOURCE``: :func:`bevapps.forecasting.online_eval.evaluate_online`."""
    import torch

    from bevapps.commands.common import load_layout_model, unique_sequences
    from bevapps.forecasting.online_eval import OnlineEvalConfig, evaluate_online, online_forecasters
    from bevapps.forecasting.online_report import format_online_report, online_json
    from bevapps.kitti import KittiTracking, sample_root
    from forecast.network.checkpoint import DEFAULT_WEIGHTS

    if args.config is not None:
        raise BevappsError("--config is not used with --online: the model runs with its checkpoint's adapter config")
    if args.all_sequences and args.seq:
        raise BevappsError("--all-sequences and --seq exclude each other")
    check_outputs(args)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    dataset = KittiTracking(args.kitti_root if args.kitti_root is not None else sample_root())
    seqs = checked_sequences(dataset, unique_sequences(args.seq) if args.seq else dataset.sequences(), "sequence(s)")
    preset = args.preset or default_preset(args.online)
    forecasters = online_forecasters(args.checkpoint)
    forecasters["model"].conditioning = conditioning(args)
    layout_model = load_layout_model(None, "road+vehicle") if args.online == "monolayout" else None
    result = evaluate_online(dataset, seqs, args.online, forecasters, track_config=RUN_PRESETS[preset],
                             layout_model=layout_model, progress=not args.no_progress,
                             config=OnlineEvalConfig(observed_only=args.leaving_grid))
    if result.num_windows == 0:
        raise BevappsError(f"no window in sequence(s) {', '.join(seqs)} that every method forecast with its vehicle "
                           f"labelled and on the grid over the 40 frames ({result.dropped_missing} unlabelled in "
                           f"some frame, {result.dropped_off_grid} off the grid, {result.dropped_not_common} not "
                           "forecast by every method)")
    ckpt = args.checkpoint if args.checkpoint is not None else DEFAULT_WEIGHTS
    seen = [s for s in seqs if s in seen_sequences(args.checkpoint)]
    print(f"checkpoint {ckpt}; root {dataset.base}; tracking preset {preset}"
          + (f"; note: {', '.join(seen)} trained or selected the checkpoint" if seen else ""))
    print(format_online_report(result, args.miss_threshold_m))
    if args.json is not None:
        atomic_write_text(args.json, online_json(result, args.miss_threshold_m, checkpoint=str(ckpt),
                                                 root=str(dataset.base), preset=preset))
    return 0
