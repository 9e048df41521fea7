"""Scoring a model on a layout dataset (mean IoU, pooled IoU, precision; clean and official rules)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch.utils.data import DataLoader

from bevcore.errors import BevappsError
from layout.network.flip_average import occupancy_probabilities
from layout.metrics import ClassScores, LayoutScorer
from layout.network.monolayout import MonoLayout
from layout.train.data import LayoutDataset, collate_items

__all__ = ["evaluate_on_dataset", "progress_bar"]


def progress_bar(iterable: Any, desc: str, enabled: bool) -> Any:
    """``iterable`` wrapped in a tqdm bar when ``enabled``, else unchanged.

    Args:
        iterable: what to iterate over.
        desc: the bar's label.
        enabled: show the bar (tqdm is imported only then).

    Returns:
        The tqdm-wrapped iterable, or ``iterable`` itself.
    """
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, leave=False, dynamic_ncols=True)


@torch.inference_mode()
def evaluate_on_dataset(
    model: MonoLayout,
    dataset: LayoutDataset,
    *,
    kinds: Sequence[str] | None = None,
    batch_size: int = 8,
    device: torch.device | str | None = None,
    progress: bool = False,
) -> dict[str, dict[str, ClassScores]]:
    """Run ``model`` over a dataset → {kind: {"clean": ClassScores, "official": ClassScores}}.

    "official" applies the official evaluation's empty-frame rules (``empty_frames_score_one``).
    Cells count as occupied where the softmax's channel 1 > 0.5 (the official argmax). Visibility
    masks, where the dataset has them, give the occluded-region IoU. Runs in eval mode; the
    model's previous mode is restored. With ``model.flip_average`` set, the probabilities are the
    mean with the mirror image's (:mod:`layout.network.flip_average`).

    Args:
        model: the network (already on ``device``).
        dataset: the split to score; its items' (S, S) layouts must match the model's.
        kinds: which of the model's kinds to score (None: all).
        batch_size: images per forward pass.
        device: where the images are sent (None: the model's device).
        progress: show a tqdm bar.

    Returns:
        {kind: {"clean": :class:`ClassScores`, "official": :class:`ClassScores`}}.

    Raises:
        BevappsError: if the model does not predict a kind, the dataset was opened without it, or
            the layout sizes differ.
    """
    kinds = tuple(model.kinds if kinds is None else kinds)
    not_predicted = [k for k in kinds if k not in model.kinds]
    if not_predicted:
        raise BevappsError(f"the model predicts {'+'.join(model.kinds)}, not {not_predicted}")
    missing = [k for k in kinds if k not in dataset.model_config.kinds]
    if missing:
        raise BevappsError(f"the dataset was opened without {missing} layouts")
    if model.config.layout_hw[0] != dataset.layout_size:
        raise BevappsError(f"model layouts are {model.config.layout_hw}, dataset's {dataset.layout_size}²")
    device = torch.device(device) if device is not None else model.device
    was_training = model.training
    model.eval()
    scorers = {k: {"clean": LayoutScorer(), "official": LayoutScorer(empty_frames_score_one=True)}
               for k in kinds}
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_items)
    try:
        for batch in progress_bar(loader, "eval", progress):
            probs = occupancy_probabilities(model, batch["image"].to(device=device, dtype=model.dtype),
                                            model.flip_average)
            for k in kinds:
                pred = probs[k] > 0.5
                true = batch[k].numpy().astype(bool)
                for j in range(len(pred)):
                    vis = None
                    if "visible" in batch and batch["has_visible"][j]:
                        vis = batch["visible"][j].numpy()
                    for s in scorers[k].values():
                        s.update(pred[j], true[j], vis)
    finally:
        model.train(was_training)
    return {k: {name: s.result() for name, s in v.items()} for k, v in scorers.items()}
