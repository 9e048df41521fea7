"""The training job's configuration: ``[model]``, ``[data]``, ``[train]`` of ``configs/layout.toml``.

Options and their defaults (the official MonoLayout recipe's) are described in docs/layout.md.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from os import PathLike
from typing import Any

from bevcore.errors import BevappsError, InputFormatError
from bevcore.ranges import check_ranges
from bevcore.tomlconfig import coerce_value, load_toml, merge_tables
from layout.model_config import MODEL_RANGES, MonoLayoutConfig

__all__ = [
    "BEST_METRICS",
    "DataSection",
    "LR_SCHEDULES",
    "LayoutTrainConfig",
    "ModelSection",
    "PRECISIONS",
    "TrainSection",
    "load_train_config",
]


@dataclass(frozen=True)
class ModelSection:
    """[model]: kinds trained on one shared encoder, input size (multiples of 128), BEV extent.

    Args:
        kinds: layout kinds, from ``("road", "vehicle")``.
        input_height_px: input image height, px (a multiple of 128).
        input_width_px: input image width, px (a multiple of 128).
        range_m: side of the square the layouts cover, metres.
    """

    kinds: tuple[str, ...] = ("vehicle",)
    input_height_px: int = 512
    input_width_px: int = 512
    range_m: float = 40.0

    def to_model_config(self) -> MonoLayoutConfig:
        return MonoLayoutConfig(kinds=self.kinds, input_height_px=self.input_height_px,
                                input_width_px=self.input_width_px, range_m=self.range_m)


@dataclass(frozen=True)
class DataSection:
    """[data]: where the dataset is (the layout on disk: docs/layout.md, "Training data on disk").

    Args:
        root: the dataset folder ("" is refused by the trainer).
        image_dir: the camera images, relative to ``root``.
        road_dir: the road layouts, relative to ``root``.
        vehicle_dir: the vehicle layouts, relative to ``root``.
        visible_dir: the optional visibility masks, relative to ``root``.
        train_list: the training ID list, relative to ``root`` (used if it exists).
        val_list: the validation ID list, relative to ``root`` (used if it exists).
        val_fraction: in (0, 1): the share of the sorted IDs that is validation without the lists.
        real_road_dir: folder of real road layouts for the discriminator, as given (not under
            ``root``); "": the batch's own ground truth.
        real_vehicle_dir: the same for vehicle layouts.
        val_root: another dataset whose IDs are all validation ("": split ``root``).
        extra_train_roots: more datasets (same sub-folder names) whose IDs are all training, after
            those of ``root`` (e.g. ``bevapps synth`` runs of other seeds).
    """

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
    extra_train_roots: tuple[str, ...] = ()


@dataclass(frozen=True)
class TrainSection:
    """[train]: optimisation, augmentation, checkpoints. Defaults are the official recipe's.

    Args:
        epochs: epochs to train, ≥ 1.
        batch_size: images per step and process, ≥ 2 (batch norm on the 1×1 bottleneck).
        lr: learning rate of the network (Adam, or AdamW with ``weight_decay``).
        lr_discriminator: learning rate of the discriminators (Adam).
        road_weight: cross-entropy weight of the occupied class of road layouts.
        vehicle_weight: the same for vehicle layouts.
        adversarial_weight: weight of the generator's adversarial term (0: no discriminator training).
        jaccard_weight: weight of the soft-Jaccard term (0: none).
        adversarial_start_epoch: 0-based epoch from which the adversarial terms are used.
        flip_probability: chance in [0, 1] of a horizontal flip of image and layouts together.
        jitter_probability: chance in [0, 1] of a colour jitter.
        brightness: colour-jitter brightness amount (factor in [1 − a, 1 + a]).
        contrast: colour-jitter contrast amount.
        saturation: colour-jitter saturation amount.
        hue: colour-jitter hue shift, a fraction of the hue circle.
        seed: seeds the weights, the data order, augmentations and discriminator samples.
        num_workers: DataLoader worker processes.
        device: ``"auto"`` or a torch device name (see :func:`~layout.train.distributed.resolve_device`).
        out_dir: the folder of ``last.pt`` and ``best.pt``.
        pretrained_trunk: a torchvision ``resnet18`` state-dict file for the trunk ("": none).
        init_weights: an official folder or our checkpoint to start from ("": random).
        progress: show tqdm bars (rank 0).
        lr_schedule: ``"constant"`` or ``"cosine"`` (per step, to 1 % of ``lr`` over ``epochs``).
        warmup_steps: optimiser steps of linear warm-up, ≥ 0.
        weight_decay: > 0 uses AdamW with this decay.
        precision: ``"fp32"`` or ``"bf16"`` (autocast with channels-last tensors).
        time_limit_min: stop after this many minutes, even inside an epoch (0: none).
        cache_images: keep every resized image in memory after its first use.
        best_metric: what ``best.pt`` maximises (mean over kinds): ``"iou_pooled"`` or ``"iou"``.
        threads: CPU threads (0: torch's default).
    """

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
    """The whole training job: ``[model]``, ``[data]``, ``[train]`` of ``configs/layout.toml``.

    Args:
        model: the ``[model]`` section.
        data: the ``[data]`` section.
        train: the ``[train]`` section.

    Raises:
        BevappsError: naming the key, if a value is out of range (kinds or input size of the model,
            epochs, batch size < 2, probabilities, ``val_fraction``, schedule, precision, best metric,
            negative steps, threads, time limit, weight decay, learning rate or Jaccard weight).
    """

    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    train: TrainSection = field(default_factory=TrainSection)

    def __post_init__(self) -> None:
        check_ranges("ModelSection", self.model, MODEL_RANGES)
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
        check_ranges("TrainSection", self.train, {
            "epochs": (1, 100_000, "epochs"), "batch_size": (1, 4096, "images"), "lr": (0.0, 10.0, ""),
            "lr_discriminator": (0.0, 10.0, ""), "road_weight": (0.0, 1e4, "(a loss weight)"),
            "vehicle_weight": (0.0, 1e4, "(a loss weight)"), "adversarial_weight": (0.0, 1e4, "(a loss weight)"),
            "jaccard_weight": (0.0, 1e4, "(a loss weight)"), "adversarial_start_epoch": (0, 100_000, "epochs"),
            "brightness": (0.0, 1.0, ""), "contrast": (0.0, 1.0, ""), "saturation": (0.0, 1.0, ""),
            "hue": (0.0, 0.5, ""), "num_workers": (0, 256, "processes"), "warmup_steps": (0, 10_000_000, "steps"),
            "weight_decay": (0.0, 10.0, ""), "time_limit_min": (0.0, 525_600.0, "minutes (a year)"),
            "threads": (0, 1024, "threads")})

    def to_dict(self) -> dict[str, dict[str, Any]]:
        out = {name: asdict(getattr(self, name)) for name in ("model", "data", "train")}
        out["model"]["kinds"] = list(self.model.kinds)
        return out

    def with_overrides(self, overrides: Mapping[str, Mapping[str, Any]]) -> "LayoutTrainConfig":
        """A copy with ``{section: {key: value}}`` replaced (None values are skipped).

        Args:
            overrides: ``{"model" | "data" | "train": {key: value}}``, e.g. from command-line options;
                a tuple field may be given as one ``"road+vehicle"`` string.

        Returns:
            A new, validated :class:`LayoutTrainConfig`.

        Raises:
            InputFormatError: for an unknown section or key, or a value of the wrong type.
            BevappsError: if a value is out of range (see ``__post_init__``).
        """
        return _config_from_dict(merge_tables(self.to_dict(), overrides, skip_none=True), None)


_SECTIONS = {"model": ModelSection, "data": DataSection, "train": TrainSection}


def _coerce(section: str, key: str, value: Any, hint: Any, path: str | PathLike | None) -> Any:
    """One value of ``[section]``, checked by :func:`bevcore.tomlconfig.coerce_value`; a tuple of
    names may also be given as one string, ``"road+vehicle"`` or ``"road,vehicle"`` (the CLI's form)."""
    if isinstance(value, str) and typing.get_origin(hint) is tuple:
        value = value.replace(",", "+").split("+")
    return coerce_value(value, hint, f"[{section}] {key}", path)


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
        hints = typing.get_type_hints(cls)
        valid = {f.name for f in fields(cls)}
        bad = sorted(set(values) - valid)
        if bad:
            raise InputFormatError(f"unknown key(s) {bad} in [{name}]; valid: {sorted(valid)}", path)
        sections[name] = replace(defaults, **{k: _coerce(name, k, v, hints[k], path)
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
    """Read ``configs/layout.toml`` (unknown sections/keys are errors); apply ``overrides``.

    Args:
        path: the TOML file (None: the defaults alone).
        overrides: ``{section: {key: value}}`` applied after the file (see :meth:`LayoutTrainConfig.with_overrides`).

    Returns:
        The validated :class:`LayoutTrainConfig`.

    Raises:
        InputFormatError: naming the file if it is missing, unreadable or not TOML, or has an unknown
            section or key, a value of the wrong type or out of range.
        BevappsError: for an out-of-range value when ``path`` is None or it comes from ``overrides``.
    """
    d = load_toml(path, "config file") if path is not None else {}
    cfg = _config_from_dict(d, path)
    return cfg.with_overrides(overrides) if overrides else cfg
