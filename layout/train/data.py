"""The training data: layout files, ID lists and splits, augmentation, the dataset and real-layout bank.

The layout on disk (``images/``, ``road/``, ``vehicle/``, ``visible/``, ``train.txt`` …) is
described in docs/layout.md ("Training data on disk").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageEnhance, UnidentifiedImageError
from torch import Tensor
from torch.utils.data import Dataset

from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import read_npz, read_text, text_lines
from layout.images import load_image, to_8bit
from layout.model_config import MonoLayoutConfig
from layout.train.config import DataSection, TrainSection

__all__ = [
    "IMAGE_EXTENSIONS",
    "LAYOUT_EXTENSIONS",
    "LayoutDataset",
    "RealLayoutBank",
    "collate_items",
    "colour_jitter",
    "dataset_split_ids",
    "find_file",
    "one_hot_layout",
    "read_layout_file",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
LAYOUT_EXTENSIONS = (".png", ".npz")


# -- reading layouts -------------------------------------------------------------------------------


def find_file(folder: Path, stem: str, extensions: Sequence[str]) -> Path | None:
    """``folder/stem + ext`` for the first of ``extensions`` that is a file, else None.

    Args:
        folder: the folder to look in.
        stem: the file name without extension (an image ID).
        extensions: the extensions to try, in order, with their dot (``".png"``).

    Returns:
        The first existing file, or None.
    """
    for ext in extensions:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def _resize_bool(a: np.ndarray, size: int) -> np.ndarray:
    if a.shape == (size, size):
        return a
    img = Image.fromarray(a.astype(np.uint8) * 255).resize((size, size), Image.Resampling.NEAREST)
    return np.asarray(img) >= 128


def read_layout_file(path: str | PathLike, size: int | None = None, key: str | None = None) -> np.ndarray:
    """A layout PNG / NPZ → (size, size) bool (occupied; PNG ≥ 128, NPZ > 0.5), nearest-resized.

    NPZ: the array under ``key``, else ``occupancy``, else the file's only array; (N, N) or
    one frame (1, N, N). PNG: 16-bit files are scaled to 8 bits first (:func:`~layout.images.to_8bit`).

    Args:
        path: a ``.npz`` file, or an image (any other extension, read with Pillow as grey).
        size: the side to resize to, cells, nearest-neighbour (None: keep the file's).
        key: the NPZ array to read first (None: ``occupancy``).

    Returns:
        (size, size) bool, True = occupied.

    Raises:
        InputFormatError: naming the file if it cannot be read, an NPZ has no such array, or the grid
            is not square (and, for NPZ, not 2-D numeric or boolean, or floats that are not
            probabilities: non-finite or outside [0, 1]).
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".npz":
            z = read_npz(path, "layout file")
            names = [n for n in (key, "occupancy") if n is not None and n in z]
            if not names and len(z) == 1:
                names = list(z)
            if not names:
                raise InputFormatError(f"no layout array: expected key {key or 'occupancy'!r}, "
                                       f"found {list(z)}", path)
            a = np.asarray(z[names[0]])
            if a.ndim == 3 and a.shape[0] == 1:  # one frame of a (T, N, N) sequence file
                a = a[0]
            if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.issubdtype(a.dtype, np.number) and a.dtype != bool:
                raise InputFormatError(f"layout array must be a square 2-D numeric grid, got {a.shape} {a.dtype}",
                                       path)
            if np.issubdtype(a.dtype, np.floating) and (not np.isfinite(a).all() or a.min() < 0 or a.max() > 1):
                finite = a[np.isfinite(a)]
                raise InputFormatError(
                    f"layout array {names[0]!r} holds {int(a.size - finite.size)} non-finite cell(s) and values in "
                    f"[{finite.min() if finite.size else float('nan'):g}, "
                    f"{finite.max() if finite.size else float('nan'):g}]; expected probabilities in [0, 1]", path)
            occ = a if a.dtype == np.bool_ else a > 0.5
        else:
            with Image.open(path) as img:
                g = np.asarray(to_8bit(img, path).convert("L"))
            if g.shape[0] != g.shape[1]:
                raise InputFormatError(f"layout image must be square, got {g.shape[1]}×{g.shape[0]}", path)
            occ = g >= 128
    except InputFormatError:
        raise
    except (OSError, ValueError, UnidentifiedImageError, EOFError) as exc:
        raise InputFormatError(f"cannot read layout: {exc}", path) from None
    return _resize_bool(occ, size) if size is not None else occ


def _read_ids(path: Path) -> list[str]:
    ids: dict[str, int] = {}
    for n, line in text_lines(read_text(path, "ID list"), path):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if any(c in s for c in "/\\") or s.startswith("."):
            raise InputFormatError(f"expected an image ID (file stem), got {s!r}", path, n)
        if s in ids:  # a frame listed twice would be trained on or scored twice
            raise InputFormatError(f"ID {s!r} is listed twice (first on line {ids[s]})", path, n)
        ids[s] = n
    return list(ids)


def dataset_split_ids(data: DataSection, split: str) -> list[str]:
    """IDs of ``split`` ("train" | "val" | "all") of the dataset at ``data.root``.

    "all" is every image stem of ``data.image_dir``, sorted. "train" / "val" read ``data.train_list`` /
    ``data.val_list`` when that file exists, else split the sorted IDs: the last
    ``round(len · val_fraction)`` (at least 1, at most all but one) are validation.

    Args:
        data: the ``[data]`` section of the training config.
        split: ``"train"``, ``"val"`` or ``"all"``.

    Returns:
        The image IDs (file stems).

    Raises:
        BevappsError: for an unknown ``split``.
        InputFormatError: if the image folder is missing or holds no image, an ID list has a line that
            is not a file stem, or fewer than 2 images are to be split without a list.
    """
    if split not in ("train", "val", "all"):
        raise BevappsError(f"unknown split {split!r}; valid: train, val, all")
    root = Path(data.root)
    image_dir = root / data.image_dir
    if not image_dir.is_dir():
        raise InputFormatError("image folder not found", image_dir)
    all_ids = sorted({p.stem for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS})
    if not all_ids:
        raise InputFormatError(f"no images ({', '.join(IMAGE_EXTENSIONS)})", image_dir)
    if split == "all":
        return all_ids
    listed = root / (data.train_list if split == "train" else data.val_list)
    if listed.is_file():
        return _read_ids(listed)
    if len(all_ids) < 2:
        raise InputFormatError(f"need at least 2 images to split train/val without {listed.name}", image_dir)
    n_val = min(len(all_ids) - 1, max(1, round(len(all_ids) * data.val_fraction)))
    return all_ids[:-n_val] if split == "train" else all_ids[-n_val:]


# -- augmentation ----------------------------------------------------------------------------------


def colour_jitter(img: Image.Image, rng: np.random.Generator, t: TrainSection) -> Image.Image:
    """Brightness, contrast, saturation and hue in random order (torchvision ColorJitter's PIL path).

    Args:
        img: an RGB image.
        rng: the generator of the factors and the order.
        t: the ``[train]`` section: ``brightness`` / ``contrast`` / ``saturation`` give factors drawn
            from ``[max(0, 1 − a), 1 + a]``, ``hue`` a shift in ``[−h, h]`` of the hue circle; 0 skips one.

    Returns:
        The jittered RGB image (a new one, or ``img`` when every amount is 0).
    """
    def factor(amount: float) -> float:
        return float(rng.uniform(max(0.0, 1 - amount), 1 + amount))

    ops: list[Callable[[Image.Image], Image.Image]] = []
    if t.brightness > 0:
        b = factor(t.brightness)
        ops.append(lambda im: ImageEnhance.Brightness(im).enhance(b))
    if t.contrast > 0:
        c = factor(t.contrast)
        ops.append(lambda im: ImageEnhance.Contrast(im).enhance(c))
    if t.saturation > 0:
        s = factor(t.saturation)
        ops.append(lambda im: ImageEnhance.Color(im).enhance(s))
    if t.hue > 0:
        h = float(rng.uniform(-t.hue, t.hue))

        def shift_hue(im: Image.Image) -> Image.Image:
            hh, ss, vv = im.convert("HSV").split()
            shifted = ((np.asarray(hh, dtype=np.int16) + int(round(h * 255))) % 256).astype(np.uint8)
            return Image.merge("HSV", (Image.fromarray(shifted, "L"), ss, vv)).convert("RGB")

        ops.append(shift_hue)
    for i in rng.permutation(len(ops)):
        img = ops[i](img)
    return img


# -- dataset ---------------------------------------------------------------------------------------


class LayoutDataset(Dataset):
    """(image, layouts) pairs of one split.

    Item: ``{"id": str, "image": (3, H, W) float32 in [0, 1], kind: (S, S) int64 in {0, 1}
    for each kind}``, S = layout side. With ``augment`` a per-item generator seeded by
    ``(seed, epoch, index)`` (call :meth:`set_epoch`) draws the flip and jitter, so runs
    are reproducible with any number of workers. ``cache_images`` keeps each resized image
    in memory (uint8, H·W·3 bytes per image) after its first use.

    Args:
        data: the ``[data]`` section: the dataset's root and folders.
        ids: the image IDs (file stems) of the split.
        model: the network's config: kinds, input size and layout side S.
        augment: the ``[train]`` section whose flip / jitter settings to apply (None: no augmentation).
        seed: the augmentation seed.
        with_visibility: add ``"visible"``, (S, S) bool (all True where the file is missing), and
            ``"has_visible"`` to each item.
        cache_images: keep the resized images in memory.

    Raises:
        BevappsError: for non-square layouts or an empty split.
        InputFormatError: naming the expected file, if an ID has no image or no layout of a kind.
    """

    def __init__(
        self,
        data: DataSection,
        ids: Sequence[str],
        model: MonoLayoutConfig,
        *,
        augment: TrainSection | None = None,
        seed: int = 0,
        with_visibility: bool = False,
        cache_images: bool = False,
    ) -> None:
        self.data, self.model_config, self.augment, self.seed = data, model, augment, seed
        self.cache_images = cache_images
        self._cache: np.ndarray | None = None  # (N, H, W, 3) uint8, allocated at the first cached image
        self._cached: np.ndarray = np.zeros(0, dtype=bool)
        self.root = Path(data.root)
        self.layout_size = model.layout_hw[0]
        if model.layout_hw[0] != model.layout_hw[1]:
            raise BevappsError("training needs square layouts (input height = width)")
        self.epoch = 0
        self.items: list[dict[str, Any]] = []
        image_dir = self.root / data.image_dir
        for id_ in ids:
            image = find_file(image_dir, id_, IMAGE_EXTENSIONS)
            if image is None:
                raise InputFormatError(f"no image for ID {id_!r} ({'/'.join(IMAGE_EXTENSIONS)})",
                                       image_dir / f"{id_}.png")
            item: dict[str, Any] = {"id": id_, "image": image}
            for kind in model.kinds:
                folder = self.root / getattr(data, f"{kind}_dir")
                layout = find_file(folder, id_, LAYOUT_EXTENSIONS)
                if layout is None:
                    raise InputFormatError(f"no {kind} layout for image {id_!r} (.png or .npz)",
                                           folder / f"{id_}.png")
                item[kind] = layout
            if with_visibility:
                item["visible"] = find_file(self.root / data.visible_dir, id_, LAYOUT_EXTENSIONS)
            self.items.append(item)
        if not self.items:
            raise BevappsError(f"empty split in {self.root}")

    def add_items(self, other: "LayoutDataset") -> None:
        """Append the pairs of another dataset (its files; this dataset's augmentation and cache).

        Args:
            other: a dataset of the same kinds and input size, e.g. another root's.

        Raises:
            BevappsError: if its kinds or layout size differ.
        """
        if other.model_config.kinds != self.model_config.kinds or other.layout_size != self.layout_size:
            raise BevappsError(f"{other.root}: kinds / layout size differ from those of {self.root}")
        self.items.extend(other.items)

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch that seeds the augmentation generators (with the seed and item index).

        Args:
            epoch: the epoch number.
        """
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def _rgb(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 image of item ``index`` at the model's input size (cached if asked)."""
        if self._cache is not None and self._cached[index]:
            return self._cache[index]
        cfg = self.model_config
        rgb = (load_image(self.items[index]["image"], cfg.input_width_px, cfg.input_height_px)
               .transpose(1, 2, 0) * 255).round().astype(np.uint8)
        if self.cache_images:
            # One block for all images, not one array each: separate 0.8 MB arrays kept between the
            # decoder's freed temporaries held the heap at about 4x their size (1 200 images of 512 px:
            # 3.9 GB resident against 1.2 GB in one block; out of memory at 11 760 images, 24 GB).
            if self._cache is None or len(self._cache) != len(self.items):
                self._cache = np.empty((len(self.items), *rgb.shape), dtype=np.uint8)
                self._cached = np.zeros(len(self.items), dtype=bool)
            self._cache[index] = rgb
            self._cached[index] = True
        return rgb

    @property
    def cached_images(self) -> int:
        """How many images :attr:`cache_images` holds in memory so far."""
        return int(self._cached.sum())

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.items[index]
        cfg = self.model_config
        layouts = {k: read_layout_file(item[k], self.layout_size, key=k) for k in cfg.kinds}
        rgb = self._rgb(index)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            flip = rng.random() < self.augment.flip_probability
            jitter = rng.random() < self.augment.jitter_probability
            if flip or jitter:
                img = Image.fromarray(rgb)
                if flip:
                    img = img.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
                    layouts = {k: v[:, ::-1] for k, v in layouts.items()}
                if jitter:
                    img = colour_jitter(img, rng, self.augment)
                rgb = np.asarray(img)
        image = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float().div_(255.0)
        out: dict[str, Any] = {"id": item["id"], "image": image}
        for k, v in layouts.items():
            out[k] = torch.from_numpy(np.ascontiguousarray(v).astype(np.int64))
        if "visible" in item:
            vis = item["visible"]
            out["visible"] = (torch.from_numpy(read_layout_file(vis, self.layout_size, key="visible"))
                              if vis is not None else torch.ones(self.layout_size, self.layout_size, dtype=torch.bool))
            out["has_visible"] = vis is not None
        return out


class RealLayoutBank:
    """Real layouts for the discriminator: every PNG/NPZ of a folder, as (M, S, S) bool.

    Args:
        folder: the folder of layout files (read with :func:`read_layout_file`).
        size: the layout side S, cells (files are nearest-resized to it).
        key: the NPZ array to read (None: ``occupancy`` or the only one).

    Raises:
        InputFormatError: if the folder is missing, holds no ``.png`` / ``.npz`` file, or a file
            cannot be read.
    """

    def __init__(self, folder: str | PathLike, size: int, key: str | None = None) -> None:
        folder = Path(folder)
        if not folder.is_dir():
            raise InputFormatError("folder of real layouts not found", folder)
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in LAYOUT_EXTENSIONS)
        if not files:
            raise InputFormatError("no layout files (.png / .npz) in the folder of real layouts", folder)
        self.layouts = np.stack([read_layout_file(p, size, key=key) for p in files])

    def __len__(self) -> int:
        return len(self.layouts)

    def sample(self, n: int, rng: np.random.Generator, flip_probability: float = 0.5) -> Tensor:
        """n random layouts (randomly flipped) → (n, 2, S, S) float32 one-hot.

        Args:
            n: how many to draw (with replacement).
            rng: the generator of the picks and flips.
            flip_probability: the chance each one is mirrored left–right.

        Returns:
            (n, 2, S, S) float32 one-hot (channel 1: occupied).
        """
        picked = self.layouts[rng.integers(0, len(self.layouts), size=n)].copy()
        flips = rng.random(n) < flip_probability
        picked[flips] = picked[flips][:, :, ::-1]
        return one_hot_layout(torch.from_numpy(picked.astype(np.int64)))


def one_hot_layout(target: Tensor) -> Tensor:
    """(B, S, S) int64 class map → (B, 2, S, S) float32 one-hot.

    Args:
        target: (B, S, S) int64 class map, 0 = free, 1 = occupied.

    Returns:
        (B, 2, S, S) float32 one-hot.
    """
    return F.one_hot(target, 2).permute(0, 3, 1, 2).float()


def collate_items(items: list[dict[str, Any]]) -> dict[str, Any]:
    """A batch of :class:`LayoutDataset` items: tensors stacked along a new first axis, the rest as lists.

    Args:
        items: the items (dicts with the same keys), at least one.

    Returns:
        {key: (B, …) stacked tensor, or a list of B values}.
    """
    out: dict[str, Any] = {}
    for key in items[0]:
        values = [it[key] for it in items]
        out[key] = torch.stack(values) if isinstance(values[0], Tensor) else values
    return out
