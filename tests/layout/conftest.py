"""Fixtures of the layout tests: a writer of small synthetic training datasets.

``write_layout_dataset`` (a session fixture) returns :func:`write_synthetic_dataset`, which
writes pairs in the on-disk format of docs/layout.md ("Training data on disk").
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image


def write_synthetic_dataset(
    root: str | os.PathLike, n: int, *, image_size_px: int = 128, seed: int = 0, n_val: int = 0
) -> Path:
    """Write ``n`` synthetic (image, road, vehicle) pairs in the on-disk format; returns ``root``.

    Each image is a noisy, roughly top-down rendering of its layouts (side
    ``image_size_px / 4``): a grey road band centred at one of three lateral positions and
    one red vehicle block in one of three lanes at one of two distances, with the block's
    position jittered by up to a cell. A network can learn the mapping in a few epochs. IDs
    are ``000000`` …; with ``n_val`` the last ``n_val`` IDs go to ``val.txt``, the others to
    ``train.txt``. Road layouts are written as PNG, vehicle layouts as NPZ (both formats).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    s = image_size_px // 4
    for sub in ("images", "road", "vehicle"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    ids = []
    h, w, half = max(2, s // 4), max(2, s // 5), max(2, s // 8)
    for i in range(n):
        id_ = f"{i:06d}"
        ids.append(id_)
        road = np.zeros((s, s), bool)
        centre = int(rng.choice([s // 3, s // 2, 2 * s // 3]))
        road[:, max(0, centre - half):centre + half] = True
        vehicle = np.zeros((s, s), bool)
        c0 = int(rng.choice([s // 6, s // 2 - w // 2, 5 * s // 6 - w])) + int(rng.integers(-1, 2))
        r0 = int(rng.choice([s // 8, s // 2])) + int(rng.integers(-1, 2))
        c0, r0 = int(np.clip(c0, 0, s - w)), int(np.clip(r0, 0, s - h))
        vehicle[r0:r0 + h, c0:c0 + w] = True
        up = np.kron(np.stack([road, vehicle]).astype(np.float32), np.ones((4, 4), np.float32))
        img = 0.25 + 0.05 * rng.standard_normal((image_size_px, image_size_px, 3))
        img += up[0][..., None] * np.array([0.2, 0.2, 0.2])
        img = np.where(up[1][..., None] > 0, np.array([0.9, 0.2, 0.1]), img)
        Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).save(root / "images" / f"{id_}.png")
        Image.fromarray(road.astype(np.uint8) * 255).save(root / "road" / f"{id_}.png")
        np.savez(root / "vehicle" / f"{id_}.npz", vehicle=vehicle)
    if n_val:
        (root / "train.txt").write_text("\n".join(ids[:-n_val]) + "\n")
        (root / "val.txt").write_text("\n".join(ids[-n_val:]) + "\n")
    return root


@pytest.fixture(scope="session")
def write_layout_dataset():
    """:func:`write_synthetic_dataset`, for tests that build their own datasets."""
    return write_synthetic_dataset
