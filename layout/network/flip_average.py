"""Occupancy probabilities of a MonoLayout, optionally averaged with those of the mirror image.

Test-time flip averaging: the image mirrored left–right shows the scene mirrored about the
camera's forward axis, so the network's layout of it, mirrored back across the grid's columns
(lateral x), is a second estimate of the same layout. The packaged network was trained with
random horizontal flips of image and layouts together (``[train] flip_probability``), the same
mirroring, so both estimates are in its training distribution. Averaging the two probabilities
raised the packaged model's per-frame vehicle mIoU on the synthetic validation scenes by about
0.017 (layout/weights/MODEL_CARD.md), at twice the inference time.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def occupancy_probabilities(model, x: Tensor, flip_average: bool = False) -> dict[str, np.ndarray]:
    """Softmax channel 1 (occupied) of each kind's logits, as float32 numpy arrays (no gradients).

    Args:
        model: a :class:`layout.MonoLayout` (its checked :meth:`~layout.MonoLayout.logits`).
        x: (B, 3, H, W) float RGB in [0, 1], at the model's input size, device and dtype.
        flip_average: also run ``x`` mirrored left–right and average its mirrored-back probabilities
            with the plain ones (one batch of 2B images).

    Returns:
        {kind: (B, H/4, W/4) float32 occupancy probabilities in [0, 1]}.

    Raises:
        BevappsError: from :meth:`~layout.MonoLayout.logits`, for an input of the wrong shape.
    """
    batch = torch.cat([x, torch.flip(x, dims=[3])]) if flip_average else x
    with torch.no_grad():
        logits_by_kind = model.logits(batch)
    out = {}
    for kind, logits in logits_by_kind.items():
        probs = torch.softmax(logits.float(), dim=1)[:, 1]
        if flip_average:
            half = x.shape[0]
            probs = 0.5 * (probs[:half] + torch.flip(probs[half:], dims=[2]))
        out[kind] = probs.cpu().numpy()
    return out
