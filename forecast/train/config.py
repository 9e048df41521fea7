"""The ``[train]`` configuration of the forecaster's trainer (:mod:`forecast.train.heatmap`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges

__all__ = ["ForecastTrainConfig", "teacher_forcing_probability"]


@dataclass(frozen=True)
class ForecastTrainConfig:
    """The ``[train]`` section of ``configs/forecast.toml``.

    train_sequences / val_sequences: the split, by sequence. train_stride_frames: window
    stride for training (overrides ``[windows] stride_frames``, which validation and
    evaluation keep). time_limit_min: stop (validate, save) once this much wall time has
    passed (0 = no limit). threads: ``torch.set_num_threads``. max_train_windows: use a
    seeded random subset (0 = all). position_loss_weight: weight of the mean distance,
    metres, between the soft-argmax of each predicted future heatmap and the true centre
    (added to the heatmap KL; 0 = KL only). heatmap_loss_weight: weight of the roll-out's
    heatmap KL (the history steps' KL has ``history_loss_weight``).
    synth_train_root / synth_val_root: ``bevapps synth`` roots whose every sequence is added
    to the training / validation windows ("" = none; training windows at
    ``synth_train_stride_frames``, validation at ``[windows] stride_frames``). real_repeat:
    the real training windows are served this many times per epoch (mixing weight).
    val_every_iterations: also validate (and keep the best) every this many iterations
    (0 = after each epoch only). init_checkpoint: start from these weights (fine-tuning;
    fresh optimizer) instead of the initialisation. Selection: the checkpoint with the
    lowest mean, over the validation sets, of the model's ADE at the last horizon divided by
    the ``cv-least-squares`` baseline's on the same windows.
    """

    train_sequences: tuple[str, ...] = ("0000", "0001", "0002", "0003", "0004", "0005", "0006", "0007")
    val_sequences: tuple[str, ...] = ("0008", "0009", "0010")
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 0.0
    grad_clip_norm: float = 1.0
    seed: int = 0
    train_stride_frames: int = 2
    max_train_windows: int = 0
    teacher_forcing_start: float = 1.0
    teacher_forcing_end: float = 0.0
    teacher_forcing_decay_epochs: float = 1.0
    history_loss_weight: float = 0.5
    position_loss_weight: float = 1.0
    heatmap_loss_weight: float = 1.0
    detach_feedback: bool = True
    mirror_probability: float = 0.5
    time_limit_min: float = 65.0
    threads: int = 2
    val_batch_size: int = 16
    progress: bool = True
    synth_train_root: str = ""
    synth_val_root: str = ""
    synth_train_stride_frames: int = 2
    real_repeat: int = 1
    val_every_iterations: int = 0
    init_checkpoint: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "train_sequences", tuple(self.train_sequences))
        object.__setattr__(self, "val_sequences", tuple(self.val_sequences))
        for name in ("epochs", "batch_size", "train_stride_frames", "threads", "val_batch_size",
                     "synth_train_stride_frames", "real_repeat"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise BevappsError(f"train.{name} must be a positive integer, got {v!r}")
        for name in ("lr", "grad_clip_norm"):
            if not getattr(self, name) > 0:
                raise BevappsError(f"train.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("teacher_forcing_start", "teacher_forcing_end", "mirror_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise BevappsError(f"train.{name} must lie in [0, 1], got {getattr(self, name)!r}")
        for name in ("weight_decay", "teacher_forcing_decay_epochs", "history_loss_weight", "position_loss_weight",
                     "heatmap_loss_weight", "time_limit_min"):
            if getattr(self, name) < 0:
                raise BevappsError(f"train.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.val_every_iterations < 0:
            raise BevappsError(f"train.val_every_iterations must be >= 0, got {self.val_every_iterations}")
        if self.max_train_windows < 0:
            raise BevappsError(f"train.max_train_windows must be >= 0, got {self.max_train_windows}")
        check_ranges("ForecastTrainConfig", self, {
            "epochs": (1, 100_000, "epochs"), "batch_size": (1, 4096, "windows"), "lr": (1e-9, 10.0, ""),
            "weight_decay": (0.0, 10.0, ""), "grad_clip_norm": (1e-6, 1e6, ""), "train_stride_frames": (1, 1000, "frames"),
            "synth_train_stride_frames": (1, 1000, "frames"), "teacher_forcing_decay_epochs": (0.0, 100_000.0, "epochs"),
            "time_limit_min": (0.0, 525_600.0, "minutes (a year)"), "threads": (1, 1024, "threads"),
            "val_batch_size": (1, 4096, "windows"), "real_repeat": (1, 1000, "draws"),
            "val_every_iterations": (0, 10_000_000, "iterations"), "max_train_windows": (0, 100_000_000, "windows"),
            **{k: (0.0, 1000.0, "(a loss weight)") for k in ("history_loss_weight", "position_loss_weight",
                                                              "heatmap_loss_weight")}})
        overlap = sorted(set(self.train_sequences) & set(self.val_sequences))
        if overlap:
            raise BevappsError(f"train.train_sequences and train.val_sequences share {', '.join(overlap)}: "
                               "the validation split is by sequence")
        if not self.train_sequences:
            raise BevappsError("train.train_sequences must name at least one sequence")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def teacher_forcing_probability(config: ForecastTrainConfig, epoch_progress: float) -> float:
    """The teacher-forcing probability ``p`` after ``epoch_progress`` epochs.

    Linear from ``teacher_forcing_start`` to ``teacher_forcing_end`` over
    ``teacher_forcing_decay_epochs``, then ``teacher_forcing_end`` (at once when the decay is
    0 epochs or fewer).

    Args:
        config: the training config.
        epoch_progress: epochs done, fractional.

    Returns:
        ``p`` in [0, 1] (the config's range).
    """
    if config.teacher_forcing_decay_epochs <= 0:
        return config.teacher_forcing_end
    a = min(1.0, max(0.0, epoch_progress / config.teacher_forcing_decay_epochs))
    return config.teacher_forcing_start + a * (config.teacher_forcing_end - config.teacher_forcing_start)
