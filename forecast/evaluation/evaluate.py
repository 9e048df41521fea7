"""Evaluation of the forecaster on adapter windows: roll-outs, baselines, metric rows, selection.

:func:`predict_windows` rolls the model out on every window (autoregressively, as at test
time) and runs every baseline of :data:`forecast.baselines.BASELINES` on the same observed
centres; :func:`evaluate_methods` turns that into metric rows; :func:`validation_scores`
is the trainer's selection criterion (the mean over the validation sets of the model's ADE
at the last horizon divided by the strongest baseline's on the same windows).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from bevcore.constants import KITTI_FRAME_RATE_HZ
from forecast.baselines import BASELINES
from forecast.network.conditioning import HistoryConditioning, conditioned_forecast, pool_standing
from forecast.inputs.dataset import collate_samples
from forecast.inputs.adapter import AdapterConfig
from forecast.network.losses import check_batch_grid, future_targets, heatmap_kl_loss
from forecast.evaluation.metrics import (
    HorizonMetrics,
    displacement_errors,
    summarise_best_of_k,
    summarise_errors,
    topk_peak_errors,
)
from bevcore.errors import BevappsError
from forecast.network.model import ConvLSTMENet
from forecast.evaluation.modes import trajectory_modes
from forecast.network.steps import heatmap, positions
from forecast.network.rollout import continue_rollout, output_offsets

__all__ = ["WindowPredictions", "evaluate_methods", "format_validation", "predict_windows", "progress_bar",
           "validation_scores", "window_loader"]


@dataclass(frozen=True, eq=False)
class WindowPredictions:
    """Per-window results. model_xz_m, true_xz_m: (W, F, 2) metres; baselines: every
    :data:`forecast.baselines.BASELINES` method's (W, F, 2) on the same observed centres;
    history_xz_m: (W, T_obs, 2) those centres; topk_errors_m: (W, F) best-of-top-k
    heatmap-peak errors; best_of_k_xz_m: (W, k, F, 2) the model's k candidate trajectories
    (its K modes, :func:`forecast.evaluation.modes.trajectory_modes`, as the online forecaster gives them); future_in_grid: (W, F); loss: mean
    autoregressive KL over the windows."""

    model_xz_m: np.ndarray
    baselines: dict[str, np.ndarray]
    true_xz_m: np.ndarray
    topk_errors_m: np.ndarray
    future_in_grid: np.ndarray
    loss: float
    sequence: list[str] = field(default_factory=list)
    history_xz_m: np.ndarray | None = None
    best_of_k_xz_m: np.ndarray | None = None

    @property
    def cv_xz_m(self) -> np.ndarray:
        return self.baselines["constant-velocity"]

    @property
    def kalman_xz_m(self) -> np.ndarray:
        return self.baselines["kalman-cv"]


def window_loader(dataset: Dataset, batch_size: int, shuffle: bool, seed: int = 0) -> DataLoader:
    """A single-process loader of ``dataset`` batched by :func:`forecast.inputs.dataset.collate_samples`.

    Args:
        dataset: a dataset of :class:`~forecast.inputs.dataset.ForecastSample` (e.g.
            :class:`~forecast.inputs.dataset.ForecastWindows`).
        batch_size: windows per batch.
        shuffle: whether to shuffle the windows each epoch.
        seed: seed of the loader's own ``torch.Generator`` (the shuffle order).

    Returns:
        A ``DataLoader`` with ``num_workers=0`` yielding the dicts of ``collate_samples``.
    """
    g = torch.Generator().manual_seed(seed)
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, collate_fn=collate_samples, generator=g,
                      num_workers=0)


@torch.no_grad()
def predict_windows(
    model: ConvLSTMENet,
    dataset: Dataset,
    adapter: AdapterConfig,
    *,
    batch_size: int = 16,
    top_k: int = 5,
    progress: bool = False,
    conditioning: HistoryConditioning | None = None,
) -> WindowPredictions:
    """Roll the model out and run every baseline on every window of ``dataset``.

    The model is preconditioned on the observed frames and rolled out autoregressively, as at
    test time (evaluation mode, no gradients; the training mode is restored afterwards); every
    method of :data:`forecast.baselines.BASELINES` runs on the same observed centres.

    Args:
        model: the forecaster, on the windows' grid.
        dataset: the windows (:class:`~forecast.inputs.dataset.ForecastSample` items).
        adapter: the adapter settings the windows were rendered with (heatmap sigma, context).
        batch_size: windows per batch.
        top_k: number of heatmap peaks for INFER's top-k errors.
        progress: show a tqdm bar.
        conditioning: the model's history conditioning (:mod:`forecast.network.conditioning`), as the
            online forecaster applies it (``eval-forecast``: the packaged one); None: the network
            on the centres as observed (training's validation).

    Returns:
        The :class:`WindowPredictions` of all windows: trajectories (W, F, 2) metres, top-k
        errors (W, F) metres, the K modes (W, K, F, 2) metres, mean KL loss.

    Raises:
        BevappsError: an empty dataset, or windows on another grid than the model's
            (:func:`forecast.network.losses.check_batch_grid`).
    """
    was_training = model.training
    model.eval()
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("model", "true", "topk", "in_grid", "hist", *BASELINES)}
    seqs: list[str] = []
    frames: list[tuple[str, int]] = []  # each window's sequence and first frame
    losses, n = 0.0, 0
    for batch in progress_bar(window_loader(dataset, batch_size, False), "eval", progress):
        check_batch_grid(model, batch)
        steps = batch["future_xz_m"].shape[1]
        hist = batch["history_xz_m"].numpy()
        run: dict[str, Any] = {}

        def network(history: np.ndarray) -> np.ndarray:
            state = model.precondition(batch["inputs"], torch.as_tensor(history, dtype=batch["history_xz_m"].dtype))
            logits, _ = continue_rollout(model, state, steps, adapter=adapter, future_context=batch.get("future_context"))
            run.update(logits=logits, heat=heatmap(logits), offsets=output_offsets(model, state, steps))
            return (positions(model, run["heat"]) + run["offsets"]).cpu().numpy().astype(np.float64)

        traj = network(hist) if conditioning is None else conditioned_forecast(  # frames pooled below, over batches
            hist, steps, network, conditioning, model.config.frame_rate_hz, groups=np.arange(len(hist)))
        logits, heat, offsets = run["logits"], run["heat"], run["offsets"]
        b = heat.shape[0]
        target, valid = future_targets(model, adapter, batch, offsets)
        losses += float(heatmap_kl_loss(logits, target, valid)) * b
        n += b
        true = batch["future_xz_m"].numpy()
        parts["model"].append(traj)
        # a peak q of a map on its frame is the point q + offset: compare q with truth − offset
        parts["topk"].append(topk_peak_errors(heat.cpu().numpy(), true - offsets.cpu().numpy().astype(np.float64),
                                              model.head_grid, top_k))
        for name, fn in BASELINES.items():
            parts[name].append(fn(hist, steps))
        parts["true"].append(true)
        parts["hist"].append(hist.astype(np.float64))
        parts["in_grid"].append(batch["future_in_grid"].numpy())
        seqs.extend(batch["sequence"])
        frames.extend(zip(batch["sequence"], batch["start_frame"]))
    if was_training:
        model.train()
    if not n:
        raise BevappsError("no windows to evaluate")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    model_xz, modes = _pooled_with_modes(cat["hist"], cat["model"], frames, conditioning, model.config.frame_rate_hz)
    return WindowPredictions(model_xz, {name: cat[name] for name in BASELINES}, cat["true"], cat["topk"],
                             cat["in_grid"], losses / n, seqs, cat["hist"], modes)


def _pooled_with_modes(hist: np.ndarray, traj: np.ndarray, frames: list[tuple[str, int]],
                       conditioning: HistoryConditioning | None, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """The windows' forecasts with each frame's standing motion shared, as the online forecaster
    shares it (:func:`forecast.network.conditioning.pool_standing`; ``frames``: each window's
    sequence and first frame), and their K modes."""
    if conditioning is not None:
        index = {key: i for i, key in enumerate(dict.fromkeys(frames))}
        traj = pool_standing(hist, traj, np.array([index[k] for k in frames]), conditioning, rate)
    return traj, trajectory_modes(traj, hist[:, -1], frame_rate_hz=rate).trajectories_xz_m


def evaluate_methods(
    p: WindowPredictions,
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0),
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ,
    miss_threshold_m: float = 2.0,
    windows: np.ndarray | None = None,
    best_of_k: bool = True,
) -> dict[str, list[HorizonMetrics]]:
    """The metric rows of the model and of every baseline, optionally on a subset of windows.

    The model gets a top-1 row and, with ``best_of_k``, a row of its best of k candidate
    trajectories. Horizons longer than the windows' future are dropped (with none left: the
    whole future).

    Args:
        p: the predictions of :func:`predict_windows`.
        horizons_s: horizons, seconds.
        frame_rate_hz: frame rate of the windows, Hz.
        miss_threshold_m: a prediction further than this from the truth at a horizon is a
            miss, metres.
        windows: (W,) bool mask or int indices of the windows to score; ``None`` = all.
        best_of_k: add the ``"convlstm-enet best-of-k"`` row (when ``p`` has candidates).

    Returns:
        ``{method: [HorizonMetrics per horizon]}``: ``"convlstm-enet"``, optionally its
        best-of-k row, then every baseline by name.
    """
    sel = slice(None) if windows is None else windows
    steps = p.true_xz_m.shape[1]
    horizons_s = tuple(h for h in horizons_s if round(h * frame_rate_hz) <= steps) or (steps / frame_rate_hz,)
    kw = {"horizons_s": horizons_s, "frame_rate_hz": frame_rate_hz, "miss_threshold_m": miss_threshold_m}
    true = p.true_xz_m[sel]
    out = {"convlstm-enet": summarise_errors(displacement_errors(p.model_xz_m[sel], true),
                                             topk_errors_m=p.topk_errors_m[sel], **kw)}
    if best_of_k and p.best_of_k_xz_m is not None:
        cand = p.best_of_k_xz_m[sel]  # (W, k, F, 2)
        err = np.linalg.norm(cand - true[:, None], axis=-1)  # (W, k, F)
        out[f"convlstm-enet best-of-{cand.shape[1]}"] = summarise_best_of_k(err, **kw)
    for name, xz in p.baselines.items():
        out[name] = summarise_errors(displacement_errors(xz[sel], true), **kw)
    return out


def validation_scores(model: ConvLSTMENet, val_sets: Mapping[str, Dataset], adapter: AdapterConfig,
                      batch_size: int, frame_rate_hz: float, progress: bool = False
                      ) -> tuple[float, dict[str, list[float]], float]:
    """Roll out every validation set; the trainer's selection criterion.

    Args:
        model: the forecaster.
        val_sets: validation datasets by name.
        adapter: the adapter settings the windows were rendered with.
        batch_size: windows per batch.
        frame_rate_hz: frame rate of the windows, Hz.
        progress: show tqdm bars.

    Returns:
        ``(score, per_set, loss)``: ``per_set`` maps each name to ``[ADE m, FDE m, ratio]`` at
        the last horizon, ratio = the model's ADE over the strongest baseline's on that set
        (NaN when that is 0); ``score`` is the mean ratio (lower is better); ``loss`` the mean
        of the sets' mean KL losses.

    Raises:
        BevappsError: a set without windows, or on another grid (see :func:`predict_windows`).
    """
    per, ratios, losses = {}, [], []
    for name, data in val_sets.items():
        pred = predict_windows(model, data, adapter, batch_size=batch_size, progress=progress)
        rows = evaluate_methods(pred, frame_rate_hz=frame_rate_hz, best_of_k=False)
        m = rows["convlstm-enet"][-1]
        best = min(v[-1].ade_m for k, v in rows.items() if k in BASELINES)
        ratio = m.ade_m / best if best > 0 else float("nan")
        per[name] = [m.ade_m, m.fde_m, ratio]
        ratios.append(ratio)
        losses.append(pred.loss)
    return float(np.mean(ratios)), per, float(np.mean(losses))


def format_validation(per: Mapping[str, list[float]]) -> str:
    """Per validation set: ADE, FDE and the ratio to the strongest baseline, on one line.

    Args:
        per: the ``per_set`` of :func:`validation_scores`: name → ``[ADE m, FDE m, ratio]``.

    Returns:
        ``"name: ADE a FDE f m (r× best baseline); …"``.
    """
    return "; ".join(f"{k}: ADE {v[0]:.3f} FDE {v[1]:.3f} m ({v[2]:.3f}× best baseline)" for k, v in per.items())


def progress_bar(iterable: Any, desc: str, enabled: bool) -> Any:
    """``iterable`` wrapped in a tqdm bar when ``enabled``.

    Args:
        iterable: what to iterate over.
        desc: the bar's label.
        enabled: whether to show a bar (tqdm is imported only then).

    Returns:
        ``iterable`` itself, or the tqdm wrapper around it.
    """
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, leave=False, dynamic_ncols=True)
