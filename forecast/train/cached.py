"""Cheap training of the forecaster's residual: cached window tensors and a position loss.

Why this exists beside :class:`forecast.train.heatmap.ForecastTrainer`: on a CPU that trainer
spends most of an iteration re-rendering every
window's 10 × 5 × 128 × 128 input planes and 30 target heatmaps at every visit, and its
loss was mostly a heatmap KL whose gradient towards a sub-cell move of the target is
faint. Here:

* **Windows are rendered once** (:func:`build_cache`) and kept as what the encoder reads:
  the observed frames through :func:`forecast.network.steps.prepare` (4 × 4-pooled, 32 × 32 cells;
  float16 on disk and in memory, 16 × less than the input planes), the observed and the
  true future centres. :func:`save_cache` / :func:`load_cache` keep them between runs.
* **Every iteration is the test-time computation**: :func:`forecast.network.rollout.precondition_prepared`
  on the 10 observed frames, then the frozen-context roll-out of 30 steps feeding back the
  model's own heatmaps (no teacher forcing), exactly what :func:`forecast.evaluation.evaluate.predict_windows`
  and ``bevapps forecast`` run.
* **The loss is on positions, in metres**: the Huber loss (``huber_delta_m``) of each of the
  30 read-out positions (soft-argmax + frame offset) to the true centre: ADE itself, robust
  to the few windows no model can predict. With ``[model] offset_head`` the read-out moves
  one-to-one with the learned increment of the prior's centre (:mod:`forecast.network.offset_head`).
* Lateral mirroring (x → −x, columns flipped, the pooled grid being symmetric), seeded
  shuffling, Adam with gradient clipping, validation every ``val_every_iterations`` by the
  same criterion as the trainer (:func:`selection_score`: the mean over the validation sets
  of the model's ADE at 3 s divided by the strongest baseline's on the same windows), the
  starting point counted as a candidate, the best kept at ``out`` (atomic write).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.checkpoints import load_weights_file, save_torch_atomic
from bevcore.errors import BevappsError, InputFormatError
from forecast.baselines import BASELINES
from forecast.inputs.adapter import AdapterConfig
from forecast.evaluation.metrics import displacement_errors, summarise_errors
from forecast.network.model import ConvLSTMENet
from forecast.network.config import ForecastModelConfig
from forecast.network.steps import heatmap, positions, prepare
from forecast.network.rollout import continue_rollout, output_offsets, precondition_prepared

__all__ = [
    "CACHE_FORMAT",
    "CachedTrainConfig",
    "WindowCache",
    "residual_start_model",
    "build_cache",
    "load_cache",
    "mirror_cache_batch",
    "rollout_positions",
    "save_cache",
    "selection_score",
    "train_cached",
]

CACHE_FORMAT = "bevapps-forecast-window-cache"


@dataclass(frozen=True, eq=False)
class WindowCache:
    """Windows as the encoder reads them.

    prepared: (W, T, 5, n, n) float16, the observed frames through :func:`forecast.network.steps.prepare`;
    history_xz_m: (W, T, 2) float32 observed centres, future_xz_m: (W, F, 2) float32 true
    future centres, metres, in the last observed camera frame; sequence: (W,) names."""

    prepared: Tensor
    history_xz_m: Tensor
    future_xz_m: Tensor
    sequence: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        w = self.prepared.shape[0]
        if self.prepared.ndim != 5 or self.history_xz_m.shape[:1] != (w,) or self.future_xz_m.shape[:1] != (w,):
            raise BevappsError(f"window cache: prepared (W, T, 5, n, n), history (W, T, 2) and future (W, F, 2) must "
                               f"agree in W; got {tuple(self.prepared.shape)}, {tuple(self.history_xz_m.shape)}, "
                               f"{tuple(self.future_xz_m.shape)}")
        if len(self.sequence) != w:
            raise BevappsError(f"window cache: {len(self.sequence)} sequence names for {w} windows")

    def __len__(self) -> int:
        return int(self.prepared.shape[0])


@torch.no_grad()
def build_cache(model: ConvLSTMENet, dataset: Any, batch: int = 16,
                log: Callable[[str], None] | None = None) -> WindowCache:
    """Render every window of ``dataset`` (a :class:`forecast.inputs.dataset.ForecastWindows` or a
    concatenation of them) once and keep what the encoder reads.

    Args:
        model: any model with the target configuration's grid and ``input_pool``.
        dataset: indexable windows (``ForecastSample`` items).
        batch: windows prepared together.
        log: optional progress messages.

    Returns:
        The :class:`WindowCache` (float16 frames).

    Raises:
        BevappsError: an empty dataset or windows on another grid.
    """
    n = len(dataset)
    if n == 0:
        raise BevappsError("no windows to cache")
    prepared, hist, fut, seqs = [], [], [], []
    t0 = time.monotonic()
    for i in range(0, n, batch):
        samples = [dataset[j] for j in range(i, min(n, i + batch))]
        x = torch.from_numpy(np.stack([s.inputs for s in samples]))
        if x.shape[-1] != model.config.grid_size:
            raise BevappsError(f"windows on a {x.shape[-1]}² grid, the model on {model.config.grid_size}²")
        b, t = x.shape[:2]
        prepared.append(prepare(model, x.flatten(0, 1)).unflatten(0, (b, t)).to(torch.float16))
        hist.append(torch.from_numpy(np.stack([s.history_xz_m for s in samples])).float())
        fut.append(torch.from_numpy(np.stack([s.future_xz_m for s in samples])).float())
        seqs.extend(s.sequence for s in samples)
        if log is not None and (i // batch) % 50 == 0:
            log(f"cache: {min(n, i + batch)} / {n} windows, {time.monotonic() - t0:.0f} s")
    return WindowCache(torch.cat(prepared), torch.cat(hist), torch.cat(fut), seqs)


def save_cache(cache: WindowCache, path: str | PathLike) -> Path:
    """Write a cache to one file atomically (tensors and plain lists only).

    Args:
        cache: the windows (:func:`build_cache`).
        path: the output file.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        BevappsError: a path that is a folder, a link or a special file, or cannot be written.
    """
    payload = {"format": CACHE_FORMAT, "prepared": cache.prepared, "history_xz_m": cache.history_xz_m,
               "future_xz_m": cache.future_xz_m, "sequence": list(cache.sequence)}
    return save_torch_atomic(payload, path)


def load_cache(path: str | PathLike) -> WindowCache:
    """Read a cache written by :func:`save_cache` (``weights_only=True``).

    Args:
        path: the cache file.

    Returns:
        The :class:`WindowCache`.

    Raises:
        InputFormatError: naming the file, if it is missing or unreadable, not a cache file,
            or its entries are missing or disagree.
    """
    payload = load_weights_file(path)
    if payload.get("format") != CACHE_FORMAT:
        raise InputFormatError(f"not a forecast window cache (format {payload.get('format')!r}, expected "
                               f"{CACHE_FORMAT!r})", path)
    try:
        return WindowCache(payload["prepared"], payload["history_xz_m"], payload["future_xz_m"],
                           [str(s) for s in payload["sequence"]])
    except (KeyError, BevappsError) as exc:
        raise InputFormatError(f"bad window cache: {exc}", path) from None


def mirror_cache_batch(prepared: Tensor, history_xz_m: Tensor, future_xz_m: Tensor,
                       flip: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The lateral mirror (x → −x, columns flipped) of the windows where ``flip`` is True.

    Args:
        prepared: (B, T, C, n, n) float prepared observed frames.
        history_xz_m: (B, T, 2) float observed centres, metres.
        future_xz_m: (B, F, 2) float true future centres, metres.
        flip: (B,) bool which windows to mirror.

    Returns:
        ``(prepared, history_xz_m, future_xz_m)`` of the same shapes (new tensors).
    """
    f5 = flip.view(-1, 1, 1, 1, 1)
    prepared = torch.where(f5, prepared.flip(-1), prepared)
    sign = torch.where(flip, -1.0, 1.0).view(-1, 1)
    scale = torch.stack([sign, torch.ones_like(sign)], -1)  # (B, 1, 2)
    return prepared, history_xz_m * scale, future_xz_m * scale


def rollout_positions(model: ConvLSTMENet, prepared: Tensor, history_xz_m: Tensor, steps: int,
                      adapter: AdapterConfig) -> Tensor:
    """The test-time forecast of cached windows.

    Pre-condition, roll out ``steps`` frames with frozen context feeding back the model's own
    heatmaps (gradients not through the feedback), read positions.

    Args:
        model: the forecaster.
        prepared: (B, T, 5, n, n) float prepared observed frames (float16 is converted).
        history_xz_m: (B, T, 2) float observed centres, metres.
        steps: number of future frames.
        adapter: roll-out input settings.

    Returns:
        (B, steps, 2) float trajectories ``(x, z)``, metres, in the last observed camera frame.

    Raises:
        BevappsError: ``frame = "cv"`` model without centres, or a non-finite roll-out.
    """
    state = precondition_prepared(model, prepared.float(), history_xz_m)
    logits, _ = continue_rollout(model, state, steps, adapter=adapter, detach_feedback=True)
    return positions(model, heatmap(logits)) + output_offsets(model, state, steps)


@dataclass(frozen=True)
class CachedTrainConfig:
    """Options of :func:`train_cached` (``[train_cached]`` of a forecast TOML).

    iterations: the most optimiser steps; time_limit_min: stop (validate, save) after this
    much wall time (0 = none); batch_size: windows per step; lr / grad_clip_norm: Adam;
    huber_delta_m: the position loss's switch from quadratic to linear, metres;
    real_weight: how often a real training window is drawn relative to a synthetic one;
    mirror_probability; val_every_iterations; seed; threads; train_sequences / val_sequences /
    synth_*: recorded in the checkpoint (what the model saw)."""

    iterations: int = 4000
    time_limit_min: float = 60.0
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip_norm: float = 1.0
    huber_delta_m: float = 1.0
    real_weight: float = 3.0
    mirror_probability: float = 0.5
    val_every_iterations: int = 100
    seed: int = 0
    threads: int = 1
    train_sequences: tuple[str, ...] = ()
    val_sequences: tuple[str, ...] = ()
    synth_train_root: str = ""
    synth_val_root: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "train_sequences", tuple(self.train_sequences))
        object.__setattr__(self, "val_sequences", tuple(self.val_sequences))
        for name in ("iterations", "batch_size", "val_every_iterations", "threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise BevappsError(f"train_cached.{name} must be a positive integer, got {v!r}")
        for name in ("lr", "huber_delta_m", "grad_clip_norm"):
            if not getattr(self, name) > 0:
                raise BevappsError(f"train_cached.{name} must be > 0, got {getattr(self, name)!r}")
        if not self.real_weight >= 0 or not 0 <= self.mirror_probability <= 1 or not self.time_limit_min >= 0:
            raise BevappsError("train_cached: real_weight >= 0, 0 <= mirror_probability <= 1, time_limit_min >= 0")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def selection_score(model: ConvLSTMENet, val: Mapping[str, WindowCache], adapter: AdapterConfig,
                    frame_rate_hz: float = KITTI_FRAME_RATE_HZ, batch: int = 32) -> tuple[float, dict[str, list[float]]]:
    """The trainer's selection criterion on cached validation windows (no gradients).

    Args:
        model: the forecaster (its training mode is restored afterwards).
        val: validation caches by name.
        adapter: roll-out input settings.
        frame_rate_hz: frame rate of the windows, Hz.
        batch: windows rolled out together.

    Returns:
        ``(score, per_set)``: ``per_set`` maps each name to ``[model ADE m, FDE m, strongest
        baseline's ADE m, ratio]`` over the whole future (3 s for the default windows);
        ``score`` is the mean over the sets of the model's ADE divided by the strongest
        baseline's (:data:`forecast.baselines.BASELINES`) on the same windows.
    """
    was = model.training
    model.eval()
    per, ratios = {}, []
    with torch.no_grad():
        for name, cache in val.items():
            steps = cache.future_xz_m.shape[1]
            traj = torch.cat([rollout_positions(model, cache.prepared[i:i + batch], cache.history_xz_m[i:i + batch],
                                                steps, adapter) for i in range(0, len(cache), batch)])
            true = cache.future_xz_m.numpy().astype(np.float64)
            hist = cache.history_xz_m.numpy().astype(np.float64)
            kw = {"horizons_s": (steps / frame_rate_hz,), "frame_rate_hz": frame_rate_hz}  # the whole future (3 s)
            m = summarise_errors(displacement_errors(traj.numpy(), true), **kw)[-1]
            best = min(summarise_errors(displacement_errors(fn(hist, steps), true), **kw)[-1].ade_m
                       for fn in BASELINES.values())
            per[name] = [m.ade_m, m.fde_m, best, m.ade_m / best]
            ratios.append(m.ade_m / best)
    model.train(was)
    return float(np.mean(ratios)), per


def residual_start_model(config: ForecastModelConfig, *, init: str | PathLike | None = None, seed: int = 0,
                         freeze_scores: bool = False) -> ConvLSTMENet:
    """The model :func:`train_cached` starts from: ``config`` (with its ``offset_head``) holding
    the weights of ``init``, or of the CTRV prior.

    The CTRV prior is ``config`` without the offset head built under torch seed 0: with
    ``frame_velocity = "ctrv"`` and ``prior_sigma_m > 0`` its output layer is zero and it forecasts
    exactly the ctrv baseline, bit for bit. The offset head's own
    weights are drawn under ``seed`` (its output layer is zero too: the start forecasts as its
    prior); a head in ``init`` is kept.

    Args:
        config: the model to train (``offset_head`` > 0 for a residual read-out).
        init: a checkpoint to start from instead of the prior (fine-tuning); None: the prior. A
            head without the road head in ``init`` gets a new one (``offset_road_view``), whose
            zero output layer leaves the start forecasting as ``init``.
        seed: torch seed of the weights ``init`` (or the prior) does not give.
        freeze_scores: keep the decoder fixed (no gradient): its zero output layer leaves the
            heatmap the prior at the learned centre, so only the read-out moves the forecast.

    Returns:
        The model, in training mode.

    Raises:
        InputFormatError: ``init`` is no forecaster checkpoint, or its weights do not fit
            ``config`` (keys this model lacks, another shape, or missing keys besides the offset head).
    """
    if init is not None:
        start = ConvLSTMENet.load(init)
    else:
        torch.manual_seed(0)
        start = ConvLSTMENet(replace(config, offset_head=0, offset_road_view=False))
    torch.manual_seed(seed)
    model = ConvLSTMENet(config)
    weights = start.state_dict()
    try:
        result = model.load_state_dict(weights, strict=False)
    except RuntimeError as exc:  # a shape differs
        raise InputFormatError(f"--init weights do not fit the model: {' '.join(str(exc).split())[:300]}",
                               init) from None
    missing = [k for k in result.missing_keys if not k.startswith("offset_head.")]
    if result.unexpected_keys or missing:
        raise InputFormatError(f"--init weights do not fit the model: keys it lacks {missing[:5]}, keys the model "
                               f"lacks {result.unexpected_keys[:5]}", init)
    if freeze_scores:
        for p in model.decoder.parameters():
            p.requires_grad_(False)
    return model.train()


def _draw_order(sizes: list[int], weights: list[float], rng: np.random.Generator) -> np.ndarray:
    """One epoch of (part, index) pairs: part p's windows, each drawn weight_p times on average."""
    rows = []
    for p, (n, w) in enumerate(zip(sizes, weights)):
        reps = int(math.floor(w)) + (1 if rng.random() < w - math.floor(w) else 0)
        for _ in range(reps):
            rows.append(np.stack([np.full(n, p), np.arange(n)], 1))
    if not rows:
        raise BevappsError("no training windows drawn (all weights zero?)")
    order = np.concatenate(rows)
    return order[rng.permutation(len(order))]


def train_cached(
    model: ConvLSTMENet,
    train: Mapping[str, tuple[WindowCache, float]],
    val: Mapping[str, WindowCache],
    adapter: AdapterConfig,
    config: CachedTrainConfig,
    out: str | PathLike,
    *,
    extra: Mapping[str, Any] | None = None,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Train ``model`` on cached windows with the position loss; keep the best on validation.

    Args:
        model: the starting point (counted as a candidate: a run that never beats it keeps it).
        train: name → (cache, draw weight per epoch).
        val: name → validation cache (the selection sets).
        adapter: the adapter config of the windows (frozen context, min–max feedback).
        config: :class:`CachedTrainConfig`.
        out: the best checkpoint's path (written atomically at every improvement and at the start).
        extra: more checkpoint entries (the ``[windows]`` table).
        log: message sink.

    Returns:
        The validation records (iteration, seconds, train loss, score, per set).

    Raises:
        BevappsError: empty training or validation data.
    """
    if not train or not val:
        raise BevappsError("train_cached needs training and validation caches")
    torch.set_num_threads(config.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    parts = list(train.values())
    caches = [c for c, _ in parts]
    steps = caches[0].future_xz_m.shape[1]
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=config.lr,
                           weight_decay=config.weight_decay)
    history: list[dict[str, Any]] = []
    rate = model.config.frame_rate_hz
    payload_extra = {**dict(extra or {}), "adapter": asdict(adapter), "train_config": config.to_dict()}

    def validate(iteration: int, loss: float, t_s: float, best: float) -> float:
        score, per = selection_score(model, val, adapter, rate)
        rec = {"iteration": iteration, "seconds": round(t_s, 1), "train_loss": loss, "score": score, "val": per,
               "best": score < best}
        history.append(rec)
        text = "; ".join(f"{k}: ADE {v[0]:.3f} FDE {v[1]:.3f} m ({v[3]:.3f}× best baseline {v[2]:.3f})"
                         for k, v in per.items())
        log(f"iteration {iteration} ({t_s:.0f} s): train loss {loss:.4f}; val score {score:.4f}"
            f"{' (best)' if score < best else ''}; {text}")
        if score < best:
            model.save(out, extra={**payload_extra, "history": history})
            return score
        return best

    t0 = time.monotonic()
    model.train()
    best = validate(0, float("nan"), 0.0, math.inf)
    order, pos, it, running, count = _draw_order([len(c) for c in caches], [w for _, w in parts], rng), 0, 0, 0.0, 0
    while it < config.iterations:
        if config.time_limit_min and time.monotonic() - t0 > 60 * config.time_limit_min:
            log(f"time limit of {config.time_limit_min} min reached after {it} iterations")
            break
        if pos + config.batch_size > len(order):
            order, pos = _draw_order([len(c) for c in caches], [w for _, w in parts], rng), 0
        rows = order[pos:pos + config.batch_size]
        pos += config.batch_size
        prep = torch.cat([caches[p].prepared[[int(i) for i in rows[rows[:, 0] == p, 1]]] for p in range(len(caches))])
        hist = torch.cat([caches[p].history_xz_m[[int(i) for i in rows[rows[:, 0] == p, 1]]]
                          for p in range(len(caches))])
        fut = torch.cat([caches[p].future_xz_m[[int(i) for i in rows[rows[:, 0] == p, 1]]]
                         for p in range(len(caches))])
        flip = torch.from_numpy(rng.random(len(rows)) < config.mirror_probability)
        prep, hist, fut = mirror_cache_batch(prep, hist, fut, flip)
        traj = rollout_positions(model, prep, hist, steps, adapter)
        err = torch.sqrt(((traj - fut) ** 2).sum(-1) + 1e-6)  # (B, F) metres (smooth at 0)
        loss = F.huber_loss(err, torch.zeros_like(err), delta=config.huber_delta_m)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
        opt.step()
        it += 1
        running, count = running + float(loss.detach()), count + 1
        if it % config.val_every_iterations == 0:
            best = validate(it, running / count, time.monotonic() - t0, best)
            running, count = 0.0, 0
    if count:
        best = validate(it, running / count, time.monotonic() - t0, best)
    log(f"done: {it} iterations in {time.monotonic() - t0:.0f} s; best val score {best:.4f} → {out}")
    return history
