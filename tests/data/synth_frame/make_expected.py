"""Rewrite ``expected.npz`` beside this file: the packaged layout network's layout of ``image.png``.

``image.png`` is frame 15 of scene 0000 of ``bevapps synth --scenes 12 --frames 30 --seed 3000
--config configs/synth_layout.toml`` (a test scene of the packaged model, never used in training
or selection); ``road.png`` / ``vehicle.png`` are its BEV ground truth. Run this after retraining
the packaged weights: ``python tests/data/synth_frame/make_expected.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from layout import MonoLayout
from layout.metrics import frame_iou
from layout.train import read_layout_file

HERE = Path(__file__).resolve().parent


def main() -> None:
    torch.set_num_threads(1)
    layout = MonoLayout.pretrained().optimise_for_inference().predict(HERE / "image.png")
    out = {}
    for kind in ("road", "vehicle"):
        pred = getattr(layout, kind) > 0.5
        truth = read_layout_file(HERE / f"{kind}.png", pred.shape[0])
        out[kind] = np.packbits(pred)
        out[f"{kind}_iou"] = np.float64(frame_iou(pred, truth))
        print(f"{kind}: IoU {out[f'{kind}_iou']:.4f} against the ground truth, {int(pred.sum())} cells")
    np.savez_compressed(HERE / "expected.npz", **out)


if __name__ == "__main__":
    main()
