"""The forecaster's training losses and their targets (heatmap KL, soft-argmax distance)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from bevcore.errors import BevappsError
from forecast.inputs.adapter import AdapterConfig
from forecast.network.model import ConvLSTMENet
from forecast.network.moving_frame import heatmap_positions
from forecast.network.steps import heatmap, is_moving_frame, target_heatmaps

__all__ = ["check_batch_grid", "future_targets", "heatmap_kl_loss", "in_grid", "soft_position_loss"]


def heatmap_kl_loss(logits: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Mean KL(target ‖ softmax(logits)) over valid maps.

    The target is clamped at 0 and normalised here to sum to 1; maps with (near) zero target
    mass are skipped too.

    Args:
        logits: (..., N, N) float raw scores of the predicted maps.
        target: (..., N, N) float target maps, ≥ 0 (need not be normalised).
        valid: (...) bool which maps count.

    Returns:
        A scalar tensor (0, still attached to ``logits``, without any valid map).
    """
    q = target.flatten(-2).clamp_min(0)
    mass = q.sum(-1)
    ok = valid & (mass > 1e-6)
    if not ok.any():
        return logits.sum() * 0.0
    q = q[ok] / mass[ok, None]
    logp = torch.log_softmax(logits.flatten(-2)[ok], dim=-1)
    kl = (q * (torch.log(q.clamp_min(1e-30)) - logp)).sum(-1)
    return kl.mean()


def soft_position_loss(model: ConvLSTMENet, logits: Tensor, offsets_xz_m: Tensor, true_xz_m: Tensor,
                       valid: Tensor) -> Tensor:
    """Mean distance, metres, between the soft-argmax of each predicted map and the true centre.

    ADE itself, differentiable (integral regression), so the heatmaps' expectation is trained
    to be where the target goes, not only their shape.

    Args:
        model: the forecaster (its head grid and heatmap function).
        logits: (B, S, N, N) float raw scores of the predicted maps.
        offsets_xz_m: (B, S, 2) float offsets of the maps' frames, metres (zeros for the grid
            frame).
        true_xz_m: (B, S, 2) float true centres, metres (NaN allowed where not ``valid``).
        valid: (B, S) bool which maps count.

    Returns:
        A scalar tensor, metres (0, still attached to ``logits``, without any valid map).
    """
    if not bool(valid.any()):
        return logits.sum() * 0.0
    pos = heatmap_positions(heatmap(logits), model.head_grid, "soft-argmax") + offsets_xz_m
    err = torch.linalg.vector_norm(pos - torch.nan_to_num(true_xz_m.to(pos.dtype)), dim=-1)
    return err[valid].mean()


def future_targets(model: ConvLSTMENet, adapter: AdapterConfig, batch: Mapping[str, Any],
                   offsets: Tensor) -> tuple[Tensor, Tensor]:
    """The true future heatmaps on the frames the model predicts on, and which are valid.

    For ``frame = "grid"`` the adapter's maps of the batch; for ``"cv"`` Gaussians (the
    adapter's sigma) of the true centres on each step's constant-velocity frame.

    Args:
        model: the forecaster.
        adapter: the adapter settings (``sigma_m``, metres).
        batch: a batch of :func:`forecast.inputs.dataset.collate_samples` (``future_heatmaps``,
            ``future_in_grid``, ``future_xz_m``).
        offsets: (B, F, 2) float offsets of the predicted frames, metres
            (:func:`forecast.network.rollout.output_offsets`).

    Returns:
        ``(maps, valid)``: target maps (B, F, N, N) float and (B, F) bool (on the grid and
        finite).
    """
    if not is_moving_frame(model):
        return batch["future_heatmaps"], batch["future_in_grid"]
    xz = batch["future_xz_m"].to(offsets.dtype)
    finite = torch.isfinite(xz).all(-1)
    maps, inside = target_heatmaps(model, torch.nan_to_num(xz), offsets, adapter.sigma_m)
    return maps, inside & finite


def in_grid(model: ConvLSTMENet, xz_m: Tensor) -> Tensor:
    """Whether points lie on the model's input grid.

    Args:
        model: the forecaster.
        xz_m: (..., 2) float points ``(x, z)``, metres.

    Returns:
        (...) bool tensor (on the CPU).
    """
    return torch.from_numpy(model.grid.contains(xz_m.detach().cpu().numpy()))


def check_batch_grid(model: ConvLSTMENet, batch: Mapping[str, Any]) -> None:
    """Check that the batch's windows are on the model's grid.

    Args:
        model: the forecaster.
        batch: a batch of :func:`forecast.inputs.dataset.collate_samples` (``inputs (B, H, 5, N, N)``).

    Returns:
        ``None``.

    Raises:
        BevappsError: the windows' grid side N differs from the model's ``grid_size``.
    """
    n = batch["inputs"].shape[-1]
    if n != model.config.grid_size:
        raise BevappsError(f"the windows are on a {n}² grid, the model on {model.config.grid_size}² "
                           f"({model.grid}); use the adapter's native grid of that size")
