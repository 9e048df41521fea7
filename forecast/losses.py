"""The forecaster's training losses and their targets (heatmap KL, soft-argmax distance)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from bevcore.errors import BevappsError
from forecast.infer_adapter import AdapterConfig
from forecast.model import ConvLSTMENet, heatmap_positions

__all__ = ["check_batch_grid", "future_targets", "heatmap_kl_loss", "in_grid", "soft_position_loss"]


def heatmap_kl_loss(logits: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Mean KL(target ‖ softmax(logits)) over valid maps.

    logits, target: (..., N, N) (target ≥ 0, normalised here to sum to 1); valid: (...)
    bool. Maps with (near) zero target mass are skipped too. Returns a scalar (0 without
    any valid map).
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
    """Mean distance, metres, between the soft-argmax (expectation) of each predicted map
    (logits (B, S, N, N) on frames with offsets (B, S, 2)) and the true centre (B, S, 2),
    over the ``valid`` (B, S) maps: ADE itself, differentiable (integral regression), so the
    heatmaps' expectation is trained to be where the target goes, not only their shape."""
    if not bool(valid.any()):
        return logits.sum() * 0.0
    pos = heatmap_positions(model.heatmap(logits), model.head_grid, "soft-argmax") + offsets_xz_m
    err = torch.linalg.vector_norm(pos - torch.nan_to_num(true_xz_m.to(pos.dtype)), dim=-1)
    return err[valid].mean()


def future_targets(model: ConvLSTMENet, adapter: AdapterConfig, batch: Mapping[str, Any],
                   offsets: Tensor) -> tuple[Tensor, Tensor]:
    """The true future heatmaps on the frames the model predicts on, and which are valid:
    the adapter's maps on the grid for ``frame = "grid"``; for ``"cv"`` Gaussians (the
    adapter's sigma) of the true centres on each step's constant-velocity frame."""
    if not model.moving_frame:
        return batch["future_heatmaps"], batch["future_in_grid"]
    xz = batch["future_xz_m"].to(offsets.dtype)
    finite = torch.isfinite(xz).all(-1)
    maps, inside = model.target_heatmaps(torch.nan_to_num(xz), offsets, adapter.sigma_m)
    return maps, inside & finite


def in_grid(model: ConvLSTMENet, xz_m: Tensor) -> Tensor:
    """Whether points (..., 2) metres lie on the model's input grid (...,) bool."""
    return torch.from_numpy(model.grid.contains(xz_m.detach().cpu().numpy()))


def check_batch_grid(model: ConvLSTMENet, batch: Mapping[str, Any]) -> None:
    """Raises BevappsError unless the batch's windows are on the model's grid."""
    n = batch["inputs"].shape[-1]
    if n != model.config.grid_size:
        raise BevappsError(f"the windows are on a {n}² grid, the model on {model.config.grid_size}² "
                           f"({model.grid}); use the adapter's native grid of that size")
