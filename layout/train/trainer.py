"""The trainer: MonoLayout with its discriminators, the official recipe with its bugs fixed.

What the recipe is, and which official bugs are fixed, is described in docs/layout.md
("Training"); :class:`LayoutTrainer` is the loop, :func:`train_layout` the one-call form.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, replace
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from bevcore.checkpoints import load_weights_file
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import atomic_link
from layout.metrics import ClassScores
from layout.network.blocks import PatchDiscriminator
from layout.network.monolayout import CHECKPOINT_FORMAT, MonoLayout
from layout.network.official import load_official_discriminator
from layout.train.config import LayoutTrainConfig
from layout.train.data import LayoutDataset, RealLayoutBank, collate_items, dataset_split_ids, one_hot_layout
from layout.train.distributed import init_distributed
from layout.train.evaluate import evaluate_on_dataset, progress_bar
from layout.train.losses import discriminator_loss, generator_adversarial_loss, layout_loss, soft_jaccard_loss

__all__ = ["EpochRecord", "LayoutTrainer", "train_layout"]


@dataclass(frozen=True)
class EpochRecord:
    """One epoch: mean training losses and validation scores per kind.

    Args:
        epoch: the 1-based epoch number.
        loss: mean weighted cross-entropy (summed over kinds; plus the weighted soft Jaccard
            where ``jaccard_weight`` > 0).
        loss_adversarial: mean generator term (0 before the adversarial start).
        loss_discriminator: mean D loss.
        val: {kind: {"iou": clean per-frame mean, "iou_pooled": …, "iou_official": official
            rules, "precision": …, "precision_official": …}}.
        seconds: wall time, seconds.
    """

    epoch: int
    loss: float
    loss_adversarial: float
    loss_discriminator: float
    val: dict[str, dict[str, float | None]]
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class LayoutTrainer:
    """Trains a :class:`MonoLayout` on the dataset of a :class:`LayoutTrainConfig`.

    ``trainer.fit()`` runs the remaining epochs, validating after each and writing
    ``out_dir/last.pt`` (resumable) and ``out_dir/best.pt``; ``LayoutTrainer(cfg,
    resume="…/last.pt")`` continues a run. Under ``torchrun`` it uses
    DistributedDataParallel (one process per GPU, or gloo on CPU).

    Args:
        config: the training job.
        resume: a ``last.pt`` to continue from (None: start afresh).
        log: where progress lines go (only rank 0's are written).

    Raises:
        BevappsError: if ``[data] root`` is empty, the training split is smaller than one batch per
            process, or the device is not available.
        InputFormatError: for missing or unreadable data, weights or checkpoint files, or a ``resume``
            checkpoint that is not resumable or does not match ``config``.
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
        self.dist, self.device = init_distributed(t.device)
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
        for extra_root in d.extra_train_roots:  # more training scenes (other seeds): all of their IDs
            extra = replace(d, root=extra_root)
            self.train_set.add_items(LayoutDataset(extra, dataset_split_ids(extra, "all"), self.model_config))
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
        epochs = self.config.train.epochs
        if not 0 <= self.start_epoch < epochs or not 0 <= self.skip_batches:
            # a finished run, or a damaged counter: nothing would be trained and nothing written
            what = "the run is finished" if self.start_epoch == epochs and self.skip_batches == 0 else \
                "not a state of this run"
            raise InputFormatError(f"the checkpoint is at epoch {self.start_epoch} (batch {self.skip_batches}) of "
                                   f"[train] epochs = {epochs}: {what}; to train on, raise [train] epochs", path)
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
                          pin_memory=self.device.type == "cuda", collate_fn=collate_items)

    def run_epoch(self, epoch: int, skip_batches: int = 0) -> tuple[float, float, float]:
        """One pass over the training set → (mean CE loss, mean adversarial term, mean D loss).

        Starts after ``skip_batches`` batches; stops early when the run's time limit passes,
        leaving the number of batches done in ``self.batches_done`` (the whole epoch otherwise).

        Args:
            epoch: the 0-based epoch (seeds augmentation and discriminator samples; adversarial from
                ``train.adversarial_start_epoch`` on).
            skip_batches: batches of this epoch already done (a resumed run).

        Returns:
            Means over this call's batches; the first includes ``jaccard_weight`` × soft Jaccard, if set.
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
        bar = progress_bar(batches, f"epoch {epoch + 1}/{t.epochs}", t.progress and self.dist.main)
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
                    atomic_link(last, self.out_dir / "best.pt")
                self.log(_format_record(record, t.epochs))
            if self.dist.enabled:
                import torch.distributed as dist

                dist.barrier()
        return self.history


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
    """Train as configured (see :class:`LayoutTrainer`); returns the epoch history.

    Args:
        config: the training job.
        resume: a ``last.pt`` of an earlier run to continue (None: start afresh).
        log: where progress lines go (only rank 0's are written).

    Returns:
        One :class:`EpochRecord` per completed epoch, those of a resumed run's history included.

    Raises:
        BevappsError: if ``[data] root`` is empty, the training split is smaller than one batch per
            process, or the device is not available.
        InputFormatError: for missing or unreadable data, weights or checkpoint files, or a ``resume``
            checkpoint that is not resumable or does not match ``config``.
    """
    return LayoutTrainer(config, resume=resume, log=log).fit()
