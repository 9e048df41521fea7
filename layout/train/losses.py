"""The training losses: weighted cross-entropy of the layouts and the adversarial terms."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["discriminator_loss", "generator_adversarial_loss", "layout_loss", "soft_jaccard_loss"]


def layout_loss(logits: Tensor, target: Tensor, foreground_weight: float) -> Tensor:
    """Weighted cross-entropy: logits (B, 2, S, S), target (B, S, S) int64 → scalar (weights [1, w])."""
    weight = torch.tensor([1.0, float(foreground_weight)], device=logits.device, dtype=logits.dtype)
    return F.cross_entropy(logits, target, weight=weight)


def soft_jaccard_loss(logits: Tensor, target: Tensor, smooth: float = 1.0) -> Tensor:
    """1 − soft IoU of the occupied class, per frame and then averaged: the metric of the targets.

    logits (B, 2, S, S), target (B, S, S) int64 → scalar. ``smooth`` (cells) keeps a frame whose
    truth and prediction are both empty at zero loss and bounds the gradient of near-empty frames.
    """
    p = torch.softmax(logits.float(), dim=1)[:, 1]
    t = target.float()
    inter = (p * t).sum(dim=(1, 2))
    union = p.sum(dim=(1, 2)) + t.sum(dim=(1, 2)) - inter
    return (1.0 - (inter + smooth) / (union + smooth)).mean()


def generator_adversarial_loss(discriminator: nn.Module, fake_probs: Tensor) -> Tensor:
    """The decoder's adversarial term: make D call its (B, 2, S, S) softmax layouts real."""
    pred = discriminator(fake_probs)
    return F.binary_cross_entropy_with_logits(pred, torch.ones_like(pred))


def discriminator_loss(discriminator: nn.Module, fake_probs: Tensor, real: Tensor) -> Tensor:
    """D's loss on detached fakes (label 0) and real layouts (label 1), both (B, 2, S, S).

    One forward over the concatenated batch (safe under DistributedDataParallel); D
    returns logits, so this is a single sigmoid inside ``BCEWithLogits``.
    """
    pred = discriminator(torch.cat([fake_probs.detach(), real.to(fake_probs)], dim=0))
    labels = torch.cat([torch.zeros(len(fake_probs)), torch.ones(len(real))]).to(pred)
    labels = labels.view(-1, *([1] * (pred.ndim - 1))).expand_as(pred)
    b = len(fake_probs)
    return (F.binary_cross_entropy_with_logits(pred[:b], labels[:b])
            + F.binary_cross_entropy_with_logits(pred[b:], labels[b:]))
