"""Training and dataset evaluation of MonoLayout on (image, road BEV, vehicle BEV) pairs.

Dataset on disk (``root`` of :class:`DataSection`; folder names configurable)::

    ROOT/
      images/ID.png | ID.jpg | ID.jpeg   camera images, any size (resized to the model input
                                         with Pillow LANCZOS, converted to RGB)
      road/ID.png | ID.npz               road layout of image ID        (needed if "road" is trained)
      vehicle/ID.png | ID.npz            vehicle layout of image ID     (needed if "vehicle" is trained)
      visible/ID.png | ID.npz            optional visibility mask (True/255 = visible), for
                                         the occluded-region IoU of ``evaluate_on_dataset``
      train.txt, val.txt                 optional: one ID per line. Without them all image IDs
                                         are sorted and the last ``val_fraction`` go to val.

Layouts are top views in the BEV grid convention (:mod:`layout.grid`): row 0 is the far
edge (``range_m`` ahead), columns run left to right, the camera sits below the bottom
centre — the orientation of the official MonoLayout PNGs (``vehicle_256/``, ``road_dense128/``
…), which can be used directly by pointing ``vehicle_dir`` / ``road_dir`` at them.
A PNG layout is read as 8-bit grey and a cell is occupied at a value ≥ 128 (255 in the
official data); an ``.npz`` holds a 2-D array under the kind's name (``road`` / ``vehicle``,
as ``bevapps layout`` writes them) or ``occupancy``, occupied > 0.5. Layouts of another
size are resized (nearest) to the model's layout size (input size / 4).

Real samples for the adversarial term come from a folder of layout PNG/NPZ files of any
size (``real_road_dir``, e.g. the official OpenStreetMap patches ``data/osm``); without one,
the batch's own ground truth is used (as the official code does for vehicles).

Training follows the official recipe — Adam (lr 1e-5, constant: the official StepLR is
never stepped), batch 16, cross-entropy with foreground weight 5 (road) / 15 (vehicle),
adversarial term weight 0.01 from epoch 6 (the official ``epoch > 5``), horizontal flip of
image and layouts together and colour jitter (brightness/contrast/saturation ±0.2, hue
±0.1), each with probability 0.5 — with the official bugs fixed: the discriminator outputs
logits (no sigmoid before ``BCEWithLogitsLoss``), it sees softmax probabilities rather than
raw logits, the fake sample is detached for the discriminator step (the official backward
of ``loss_D`` leaked into the generator's gradients), and road+vehicle mode works (a shared
encoder, one decoder, loss weight and discriminator per kind).
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageEnhance, UnidentifiedImageError
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from layout.errors import BevappsError, InputFormatError
from layout.fsutil import read_text, text_lines
from layout.metrics import ClassScores, LayoutScorer
from layout.monolayout import (
    CHECKPOINT_FORMAT,
    MonoLayout,
    MonoLayoutConfig,
    PatchDiscriminator,
    load_image,
    load_official_discriminator,
    load_weights_file,
    to_8bit,
)

__all__ = [
    "DataSection",
    "EpochRecord",
    "LayoutDataset",
    "LayoutTrainConfig",
    "LayoutTrainer",
    "ModelSection",
    "RealLayoutBank",
    "TrainSection",
    "discriminator_loss",
    "evaluate_on_dataset",
    "generator_adversarial_loss",
    "layout_loss",
    "load_train_config",
    "read_layout_file",
    "train_layout",
    "write_synthetic_dataset",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
LAYOUT_EXTENSIONS = (".png", ".npz")


# -- configuration (configs/layout.toml) ---------------------------------------------------------


@dataclass(frozen=True)
class ModelSection:
    """[model]: kinds trained on one shared encoder, input size (multiples of 128), BEV extent."""

    kinds: tuple[str, ...] = ("vehicle",)
    input_height_px: int = 512
    input_width_px: int = 512
    range_m: float = 40.0

    def to_model_config(self) -> MonoLayoutConfig:
        return MonoLayoutConfig(kinds=self.kinds, input_height_px=self.input_height_px,
                                input_width_px=self.input_width_px, range_m=self.range_m)


@dataclass(frozen=True)
class DataSection:
    """[data]: where the dataset is (see the module docstring for the layout on disk)."""

    root: str = ""
    image_dir: str = "images"
    road_dir: str = "road"
    vehicle_dir: str = "vehicle"
    visible_dir: str = "visible"
    train_list: str = "train.txt"
    val_list: str = "val.txt"
    val_fraction: float = 0.1
    real_road_dir: str = ""
    real_vehicle_dir: str = ""
    val_root: str = ""


@dataclass(frozen=True)
class TrainSection:
    """[train]: optimisation, augmentation, checkpoints. Defaults are the official recipe's."""

    epochs: int = 100
    batch_size: int = 16
    lr: float = 1e-5
    lr_discriminator: float = 1e-5
    road_weight: float = 5.0
    vehicle_weight: float = 15.0
    adversarial_weight: float = 0.01
    jaccard_weight: float = 0.0
    adversarial_start_epoch: int = 6
    flip_probability: float = 0.5
    jitter_probability: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1
    seed: int = 0
    num_workers: int = 0
    device: str = "auto"
    out_dir: str = "out/layout"
    pretrained_trunk: str = ""
    init_weights: str = ""
    progress: bool = True
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    weight_decay: float = 0.0
    precision: str = "fp32"
    time_limit_min: float = 0.0
    cache_images: bool = False
    best_metric: str = "iou_pooled"
    threads: int = 0


LR_SCHEDULES = ("constant", "cosine")
PRECISIONS = ("fp32", "bf16")
BEST_METRICS = ("iou_pooled", "iou")


@dataclass(frozen=True)
class LayoutTrainConfig:
    """The whole training job: ``[model]``, ``[data]``, ``[train]`` of ``configs/layout.toml``."""

    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    train: TrainSection = field(default_factory=TrainSection)

    def __post_init__(self) -> None:
        self.model.to_model_config()  # validates kinds and sizes
        t = self.train
        for name in ("epochs", "batch_size"):
            if getattr(t, name) < 1:
                raise BevappsError(f"train.{name} must be >= 1, got {getattr(t, name)}")
        if t.batch_size < 2:
            raise BevappsError("train.batch_size must be >= 2 (batch norm on the 1×1 bottleneck)")
        for name in ("flip_probability", "jitter_probability"):
            if not 0.0 <= getattr(t, name) <= 1.0:
                raise BevappsError(f"train.{name} must lie in [0, 1], got {getattr(t, name)}")
        if not 0.0 < self.data.val_fraction < 1.0:
            raise BevappsError(f"data.val_fraction must lie in (0, 1), got {self.data.val_fraction}")
        for name, valid in (("lr_schedule", LR_SCHEDULES), ("precision", PRECISIONS),
                            ("best_metric", BEST_METRICS)):
            if getattr(t, name) not in valid:
                raise BevappsError(f"train.{name} must be one of {', '.join(valid)}, got {getattr(t, name)!r}")
        for name in ("warmup_steps", "threads"):
            if getattr(t, name) < 0:
                raise BevappsError(f"train.{name} must be >= 0, got {getattr(t, name)}")
        for name in ("time_limit_min", "weight_decay", "lr", "jaccard_weight"):
            if not (math.isfinite(getattr(t, name)) and getattr(t, name) >= 0):
                raise BevappsError(f"train.{name} must be a finite number >= 0, got {getattr(t, name)}")

    def to_dict(self) -> dict[str, dict[str, Any]]:
        out = {name: asdict(getattr(self, name)) for name in ("model", "data", "train")}
        out["model"]["kinds"] = list(self.model.kinds)
        return out

    def with_overrides(self, overrides: Mapping[str, Mapping[str, Any]]) -> "LayoutTrainConfig":
        """A copy with ``{section: {key: value}}`` replaced (None values are skipped)."""
        return _config_from_dict(_merge(self.to_dict(), overrides), None)


_SECTIONS = {"model": ModelSection, "data": DataSection, "train": TrainSection}


def _merge(base: dict[str, dict[str, Any]], overrides: Mapping[str, Mapping[str, Any]]) -> dict:
    out = {k: dict(v) for k, v in base.items()}
    for section, values in overrides.items():
        out.setdefault(section, {}).update({k: v for k, v in values.items() if v is not None})
    return out


def _coerce(section: str, key: str, value: Any, default: Any, path: str | PathLike | None) -> Any:
    where = f"[{section}] {key}"
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, tuple):
        if isinstance(value, str):
            value = value.replace(",", "+").split("+")
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        value = tuple(value) if ok else value
    else:  # pragma: no cover - every field has one of the types above
        ok = True
    if not ok:
        raise InputFormatError(f"{where} must be {type(default).__name__}, got {type(value).__name__} {value!r}",
                               path)
    return value


def _config_from_dict(d: Mapping[str, Any], path: str | PathLike | None) -> LayoutTrainConfig:
    unknown = sorted(set(d) - set(_SECTIONS))
    if unknown:
        raise InputFormatError(f"unknown section(s) {unknown}; valid: {sorted(_SECTIONS)}", path)
    sections = {}
    for name, cls in _SECTIONS.items():
        values = d.get(name, {})
        if not isinstance(values, Mapping):
            raise InputFormatError(f"[{name}] must be a table", path)
        defaults = cls()
        valid = {f.name for f in fields(cls)}
        bad = sorted(set(values) - valid)
        if bad:
            raise InputFormatError(f"unknown key(s) {bad} in [{name}]; valid: {sorted(valid)}", path)
        sections[name] = replace(defaults, **{k: _coerce(name, k, v, getattr(defaults, k), path)
                                              for k, v in values.items()})
    try:
        return LayoutTrainConfig(**sections)
    except BevappsError as exc:
        if path is None:
            raise
        raise InputFormatError(str(exc), path) from None


def load_train_config(
    path: str | PathLike | None = None, overrides: Mapping[str, Mapping[str, Any]] | None = None
) -> LayoutTrainConfig:
    """Read ``configs/layout.toml`` (unknown sections/keys are errors); apply ``overrides``."""
    d: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            d = tomllib.loads(read_text(p, "config file"))  # a regular UTF-8 file of sane size
        except tomllib.TOMLDecodeError as exc:
            raise InputFormatError(f"invalid TOML: {exc}", p) from None
    cfg = _config_from_dict(d, path)
    return cfg.with_overrides(overrides) if overrides else cfg


# -- reading layouts -------------------------------------------------------------------------------


def _find_file(folder: Path, stem: str, extensions: Sequence[str]) -> Path | None:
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
    one frame (1, N, N).
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as z:
                names = [n for n in (key, "occupancy") if n is not None and n in z.files]
                if not names and len(z.files) == 1:
                    names = z.files
                if not names:
                    raise InputFormatError(f"no layout array: expected key {key or 'occupancy'!r}, "
                                           f"found {z.files}", path)
                a = np.asarray(z[names[0]])
            if a.ndim == 3 and a.shape[0] == 1:  # one frame of a (T, N, N) sequence file
                a = a[0]
            if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.issubdtype(a.dtype, np.number) and a.dtype != bool:
                raise InputFormatError(f"layout array must be a square 2-D numeric grid, got {a.shape} {a.dtype}",
                                       path)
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
    ids = []
    for n, line in text_lines(read_text(path, "ID list"), path):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if any(c in s for c in "/\\") or s.startswith("."):
            raise InputFormatError(f"expected an image ID (file stem), got {s!r}", path, n)
        ids.append(s)
    return ids


def dataset_split_ids(data: DataSection, split: str) -> list[str]:
    """IDs of ``split`` ("train" | "val" | "all") of the dataset at ``data.root``."""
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


def _jitter(img: Image.Image, rng: np.random.Generator, t: TrainSection) -> Image.Image:
    """Brightness, contrast, saturation and hue in random order (torchvision ColorJitter's PIL path)."""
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
        self._cache: dict[int, np.ndarray] = {}
        self.root = Path(data.root)
        self.layout_size = model.layout_hw[0]
        if model.layout_hw[0] != model.layout_hw[1]:
            raise BevappsError("training needs square layouts (input height = width)")
        self.epoch = 0
        self.items: list[dict[str, Any]] = []
        image_dir = self.root / data.image_dir
        for id_ in ids:
            image = _find_file(image_dir, id_, IMAGE_EXTENSIONS)
            if image is None:
                raise InputFormatError(f"no image for ID {id_!r} ({'/'.join(IMAGE_EXTENSIONS)})",
                                       image_dir / f"{id_}.png")
            item: dict[str, Any] = {"id": id_, "image": image}
            for kind in model.kinds:
                folder = self.root / getattr(data, f"{kind}_dir")
                layout = _find_file(folder, id_, LAYOUT_EXTENSIONS)
                if layout is None:
                    raise InputFormatError(f"no {kind} layout for image {id_!r} (.png or .npz)",
                                           folder / f"{id_}.png")
                item[kind] = layout
            if with_visibility:
                item["visible"] = _find_file(self.root / data.visible_dir, id_, LAYOUT_EXTENSIONS)
            self.items.append(item)
        if not self.items:
            raise BevappsError(f"empty split in {self.root}")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def _rgb(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 image of item ``index`` at the model's input size (cached if asked)."""
        cached = self._cache.get(index)
        if cached is not None:
            return cached
        cfg = self.model_config
        rgb = (load_image(self.items[index]["image"], cfg.input_width_px, cfg.input_height_px)
               .transpose(1, 2, 0) * 255).round().astype(np.uint8)
        if self.cache_images:
            self._cache[index] = rgb
        return rgb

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
                    img = _jitter(img, rng, self.augment)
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
    """Real layouts for the discriminator: every PNG/NPZ of a folder, as (M, S, S) bool."""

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
        """n random layouts (randomly flipped) → (n, 2, S, S) float32 one-hot."""
        picked = self.layouts[rng.integers(0, len(self.layouts), size=n)].copy()
        flips = rng.random(n) < flip_probability
        picked[flips] = picked[flips][:, :, ::-1]
        return one_hot_layout(torch.from_numpy(picked.astype(np.int64)))


def one_hot_layout(target: Tensor) -> Tensor:
    """(B, S, S) int64 class map → (B, 2, S, S) float32 one-hot."""
    return F.one_hot(target, 2).permute(0, 3, 1, 2).float()


# -- losses ------------------------------------------------------------------------------------------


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


# -- training ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpochRecord:
    """One epoch: mean training losses and validation scores per kind.

    loss: mean weighted cross-entropy (summed over kinds); loss_adversarial: mean
    generator term (0 before the adversarial start); loss_discriminator: mean D loss;
    val: {kind: {"iou": clean per-frame mean, "iou_pooled": …, "iou_official": official
    rules, "precision": …, "precision_official": …}}; seconds: wall time.
    """

    epoch: int
    loss: float
    loss_adversarial: float
    loss_discriminator: float
    val: dict[str, dict[str, float | None]]
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise BevappsError(f"bad device {name!r}: {exc}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise BevappsError(f"device {name!r} requested but CUDA is not available")
    return device


@dataclass
class _Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_name: str) -> tuple[_Distributed, torch.device]:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; single-process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Distributed(), _resolve_device(device_name)
    import torch.distributed as dist

    dd = _Distributed(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    use_cuda = torch.cuda.is_available() and device_name in ("auto", "cuda")
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if use_cuda:
        torch.cuda.set_device(dd.local_rank)
        return dd, torch.device("cuda", dd.local_rank)
    return dd, torch.device("cpu")


class LayoutTrainer:
    """Trains a :class:`MonoLayout` on the dataset of a :class:`LayoutTrainConfig`.

    ``trainer.fit()`` runs the remaining epochs, validating after each and writing
    ``out_dir/last.pt`` (resumable) and ``out_dir/best.pt``; ``LayoutTrainer(cfg,
    resume="…/last.pt")`` continues a run. Under ``torchrun`` it uses
    DistributedDataParallel (one process per GPU, or gloo on CPU).
    """

    def __init__(
        self,
        config: LayoutTrainConfig,
        *,
        resume: str | PathLike | None = None,
        log: Callable[[str], None] = print,
    ) -> None:
        self.config = config
        t, d = config.train, config.data
        self.dist, self.device = _init_distributed(t.device)
        self.log = log if self.dist.main else (lambda _msg: None)
        self.model_config = config.model.to_model_config()
        self.kinds = self.model_config.kinds
        self.layout_size = self.model_config.layout_hw[0]
        self.weights = {"road": t.road_weight, "vehicle": t.vehicle_weight}
        self.out_dir = Path(t.out_dir)
        if not d.root:
            raise BevappsError("no dataset: set [data] root (or --data)")

        if t.threads:
            torch.set_num_threads(t.threads)
        torch.manual_seed(t.seed)
        self.model = MonoLayout(self.model_config)
        self.discriminators = nn.ModuleDict({k: PatchDiscriminator() for k in self.kinds})
        if t.pretrained_trunk:
            unused = self.model.encoder.load_trunk(load_weights_file(t.pretrained_trunk), t.pretrained_trunk)
            self.log(f"trunk initialised from {t.pretrained_trunk} ({len(unused)} unused keys)")
        if t.init_weights:
            self._init_from(Path(t.init_weights))
        # bf16 autocast with channels-last tensors: oneDNN's fast path on CPUs with AMX/AVX-512 bf16
        # (about 3x fp32 here) and tensor cores on GPUs. Parameters and optimiser state stay fp32.
        self.amp_dtype = torch.bfloat16 if t.precision == "bf16" else None
        memory_format = torch.channels_last if self.amp_dtype is not None else torch.contiguous_format
        self.model.to(self.device, memory_format=memory_format)
        self.discriminators.to(self.device, memory_format=memory_format)
        if t.weight_decay > 0:
            self.optimizer: torch.optim.Optimizer = torch.optim.AdamW(self.model.parameters(), lr=t.lr,
                                                                      weight_decay=t.weight_decay)
        else:
            self.optimizer = torch.optim.Adam(self.model.parameters(), lr=t.lr)
        self.optimizer_d = torch.optim.Adam(self.discriminators.parameters(), lr=t.lr_discriminator)

        self.train_set = LayoutDataset(d, dataset_split_ids(d, "train"), self.model_config, augment=t, seed=t.seed,
                                       cache_images=t.cache_images)
        if d.val_root:  # validation scenes from a dataset of their own (other seeds): all of its IDs
            val_data = replace(d, root=d.val_root)
            self.val_set = LayoutDataset(val_data, dataset_split_ids(val_data, "all"), self.model_config,
                                         cache_images=t.cache_images)
        else:
            self.val_set = LayoutDataset(d, dataset_split_ids(d, "val"), self.model_config,
                                         cache_images=t.cache_images)
        if len(self.train_set) < t.batch_size * self.dist.world_size:
            raise BevappsError(f"{len(self.train_set)} training pairs: fewer than one batch of "
                               f"{t.batch_size} per process; lower train.batch_size")
        self.steps_per_epoch = len(self.train_set) // (t.batch_size * self.dist.world_size)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_factor)
        self.skip_batches = 0  # batches of start_epoch already done (a run stopped by its time limit)
        self._deadline = math.inf
        self.banks: dict[str, RealLayoutBank | None] = {}
        for k in self.kinds:
            folder = getattr(d, f"real_{k}_dir")
            self.banks[k] = RealLayoutBank(folder, self.layout_size, key=k) if folder else None

        self.start_epoch = 0
        self.history: list[EpochRecord] = []
        self.best_score = -math.inf
        if resume is not None:
            self._resume(Path(resume))

        self._model_ddp: nn.Module = self.model
        self._disc_ddp: dict[str, nn.Module] = dict(self.discriminators.items())
        if self.dist.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self._model_ddp = DDP(self.model, device_ids=ids)
            self._disc_ddp = {k: DDP(v, device_ids=ids) for k, v in self.discriminators.items()}

    # -- initialisation / checkpoints ---------------------------------------------------------

    def _init_from(self, path: Path) -> None:
        src = MonoLayout.from_weights(path, self.kinds)
        if src.config.layout_hw != self.model_config.layout_hw:
            self.log(f"note: {path} was trained at {src.config.input_width_px}×{src.config.input_height_px} px")
        self.model.encoder.load_state_dict(src.encoder.state_dict())
        for k in self.kinds:
            self.model.decoders[k].load_state_dict(src.decoders[k].state_dict())
        disc = path / "discriminator.pth" if path.is_dir() else None
        if disc is not None and disc.is_file() and len(self.kinds) == 1:
            self.discriminators[self.kinds[0]].load_state_dict(load_official_discriminator(disc).state_dict())
        self.log(f"weights initialised from {path}")

    def _resume(self, path: Path) -> None:
        payload = load_weights_file(path)
        training = payload.get("training")
        if payload.get("format") != CHECKPOINT_FORMAT or not isinstance(training, Mapping):
            raise InputFormatError("not a resumable bevapps training checkpoint (no 'training' entry)", path)
        loaded = MonoLayout.from_checkpoint(payload, path)
        if loaded.config != self.model_config:
            raise InputFormatError(f"checkpoint model {loaded.config} differs from the config's "
                                   f"{self.model_config}", path)
        self.model.load_state_dict(loaded.state_dict())
        try:
            self.discriminators.load_state_dict(training["discriminators"])
            self.optimizer.load_state_dict(training["optimizer"])
            self.optimizer_d.load_state_dict(training["optimizer_discriminator"])
            self.start_epoch = int(training["epoch"])
            self.skip_batches = int(training.get("batches_done", 0))
            if "scheduler" in training:
                self.scheduler.load_state_dict(training["scheduler"])
            self.history = [EpochRecord(**r) for r in training["history"]]
            self.best_score = float(training["best_score"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise InputFormatError(f"incomplete training state: {type(exc).__name__}: {exc}", path) from None
        self.model.to(self.device)
        self.discriminators.to(self.device)
        where = f", batch {self.skip_batches}" if self.skip_batches else ""
        self.log(f"resumed from {path} at epoch {self.start_epoch}{where}")

    def _lr_factor(self, step: int) -> float:
        """Learning-rate factor of optimiser step ``step``: linear warm-up, then constant or cosine."""
        t = self.config.train
        if t.warmup_steps and step < t.warmup_steps:
            return (step + 1) / t.warmup_steps
        if t.lr_schedule == "constant":
            return 1.0
        total = max(1, t.epochs * self.steps_per_epoch - t.warmup_steps)
        progress = min(1.0, (step - t.warmup_steps) / total)
        return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * progress))

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def _save(self, name: str, epoch_done: int, batches_done: int = 0) -> Path:
        training = {
            "epoch": epoch_done,
            "batches_done": batches_done,
            "scheduler": self.scheduler.state_dict(),
            "discriminators": {k: v.detach().cpu() for k, v in self.discriminators.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "optimizer_discriminator": self.optimizer_d.state_dict(),
            "history": [r.to_dict() for r in self.history],
            "best_score": self.best_score,
            "train_config": self.config.to_dict(),
        }
        return self.model.save(self.out_dir / name, extra={"training": training})

    # -- one epoch ---------------------------------------------------------------------------------

    def _loader(self, dataset: LayoutDataset, epoch: int, train: bool, skip_batches: int = 0) -> DataLoader:
        """The epoch's batches; ``skip_batches`` leaves out the first ones (resuming inside an epoch)."""
        t = self.config.train
        sampler: Any = None
        if self.dist.enabled and train:
            from torch.utils.data.distributed import DistributedSampler

            sampler = DistributedSampler(dataset, self.dist.world_size, self.dist.rank, shuffle=True, seed=t.seed,
                                         drop_last=True)
            sampler.set_epoch(epoch)
            sampler = list(sampler)
        elif train:  # the order RandomSampler would draw with this generator
            generator = torch.Generator().manual_seed(t.seed * 100_003 + epoch)
            sampler = torch.randperm(len(dataset), generator=generator).tolist()
        if sampler is not None:
            sampler = sampler[skip_batches * t.batch_size:]
        return DataLoader(dataset, batch_size=t.batch_size, shuffle=False, sampler=sampler,
                          drop_last=train, num_workers=t.num_workers,
                          pin_memory=self.device.type == "cuda", collate_fn=_collate)

    def run_epoch(self, epoch: int, skip_batches: int = 0) -> tuple[float, float, float]:
        """One pass over the training set → (mean CE loss, mean adversarial term, mean D loss).

        Starts after ``skip_batches`` batches; stops early when the run's time limit passes,
        leaving the number of batches done in ``self.batches_done`` (the whole epoch otherwise).
        """
        t = self.config.train
        adversarial = epoch >= t.adversarial_start_epoch and t.adversarial_weight > 0
        self.model.train()
        self.discriminators.train()
        self.train_set.set_epoch(epoch)
        rng = np.random.default_rng([t.seed, epoch, 1])
        sums = np.zeros(3)
        n = 0
        for _ in range(skip_batches):  # keep the discriminator samples of a resumed epoch in step
            if adversarial:
                for k in self.kinds:
                    if self.banks[k] is not None:
                        self.banks[k].sample(t.batch_size, rng)
        batches = self._loader(self.train_set, epoch, train=True, skip_batches=skip_batches)
        bar = _progress(batches, f"epoch {epoch + 1}/{t.epochs}", t.progress and self.dist.main)
        self.batches_done = skip_batches
        start = time.perf_counter()
        memory_format = torch.channels_last if self.amp_dtype is not None else torch.contiguous_format
        for batch in bar:
            x = batch["image"].to(self.device, non_blocking=True).contiguous(memory_format=memory_format)
            targets = {k: batch[k].to(self.device, non_blocking=True) for k in self.kinds}
            with self._autocast():
                logits = {k: v.float() for k, v in self._model_ddp(x).items()}
            loss_ce = sum(layout_loss(logits[k], targets[k], self.weights[k]) for k in self.kinds)
            if t.jaccard_weight > 0:
                loss_ce = loss_ce + t.jaccard_weight * sum(soft_jaccard_loss(logits[k], targets[k]) for k in self.kinds)
            loss_g = loss_ce
            loss_adv = torch.zeros((), device=self.device)
            probs: dict[str, Tensor] = {}
            if adversarial:
                probs = {k: torch.softmax(logits[k], dim=1) for k in self.kinds}
                with _frozen(self.discriminators), self._autocast():
                    loss_adv = sum(generator_adversarial_loss(self.discriminators[k], probs[k]).float()
                                   for k in self.kinds)
                loss_g = loss_ce + t.adversarial_weight * loss_adv
            self.optimizer.zero_grad(set_to_none=True)
            loss_g.backward()
            self.optimizer.step()
            self.scheduler.step()
            loss_d = torch.zeros((), device=self.device)
            if adversarial:
                real = {k: (self.banks[k].sample(len(x), rng) if self.banks[k] is not None
                            else one_hot_layout(targets[k].cpu())) for k in self.kinds}
                with self._autocast():
                    loss_d = sum(discriminator_loss(self._disc_ddp[k], probs[k], real[k].to(self.device)).float()
                                 for k in self.kinds)
                self.optimizer_d.zero_grad(set_to_none=True)
                loss_d.backward()
                self.optimizer_d.step()
            sums += (loss_ce.item(), loss_adv.item(), loss_d.item())
            n += 1
            self.batches_done += 1
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(loss=f"{sums[0] / n:.4f}")
            elif self.dist.main and n % 50 == 0:
                rate = n * t.batch_size / (time.perf_counter() - start)
                self.log(f"  epoch {epoch + 1} batch {self.batches_done}/{self.steps_per_epoch}: loss "
                         f"{sums[0] / n:.4f}, lr {self.scheduler.get_last_lr()[0]:.2e}, {rate:.1f} images/s")
            if time.monotonic() > self._deadline:
                break
        means = sums / max(n, 1)
        return float(means[0]), float(means[1]), float(means[2])

    def validate(self) -> dict[str, dict[str, float | None]]:
        """Scores of the current model on the validation split: {kind: {...}} (see EpochRecord)."""
        with self._autocast():
            scores = evaluate_on_dataset(self.model, self.val_set, batch_size=self.config.train.batch_size,
                                         device=self.device, progress=False)
        return {k: _summary(v["clean"], v["official"]) for k, v in scores.items()}

    def fit(self) -> list[EpochRecord]:
        """Train the remaining epochs; returns the whole history."""
        t = self.config.train
        self.log(f"training {'+'.join(self.kinds)} MonoLayout at {self.model_config.input_width_px}×"
                 f"{self.model_config.input_height_px} px on {self.device} ({t.precision}): {len(self.train_set)} train / "
                 f"{len(self.val_set)} val pairs, epochs {self.start_epoch + 1}..{t.epochs}")
        if t.time_limit_min > 0:
            self._deadline = time.monotonic() + 60.0 * t.time_limit_min
        for epoch in range(self.start_epoch, t.epochs):
            if epoch > self.start_epoch and time.monotonic() > self._deadline:  # every run does one batch
                self.log(f"time limit of {t.time_limit_min:g} min reached before epoch {epoch + 1}; "
                         f"continue with --resume {self.out_dir / 'last.pt'}")
                break
            start = time.perf_counter()
            skip, self.skip_batches = self.skip_batches, 0
            loss, loss_adv, loss_d = self.run_epoch(epoch, skip)
            if self.batches_done < self.steps_per_epoch:  # stopped by the time limit inside the epoch
                if self.dist.main:
                    last = self._save("last.pt", epoch, self.batches_done)
                    self.log(f"time limit of {t.time_limit_min:g} min reached in epoch {epoch + 1} after batch "
                             f"{self.batches_done}/{self.steps_per_epoch}; continue with --resume {last}")
                break
            if self.dist.enabled:  # every rank records the mean over all ranks
                import torch.distributed as dist

                means = torch.tensor([loss, loss_adv, loss_d], dtype=torch.float64, device=self.device)
                dist.all_reduce(means)
                loss, loss_adv, loss_d = (float(v) / self.dist.world_size for v in means.tolist())
            val: dict[str, dict[str, float | None]] = {}
            if self.dist.main:
                val = self.validate()
            record = EpochRecord(epoch + 1, loss, loss_adv, loss_d, val, time.perf_counter() - start)
            self.history.append(record)
            if self.dist.main:
                ious = [v[t.best_metric] for v in val.values() if v[t.best_metric] is not None]
                score = sum(ious) / len(ious) if ious else math.nan
                improved = not math.isnan(score) and score > self.best_score
                if improved:
                    self.best_score = score
                last = self._save("last.pt", epoch + 1)
                if improved:
                    _link_atomic(last, self.out_dir / "best.pt")
                self.log(_format_record(record, t.epochs))
            if self.dist.enabled:
                import torch.distributed as dist

                dist.barrier()
        return self.history


def _link_atomic(src: Path, dst: Path) -> None:
    """Make ``dst`` a copy of ``src`` (a hard link where possible: no second write), atomically."""
    tmp = dst.with_name(dst.name + ".tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    tmp.replace(dst)


@contextlib.contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    """Temporarily stop gradients into a module's parameters (D during the generator step)."""
    flags = [p.requires_grad for p in module.parameters()]
    for p in module.parameters():
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(module.parameters(), flags):
            p.requires_grad_(f)


def _collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in items[0]:
        values = [it[key] for it in items]
        out[key] = torch.stack(values) if isinstance(values[0], Tensor) else values
    return out


def _progress(iterable: Any, desc: str, enabled: bool) -> Any:
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, leave=False, dynamic_ncols=True)


def _summary(clean: ClassScores, official: ClassScores) -> dict[str, float | None]:
    c, o = clean.to_dict(), official.to_dict()
    return {"iou": c["iou"], "iou_pooled": c["iou_pooled"], "precision": c["precision"],
            "iou_official": o["iou"], "precision_official": o["precision"], "iou_occluded": c["iou_occluded"]}


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def _format_record(r: EpochRecord, epochs: int) -> str:
    parts = [f"epoch {r.epoch}/{epochs}", f"loss {r.loss:.4f}"]
    if r.loss_discriminator:
        parts.append(f"adv {r.loss_adversarial:.4f} D {r.loss_discriminator:.4f}")
    for k, v in r.val.items():
        parts.append(f"val {k} mIoU {_fmt(v['iou'])} (pooled {_fmt(v['iou_pooled'])}, official "
                     f"{_fmt(v['iou_official'])}) prec {_fmt(v['precision'])}")
    parts.append(f"{r.seconds:.1f} s")
    return " | ".join(parts)


def train_layout(
    config: LayoutTrainConfig, *, resume: str | PathLike | None = None, log: Callable[[str], None] = print
) -> list[EpochRecord]:
    """Train as configured (see :class:`LayoutTrainer`); returns the epoch history."""
    return LayoutTrainer(config, resume=resume, log=log).fit()


# -- evaluation on a dataset -------------------------------------------------------------------------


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

    kinds: which of the model's kinds to score (default all). "official" applies the
    official evaluation's empty-frame rules (``empty_frames_score_one``). Cells count as
    occupied where the softmax's channel 1 > 0.5 (the official argmax). Visibility masks,
    where the dataset has them, give the occluded-region IoU.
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
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=_collate)
    try:
        for batch in _progress(loader, "eval", progress):
            logits = model(batch["image"].to(device=device, dtype=model.dtype))
            for k in kinds:
                pred = (torch.softmax(logits[k].float(), 1)[:, 1] > 0.5).cpu().numpy()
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


# -- synthetic data (smoke tests, demos) ---------------------------------------------------------------


def write_synthetic_dataset(
    root: str | PathLike, n: int, *, image_size_px: int = 128, seed: int = 0, n_val: int = 0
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
