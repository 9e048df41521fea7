"""Training and dataset evaluation of MonoLayout on (image, road BEV, vehicle BEV) pairs.

The data format, the recipe and the options are described in docs/layout.md. The package is
split by job: :mod:`~layout.train.config` (the TOML schema), :mod:`~layout.train.data`
(layout files, splits, augmentation, datasets), :mod:`~layout.train.losses`,
:mod:`~layout.train.distributed` (devices, DDP), :mod:`~layout.train.trainer` and
:mod:`~layout.train.evaluate`.
"""

from layout.train.config import (
    DataSection,
    LayoutTrainConfig,
    ModelSection,
    TrainSection,
    load_train_config,
)
from layout.train.data import (
    IMAGE_EXTENSIONS,
    LAYOUT_EXTENSIONS,
    LayoutDataset,
    RealLayoutBank,
    dataset_split_ids,
    find_file,
    one_hot_layout,
    read_layout_file,
)
from layout.train.evaluate import evaluate_on_dataset
from layout.train.losses import discriminator_loss, generator_adversarial_loss, layout_loss, soft_jaccard_loss
from layout.train.trainer import EpochRecord, LayoutTrainer, train_layout

__all__ = [
    "IMAGE_EXTENSIONS",
    "LAYOUT_EXTENSIONS",
    "DataSection",
    "EpochRecord",
    "LayoutDataset",
    "LayoutTrainConfig",
    "LayoutTrainer",
    "ModelSection",
    "RealLayoutBank",
    "TrainSection",
    "dataset_split_ids",
    "discriminator_loss",
    "evaluate_on_dataset",
    "find_file",
    "generator_adversarial_loss",
    "layout_loss",
    "load_train_config",
    "one_hot_layout",
    "read_layout_file",
    "soft_jaccard_loss",
    "train_layout",
]
