"""``bevapps cache-forecast`` and ``bevapps train-forecast-residual``: the forecaster's residual
read-out trained on cached windows (:mod:`forecast.train.cached`), what the packaged model was
trained with (forecast/weights/MODEL_CARD.md).

``cache-forecast`` renders every split's windows once into a folder (one ``NAME.pt`` per split,
``<folder>/config.toml``: the ``[adapter]``, ``[windows]``, ``[model]`` and ``[train]`` tables used, and
``manifest.json``: each split's root, sequences, stride and window count);
``train-forecast-residual`` trains from that folder, never opening its test caches. The splits:
real KITTI training and validation are the config's ``[train]`` sequences (training at
``[train] train_stride_frames``), the real test split :data:`REAL_TEST_SEQUENCES`; synthetic roots
are whole splits (training at ``[train] synth_train_stride_frames``); validation and test use
``[windows] stride_frames``. Torch is only imported when a handler runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from bevapps.commands.common import BATCH_SIZE, SEED, THREADS, count, number
from bevapps.commands.train_forecast import (DEFAULT_CONFIG, checked_sequences, config_toml, load_forecast_configs,
                                            native_windows)
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import atomic_write_text, check_output_dir, check_output_file, read_text, staged_outputs

#: The real KITTI test split of the model card (0000 and 0006 are the bundled demo sample):
#: cached for evaluation only, never used for training or selection.
REAL_TEST_SEQUENCES = ("0000", "0005", "0006", "0009")
MANIFEST = "manifest.json"
CACHE_CONFIG = "config.toml"
MANIFEST_FORMAT = "bevapps-forecast-cache-folder"


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_cache(subparsers)
    _register_train(subparsers)


def _register_cache(subparsers: argparse._SubParsersAction) -> None:
    c = subparsers.add_parser(
        "cache-forecast", help="render each split's forecasting windows once (for train-forecast-residual)",
        description="Render the windows of every split once, as the forecaster's encoder reads them (pooled "
                    "observed frames, float16, and the observed and true future centres), into --out: "
                    "real_train.pt, real_val.pt, real_test.pt, synth_train.pt, synth_val.pt, synth_test.pt (those "
                    "whose roots are given), config.toml (the config used) and manifest.json. Real splits: the "
                    "config's [train] train_sequences (stride [train] train_stride_frames) and val_sequences, and "
                    f"the test split {' '.join(REAL_TEST_SEQUENCES)}; validation and test at [windows] "
                    "stride_frames. Every file is written atomically.")
    c.add_argument("--kitti-root", type=Path, required=True, metavar="DIR", help="KITTI tracking root holding the real splits")
    c.add_argument("--synth-train", type=Path, action="append", default=None, metavar="DIR",
                   help="bevapps synth root: training scenes; repeat for more roots (synth_train.pt, synth_train_2.pt, …)")
    c.add_argument("--synth-val", type=Path, action="append", default=None, metavar="DIR",
                   help="bevapps synth root: validation scenes; repeat (each root is scored on its own)")
    c.add_argument("--synth-test", type=Path, action="append", default=None, metavar="DIR",
                   help="bevapps synth root: test scenes (evaluation only); repeat")
    c.add_argument("--online", action="append", choices=("labels", "detections"), default=None, metavar="SOURCE",
                   help="cache the windows the online path delivers instead of ground-truth tracks: SOURCE (labels "
                        "or detections; repeat for both) → the default tracker preset → the model's inputs at every "
                        "--online-every-th frame, each target tied to its labelled vehicle, whose labelled future is "
                        "the target (bevapps.forecasting.windows; tied as eval-forecast --online ties them, the vehicle on "
                        "the grid over the observed second; its future may leave the grid). Synthetic "
                        "roots use the sources they have. train-forecast-residual then trains on them as the "
                        "forecaster runs: fitted histories, moving targets only (forecast.network.conditioning)")
    c.add_argument("--online-every", type=count(1, 10_000, "frames"), default=1,
                   help="with --online: a window at every K-th frame of every sequence (default 1)")
    c.add_argument("--config", type=Path, default=None, metavar="TOML", help=f"forecast TOML (default {DEFAULT_CONFIG})")
    c.add_argument("--test-seq", action="append", default=None, metavar="NNNN",
                   help=f"real test sequence; repeat (default {' '.join(REAL_TEST_SEQUENCES)}, the model card's)")
    c.add_argument("--out", type=Path, required=True, metavar="DIR", help="cache folder (created; existing caches are replaced)")
    c.add_argument("--threads", type=THREADS, default=1, help="torch CPU threads (default 1)")
    c.set_defaults(handler=run_cache_forecast)


def _register_train(subparsers: argparse._SubParsersAction) -> None:
    t = subparsers.add_parser(
        "train-forecast-residual", help="train the forecaster's residual read-out on a cache-forecast folder",
        description="Train the forecaster from the CTRV prior (or --init) with a residual read-out (offset head) "
                    "on the cached windows of --cache, with the Huber loss of the roll-out's positions; validate "
                    "every --val-every-iterations on the real (and synthetic) validation caches by the mean ratio "
                    "of ADE@3s to the strongest baseline's and keep the best at --out (the starting point counts; "
                    "atomic writes). Also writes NAME.toml (the config) and appends to NAME.log. The model, "
                    "adapter and windows are those of the cache's config.toml; the test caches are never opened.")
    t.add_argument("--cache", type=Path, required=True, metavar="DIR", help="folder written by bevapps cache-forecast")
    t.add_argument("--out", type=Path, required=True, metavar="FILE.pt", help="checkpoint of the best model (a name ending in .pt)")
    t.add_argument("--init", type=Path, default=None, metavar="CKPT",
                   help="start from this checkpoint (default: the CTRV prior: the cache config's model, seed 0)")
    t.add_argument("--offset-head", type=count(1, 4096, "hidden units"), default=64,
                   help="hidden width of the residual read-out (default 64)")
    t.add_argument("--offset-scale-m", type=number(0, 100, lo_open=True, why="metres"), default=0.1,
                   help="metres per unit of the read-out's polynomial coefficients (default 0.1)")
    t.add_argument("--lr", type=number(0, 10, lo_open=True, why="a learning rate"), default=1e-3,
                   help="Adam learning rate (default 0.001)")
    t.add_argument("--batch-size", type=BATCH_SIZE, default=32, help="windows per step (default 32)")
    t.add_argument("--iterations", type=count(1, 10_000_000), default=100_000,
                   help="the most optimiser steps (default 100000; --time-limit-min usually ends the run)")
    t.add_argument("--time-limit-min", type=number(0, 525_600, lo_open=True, why="minutes; a year at most"),
                   default=60.0, help="validate, save and stop after this many minutes (default 60)")
    t.add_argument("--huber-delta-m", type=number(0, 1000, lo_open=True, why="metres"), default=1.0,
                   help="the position loss turns linear beyond this error (default 1 m)")
    t.add_argument("--real-weight", type=number(0, 1000, why="draws per real window and epoch"), default=3.0,
                   help="times each real training window is drawn per epoch (default 3)")
    t.add_argument("--synth-weight", type=number(0, 1000, why="draws per synthetic window and epoch"), default=1.0,
                   help="times each synthetic training window is drawn per epoch; 0: real windows only (default 1)")
    t.add_argument("--val-every-iterations", type=count(1, 10_000_000), default=50,
                   help="validate (and keep the best) every this many steps (default 50)")
    t.add_argument("--seed", type=SEED, default=0, help="drawing, mirroring and new weights (default 0)")
    t.add_argument("--threads", type=THREADS, default=1, help="torch CPU threads (default 1)")
    t.add_argument("--road-view", action="store_true",
                   help="the offset head also reads the layout ahead of the target in its heading frame "
                        "([model] offset_road_view; an --init head without it starts with zero road columns)")
    t.add_argument("--head-fit-epochs", type=count(0, 100_000, "epochs"), default=0,
                   help="first fit the offset head alone for this many epochs on one recorded roll-out of every "
                        "window (forecast.train.head_fit; the epoch kept by the validation criterion on the recorded "
                        "states), then train end to end from it (default 0: no head fit)")
    t.add_argument("--head-fit-turn-weight", type=number(1, 1000, why="draws per turning window and epoch"),
                   default=1.0, help="with --head-fit-epochs: draw the turning windows (forecast.evaluation.metrics."
                                     "turning_windows) this many times per epoch (default 1)")
    t.add_argument("--head-fit-parts", choices=("road", "all"), default="road",
                   help="with --head-fit-epochs: road: with a road head only it is fitted (the forecasts of a "
                        "source without a layout, real KITTI here, stay as they were); all: both heads "
                        "(default road)")
    t.add_argument("--freeze-scores", action="store_true",
                   help="keep the decoder (its zero output layer) fixed: only the offset head moves the forecast")
    t.set_defaults(handler=run_train_forecast_residual)


# -- bevapps cache-forecast ------------------------------------------------------------------------


def _splits(args: argparse.Namespace, train: Any, windows: Any) -> list[tuple[str, Any, list[str], int]]:
    """(name, dataset, sequences, stride) of every split to cache; sequences checked, splits disjoint."""
    from bevapps.kitti import KittiTracking
    from bevapps.synth.writer import is_synth_root

    kitti = KittiTracking(args.kitti_root)
    real = {"real_train": (checked_sequences(kitti, train.train_sequences, "[train] train_sequences"),
                           train.train_stride_frames),
            "real_val": (checked_sequences(kitti, train.val_sequences, "[train] val_sequences"), windows.stride_frames),
            "real_test": (checked_sequences(kitti, args.test_seq or REAL_TEST_SEQUENCES, "--test-seq"),
                          windows.stride_frames)}
    seen: dict[str, str] = {}
    for name, (seqs, _) in real.items():
        for s in seqs:
            if s in seen:
                raise BevappsError(f"sequence {s} is in both {seen[s]} and {name}: the splits must be disjoint")
            seen[s] = name
    jobs = [(name, kitti, seqs, stride) for name, (seqs, stride) in real.items()]
    roots = [(f"{split}{'' if i == 0 else f'_{i + 1}'}", root, flag, stride)
             for split, given_roots, flag, stride in (
                 ("synth_train", args.synth_train, "--synth-train", train.synth_train_stride_frames),
                 ("synth_val", args.synth_val, "--synth-val", windows.stride_frames),
                 ("synth_test", args.synth_test, "--synth-test", windows.stride_frames))
             for i, root in enumerate(given_roots or [])]
    given = [(root.resolve(), flag) for _, root, flag, _ in roots]
    if len({r for r, _ in given}) < len(given):
        raise BevappsError(f"{', '.join(f for _, f in given)}: the synthetic splits must be different roots")
    for name, root, flag, stride in roots:
        if not root.is_dir():
            raise BevappsError(f"{flag} {root}: not a folder (a bevapps synth root)")
        if not is_synth_root(root):
            raise BevappsError(f"{flag} {root}: not a bevapps synth root (no synth.json written by bevapps synth); "
                               "real KITTI sequences come from --kitti-root and the config's [train] sequences")
        ds = KittiTracking(root)
        if not ds.sequences():
            raise BevappsError(f"{flag} {root}: no sequences")
        jobs.append((name, ds, ds.sequences(), stride))
    return jobs


def run_cache_forecast(args: argparse.Namespace) -> int:
    import torch

    from forecast.network.model import ConvLSTMENet

    out = check_output_dir(args.out, "--out")
    config_path = args.config if args.config is not None else DEFAULT_CONFIG
    adapter, windows, model_config, train = load_forecast_configs(config_path)
    jobs = _splits(args, train, windows)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    model = ConvLSTMENet(model_config)  # only its grid and input pooling are used
    online = None
    if args.online:
        from bevapps.forecasting.forecasters import ModelForecaster

        if len(set(args.online)) < len(args.online):
            raise BevappsError(f"--online: a source is given twice ({', '.join(args.online)})")
        # the online path's inputs: the adapter of the cache's config, the model's pooling
        online = {"sources": tuple(args.online), "every": args.online_every,
                  "forecaster": ModelForecaster(model, adapter, windows.history_frames)}
    # the caches, config and manifest are staged and renamed together at the end: an interrupt or an
    # error leaves an earlier cache folder whole, manifest included (docs/conventions.md)
    with staged_outputs(out, "--out") as outs:
        _write_caches(jobs, adapter, windows, model_config, train, config_path, model, outs, online)
    return 0


def _write_caches(jobs, adapter, windows, model_config, train, config_path, model, outs, online=None) -> None:
    """Each split's cache, then the config and the manifest, into the staged ``outs``; ``online``:
    ``{"sources", "every", "forecaster"}`` for the online path's windows."""
    from forecast.train.cached import build_cache, save_cache

    manifest: dict[str, Any] = {"format": MANIFEST_FORMAT, "config": str(config_path), "splits": {}}
    if online:
        manifest["online"] = {"sources": list(online["sources"]), "every": online["every"]}
    for name, ds, seqs, stride in jobs:
        t0 = time.monotonic()
        if online:
            from bevapps.forecasting.windows import online_split_cache

            cache, stride = online_split_cache(ds, seqs, online["sources"], online["forecaster"], online["every"]), \
                online["every"]
        else:
            data = native_windows(ds, seqs, adapter, dataclasses.replace(windows, stride_frames=stride), model_config)
            cache = build_cache(model, data, log=lambda msg: print(f"{name}: {msg}", flush=True)) if len(data) else None
        if cache is None or len(cache) == 0:
            raise BevappsError(f"{name}: no forecasting windows in {ds.base} sequence(s) {', '.join(seqs)}")
        save_cache(cache, outs.path(f"{name}.pt"))
        manifest["splits"][name] = {"root": str(ds.base), "sequences": list(seqs), "stride_frames": stride,
                                    "windows": len(cache), "file": f"{name}.pt"}
        print(f"{name}: {len(cache)} windows of {len(seqs)} sequence(s), stride {stride}, "
              f"{time.monotonic() - t0:.0f} s → {outs.final(f'{name}.pt')}", flush=True)
    sections = {"adapter": dataclasses.asdict(adapter), "windows": dataclasses.asdict(windows),
                "model": model_config.to_dict(), "train": train.to_dict()}
    atomic_write_text(outs.path(CACHE_CONFIG), f"# config of the windows cached here (bevapps cache-forecast, "
                                               f"from {config_path})\n" + config_toml(sections))
    atomic_write_text(outs.path(MANIFEST), json.dumps(manifest, indent=2) + "\n")


# -- bevapps train-forecast-residual ---------------------------------------------------------------


def read_manifest(folder: Path) -> dict[str, Any]:
    """The ``manifest.json`` of a cache-forecast folder (its splits), checked.

    Raises:
        InputFormatError: naming the file, if it is missing, no manifest, or lacks the real
            training or validation split.
    """
    path = folder / MANIFEST
    if not folder.is_dir():
        raise BevappsError(f"--cache {folder}: not a folder (one written by bevapps cache-forecast)")
    if not path.is_file():
        raise InputFormatError("missing: --cache must be a folder written by bevapps cache-forecast", path)
    try:
        manifest = json.loads(read_text(path, "cache manifest"))
    except json.JSONDecodeError as exc:
        raise InputFormatError(f"invalid JSON: {exc}", path) from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise InputFormatError(f"not a cache-forecast manifest (expected format {MANIFEST_FORMAT!r})", path)
    splits = manifest.get("splits")
    if not isinstance(splits, dict) or not {"real_train", "real_val"} <= set(splits):
        raise InputFormatError("needs the real_train and real_val splits", path)
    return manifest


def _synth_splits(splits: dict[str, Any], kind: str) -> list[str]:
    """The manifest's synthetic ``kind`` ("train", "val") splits: ``synth_KIND``, ``synth_KIND_2``, …"""
    return sorted((n for n in splits if n == f"synth_{kind}" or n.startswith(f"synth_{kind}_")),
                  key=lambda n: (len(n), n))


def _split_loader(cache: Path, manifest: dict[str, Any], frame_rate_hz: float):
    """``load(split name)`` → its cache; the windows of an ``--online`` cache as the forecaster runs the
    network on them (:func:`bevapps.forecasting.windows.conditioned_windows` under the default conditioning)."""
    from forecast.train.cached import load_cache

    def load(name: str):
        split = manifest["splits"][name]
        path = cache / str(split.get("file", ""))
        c = load_cache(path)
        expected = {str(q) for q in split.get("sequences", [])}
        if len(c) != split.get("windows") or not set(c.sequence) <= expected:
            raise InputFormatError(f"holds {len(c)} windows of sequence(s) {', '.join(sorted(set(c.sequence)))}; "
                                   f"the manifest's split {name} has {split.get('windows')} of "
                                   f"{', '.join(sorted(expected))}: not the file the cache wrote", path)
        if manifest.get("online"):
            from bevapps.forecasting.windows import conditioned_windows
            from forecast.network.conditioning import HistoryConditioning

            c = conditioned_windows(c, HistoryConditioning(), frame_rate_hz)
        return c

    return load


def run_train_forecast_residual(args: argparse.Namespace) -> int:
    from forecast.train.cached import CachedTrainConfig, residual_start_model, train_cached

    out = Path(args.out)
    if out.suffix != ".pt":
        raise BevappsError(f"--out {out}: expected a file name ending in .pt (beside it: its .toml and .log)")
    for path, what in ((out, "--out"), (out.with_suffix(".toml"), "--out (its config)"),
                       (out.with_suffix(".log"), "--out (its log)")):
        check_output_file(path, what)
    if args.init is not None and not Path(args.init).is_file():
        raise BevappsError(f"--init {args.init}: no such file (a forecaster checkpoint)")
    manifest = read_manifest(Path(args.cache))
    splits = manifest["splits"]
    if args.synth_weight > 0 and "synth_train" not in splits:
        raise BevappsError(f"--cache {args.cache}: no synth_train split (cache-forecast --synth-train); give "
                           "--synth-weight 0 to train on real windows only")
    adapter, windows, model_config, _ = load_forecast_configs(Path(args.cache) / CACHE_CONFIG)
    model_config = dataclasses.replace(model_config, offset_head=args.offset_head,
                                       offset_scale_m=args.offset_scale_m, offset_road_view=args.road_view)
    model = residual_start_model(model_config, init=args.init, seed=args.seed, freeze_scores=args.freeze_scores)
    cache = Path(args.cache)
    load = _split_loader(cache, manifest, model_config.frame_rate_hz)
    parts = {"real": (load("real_train"), args.real_weight)}
    if args.synth_weight > 0:
        parts.update({name.replace("_train", ""): (load(name), args.synth_weight) for name in _synth_splits(splits, "train")})
    val = {"real": load("real_val")}
    val.update({name.replace("_val", ""): load(name) for name in _synth_splits(splits, "val")})
    try:
        config = CachedTrainConfig(
            iterations=args.iterations, time_limit_min=args.time_limit_min, batch_size=args.batch_size, lr=args.lr,
            huber_delta_m=args.huber_delta_m, real_weight=args.real_weight,
            val_every_iterations=args.val_every_iterations, seed=args.seed, threads=args.threads,
            train_sequences=tuple(splits["real_train"]["sequences"]),
            val_sequences=tuple(splits["real_val"]["sequences"]),
            synth_train_root=splits.get("synth_train", {}).get("root", ""),
            synth_val_root=splits.get("synth_val", {}).get("root", ""))
    except (TypeError, ValueError) as exc:
        raise BevappsError(str(exc)) from None
    sections = {"adapter": dataclasses.asdict(adapter), "windows": dataclasses.asdict(windows),
                "model": model_config.to_dict(), "train_cached": config.to_dict()}
    atomic_write_text(out.with_suffix(".toml"), f"# config of the run that wrote {out.name} (bevapps "
                                                "train-forecast-residual)\n" + config_toml(sections))
    with open(out.with_suffix(".log"), "a", encoding="utf-8") as log_file:

        def log(msg: str) -> None:
            line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
            print(line, flush=True)
            log_file.write(line + "\n")
            log_file.flush()

        log(f"bevapps train-forecast-residual: {', '.join(f'{k} {len(c)} windows × {w}' for k, (c, w) in parts.items())}"
            f"; val {', '.join(f'{k} {len(c)}' for k, c in val.items())}; init {args.init or 'the CTRV prior'}; "
            f"offset head {args.offset_head}, scale {args.offset_scale_m} m, road view {args.road_view}; decoder frozen {args.freeze_scores}; "
            f"cache {cache}; {config}")
        extra: dict = {"windows": dataclasses.asdict(windows)}
        if args.head_fit_epochs:
            extra["head_fit"] = _fit_head(model, parts, val, adapter, args, log)
        train_cached(model, parts, val, adapter, config, out, extra=extra, log=log)
    return 0


def _fit_head(model, parts: dict, val: dict, adapter, args: argparse.Namespace, log) -> list[dict]:
    """--head-fit-epochs: record every window's roll-out once (and its lateral mirror's), fit the
    offset head on them (forecast.train.head_fit); turning windows drawn --head-fit-turn-weight times."""
    import torch

    from forecast.train.head_fit import fit_offset_head, record_head_inputs, select_records
    from forecast.evaluation.metrics import turning_windows
    from forecast.train.cached import WindowCache, mirror_cache_batch

    t0 = time.monotonic()
    train = {}
    for k, (c, w) in parts.items():
        flipped = WindowCache(*mirror_cache_batch(c.prepared, c.history_xz_m, c.future_xz_m,
                                                  torch.ones(len(c), dtype=torch.bool)), list(c.sequence))
        for name, cache in ((k, c), (f"{k} mirrored", flipped)):
            rec = record_head_inputs(model, cache, adapter)
            train[name] = (rec, w)
            turning = torch.from_numpy(turning_windows(cache.history_xz_m.numpy(), cache.future_xz_m.numpy()))
            if args.head_fit_turn_weight > 1 and bool(turning.any()):
                train[f"{name} turning"] = (select_records(rec, torch.nonzero(turning)[:, 0]),
                                            args.head_fit_turn_weight - 1)
    records = {k: record_head_inputs(model, c, adapter) for k, c in val.items()}
    log(f"head fit: recorded {sum(len(r) for r, _ in train.values())} training draws and "
        f"{sum(len(r) for r in records.values())} validation roll-outs in {time.monotonic() - t0:.0f} s "
        f"({', '.join(f'{k} {len(r)} × {w:g}' for k, (r, w) in train.items())})")
    return fit_offset_head(model, train, records, epochs=args.head_fit_epochs, lr=args.lr, batch_size=64,
                           huber_delta_m=args.huber_delta_m, seed=args.seed, parts=args.head_fit_parts, log=log)
