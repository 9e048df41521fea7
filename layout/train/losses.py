"""The training losses: weighted cross-entropy of the layouts and the adversarial terms."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["discriminator_loss", "generator_adversarial_loss", "layout_loss", "soft_jaccard_loss"]


def layout_loss(logits: Tensor, target: Tensor, foreground_weight: float) -> Tensor:
    """Weighted cross-entropy of the layout logits (class weights ``[1, foreground_weight]``).

    Args:
        logits: (B, 2, S, S) float decoder logits.
        target: (B, S, S) int64 class map, 0 = free, 1 = occupied.
        foreground_weight: the weight of the occupied class.

    Returns:
        Scalar tensor: the weighted mean over cells.
    """
    weight = torch.tensor([1.0, float(foreground_weight)], device=logits.device, dtype=logits.dtype)
    return F.cross_entropy(logits, target, weight=weight)


def soft_jaccard_loss(logits: Tensor, target: Tensor, smooth: float = 1.0) -> Tensor:
    """1 − soft IoU of the occupied class, per frame and then averaged: the metric of the targets.

    Args:
        logits: (B, 2, S, S) float decoder logits (softmax in float32).
        target: (B, S, S) int64 class map, 0 = free, 1 = occupied.
        smooth: added to intersection and union, cells; keeps a frame whose truth and prediction
            are both empty at zero loss and bounds the gradient of near-empty frames.

    Returns:
        Scalar float32 tensor in [0, 1].
    """
    p = torch.softmax(logits.float(), dim=1)[:, 1]
    t = target.float()
    inter = (p * t).sum(dim=(1, 2))
    union = p.sum(dim=(1, 2)) + t.sum(dim=(1, 2)) - inter
    return (1.0 - (inter + smooth) / (union + smooth)).mean()


def generator_adversarial_loss(discriminator: nn.Module, fake_probs: Tensor) -> Tensor:
    """The decoder's adversarial term: make D call its (B, 2, S, S) softmax layouts real.

    Args:
        discriminator: D, returning real-vs-fake logits (:class:`~layout.network.blocks.PatchDiscriminator`).
        fake_probs: (B, 2, S, S) float softmax layouts of the decoder (not detached).

    Returns:
        Scalar tensor: binary cross-entropy of D's logits against label 1.
    """
    pred = discriminator(fake_probs)
    return F.binary_cross_entropy_with_logits(pred, torch.ones_like(pred))


def discriminator_loss(discriminator: nn.Module, fake_probs: Tensor, real: Tensor) -> Tensor:
    """D's loss on detached fakes (label 0) and real layouts (label 1), both (B, 2, S, S).

    One forward over the concatenated batch (safe under DistributedDataParallel); D
    returns logits, so this is a single sigmoid inside ``BCEWithLogits``.

    Args:
        discriminator: D, returning real-vs-fake logits.
        fake_probs: (B, 2, S, S) float softmax layouts of the decoder (detached here).
        real: (B_r, 2, S, S) real one-hot layouts (moved to ``fake_probs``' device and dtype).

    Returns:
        Scalar tensor: the mean BCE on the fakes plus the mean BCE on the real layouts.
    """
    pred = discriminator(torch.cat([fake_probs.detach(), real.to(fake_probs)], dim=0))
    labels = torch.cat([torch.zeros(len(fake_probs)), torch.ones(len(real))]).to(pred)
    labels = labels.view(-1, *([1] * (pred.ndim - 1))).expand_as(pred)
    b = len(fake_probs)
    return (F.binary_cross_entropy_with_logits(pred[:b], labels[:b])
            + F.binary_cross_entropy_with_logits(pred[b:], labels[b:]))
