"""Training of the ConvLSTM-ENet forecaster on adapter windows (``bevapps train-forecast``).

Inputs are :class:`forecast.inputs.dataset.ForecastWindows`, one per split, split by sequence. The
loss (spatial-softmax KL plus a soft-argmax position term), scheduled teacher forcing, the
optimiser, mirroring, checkpoint selection and resuming are described in
docs/forecasting.md ("Training"). Its config: :mod:`forecast.train.config`; its losses:
:mod:`forecast.network.losses`; its evaluation: :mod:`forecast.evaluation.evaluate`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from forecast.evaluation.evaluate import (
    WindowPredictions,
    evaluate_methods,
    format_validation,
    predict_windows,
    progress_bar,
    validation_scores,
    window_loader,
)
from bevcore.checkpoints import load_weights_file
from bevcore.errors import BevappsError, InputFormatError
from forecast.inputs.adapter import AdapterConfig
from forecast.network.losses import check_batch_grid, future_targets, heatmap_kl_loss, in_grid, soft_position_loss
from forecast.network.checkpoint import CHECKPOINT_FORMAT
from forecast.network.config import ForecastModelConfig
from forecast.network.model import ConvLSTMENet
from forecast.network.rollout import RolloutState
from forecast.train.config import ForecastTrainConfig, teacher_forcing_probability
from forecast.network.steps import frame_motion, is_moving_frame, observe, offsets_of_frames, target_heatmaps
from forecast.network.rollout import continue_rollout, output_offsets

__all__ = [
    "EpochRecord",
    "ForecastTrainConfig",
    "ForecastTrainer",
    "WindowPredictions",
    "evaluate_methods",
    "heatmap_kl_loss",
    "last_path",
    "mirror_batch",
    "predict_windows",
    "teacher_forcing_probability",
    "train_forecaster",
]


def mirror_batch(batch: Mapping[str, Any], flip: Tensor) -> dict[str, Any]:
    """Lateral mirror (x → −x) of the windows where ``flip`` is True.

    Columns of every map (``inputs``, ``future_heatmaps``, ``future_context``) reversed, x of
    every centre (``history_xz_m``, ``future_xz_m``) negated.

    Args:
        batch: a batch of :func:`forecast.inputs.dataset.collate_samples`.
        flip: (B,) bool which windows to mirror.

    Returns:
        A new dict (the input is untouched; the same dict's entries when nothing flips).
    """
    out = dict(batch)
    if not bool(flip.any()):
        return out
    for key in ("inputs", "future_heatmaps", "future_context"):
        if key in batch:
            a = batch[key]
            f = flip.view(-1, *([1] * (a.ndim - 1)))
            out[key] = torch.where(f, a.flip(-1), a)
    for key in ("history_xz_m", "future_xz_m"):
        a = batch[key]
        sign = torch.where(flip, -1.0, 1.0).to(a.dtype).view(-1, 1)
        b = a.clone()
        b[..., 0] = a[..., 0] * sign
        out[key] = b
    return out


@dataclass
class EpochRecord:
    epoch: int
    train_loss: float
    val_loss: float
    val_ade_m: float
    val_fde_m: float
    teacher_forcing: float
    iterations: int
    seconds: float
    best: bool = False
    score: float = float("nan")
    val: dict[str, list[float]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def last_path(out: str | PathLike) -> Path:
    """Where the resumable state of a run writing ``out`` lives: ``NAME.last.pt`` beside it.

    Args:
        out: the run's best-checkpoint path.

    Returns:
        ``out`` with the stem ``NAME.last`` (suffix kept, ``.pt`` when it has none).
    """
    out = Path(out)
    return out.with_name(out.stem + ".last" + (out.suffix or ".pt"))


class ForecastTrainer:
    """Trains a :class:`ConvLSTMENet` on ``train_set``, validating on ``val_set`` after each
    epoch; ``fit()`` returns the epoch records. ``resume``: a ``.last.pt`` file."""

    def __init__(
        self,
        model_config: ForecastModelConfig,
        config: ForecastTrainConfig,
        adapter: AdapterConfig,
        train_set: Dataset,
        val_set: Dataset | Mapping[str, Dataset],
        out: str | PathLike,
        *,
        resume: str | PathLike | None = None,
        extra: Mapping[str, Any] | None = None,
        log: Callable[[str], None] = print,
    ) -> None:
        self.config, self.adapter, self.model_config = config, adapter, model_config
        val_sets = dict(val_set) if isinstance(val_set, Mapping) else {"val": val_set}
        self.out = Path(out)
        self.extra = dict(extra or {})
        self.log = log
        if len(train_set) < 1:
            raise BevappsError("no training windows (check the sequences and the [windows] rule)")
        if not val_sets or any(len(v) < 1 for v in val_sets.values()):
            raise BevappsError("no validation windows (check train.val_sequences)")
        torch.set_num_threads(config.threads)
        torch.set_flush_denormal(True)  # subnormal activations slow CPU kernels down many times
        torch.manual_seed(config.seed)
        self.gen = torch.Generator().manual_seed(config.seed + 1)
        self.model = ConvLSTMENet(model_config)
        if config.init_checkpoint and resume is None:
            init = ConvLSTMENet.load(config.init_checkpoint)
            if init.config != model_config:
                raise InputFormatError("train.init_checkpoint has another model config than [model]",
                                       config.init_checkpoint)
            self.model.load_state_dict(init.state_dict())
            log(f"initialised from {config.init_checkpoint}")
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.train_set, self.val_sets = train_set, val_sets
        self.start_epoch = 0
        self.iteration = 0
        self.history: list[EpochRecord] = []
        self.best = math.inf
        self.elapsed_s = 0.0
        if resume is not None:
            self._resume(Path(resume))

    # -- checkpoints ------------------------------------------------------------------------------------------

    def _payload_extra(self) -> dict[str, Any]:
        return {**self.extra, "adapter": asdict(self.adapter), "train_config": self.config.to_dict(),
                "history": [r.to_dict() for r in self.history]}

    def _save_last(self, epoch_done: int) -> Path:
        training = {
            "epoch": epoch_done,
            "iteration": self.iteration,
            "optimizer": self.optimizer.state_dict(),
            "best": self.best,
            "elapsed_s": self.elapsed_s,
            "torch_rng": torch.get_rng_state(),
            "gen_rng": self.gen.get_state(),
        }
        return self.model.save(last_path(self.out), extra={**self._payload_extra(), "training": training})

    def _resume(self, path: Path) -> None:
        payload = load_weights_file(path)
        training = payload.get("training")
        if payload.get("format") != CHECKPOINT_FORMAT or not isinstance(training, Mapping):
            raise InputFormatError("not a resumable forecaster training state (no 'training' entry); "
                                   f"pass the {last_path(self.out).name} file", path)
        loaded = ConvLSTMENet.from_checkpoint(payload, path)
        if loaded.config != self.model_config:
            diff = [f.name for f in dataclasses.fields(ForecastModelConfig)
                    if getattr(loaded.config, f.name) != getattr(self.model_config, f.name)]
            raise InputFormatError(f"checkpoint model differs from the config's in {', '.join(diff)}", path)
        self.model.load_state_dict(loaded.state_dict())
        try:
            self.optimizer.load_state_dict(training["optimizer"])
            self.start_epoch = int(training["epoch"])
            self.iteration = int(training["iteration"])
            self.best = float(training["best"])
            self.elapsed_s = float(training["elapsed_s"])
            self.history = [EpochRecord(**r) for r in payload.get("history", [])]
            torch.set_rng_state(training["torch_rng"])
            self.gen.set_state(training["gen_rng"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise InputFormatError(f"incomplete training state: {type(exc).__name__}: {exc}", path) from None
        self.log(f"resumed from {path} after epoch {self.start_epoch} ({self.iteration} iterations)")

    # -- one iteration ----------------------------------------------------------------------------------------

    def train_step(self, batch: Mapping[str, Any], p_teacher: float) -> float:
        """One optimiser step on one batch; returns its loss.

        The batch is mirrored at random (``mirror_probability``), the observed frames are run
        teacher-forced, the future rolled out with scheduled teacher forcing; the loss is the
        weighted heatmap KL, plus the soft-argmax position loss and the observed frames' KL when
        their weights are positive; gradients are clipped to ``grad_clip_norm``.

        Args:
            batch: a batch of :func:`forecast.inputs.dataset.collate_samples` (inputs (B, H, 5, N, N),
                future heatmaps (B, F, N, N), centres metres).
            p_teacher: probability that a step's target channel is the true heatmap, in [0, 1].

        Returns:
            The batch's total loss (a float).

        Raises:
            BevappsError: windows on another grid than the model's.
        """
        c, model = self.config, self.model
        check_batch_grid(model, batch)
        b = batch["inputs"].shape[0]
        flip = torch.rand(b, generator=self.gen) < c.mirror_probability
        batch = mirror_batch(batch, flip)
        inputs, fut = batch["inputs"], batch["future_heatmaps"]
        steps = fut.shape[1]
        logits_h, lstm = observe(model, inputs, history_xz_m=batch["history_xz_m"])
        anchor, velocity = frame_motion(model, inputs, batch["history_xz_m"]) if is_moving_frame(model) else (None, None)
        state = RolloutState(lstm, logits_h[:, -1], inputs[:, -1], True, anchor, velocity, 1)
        offsets = output_offsets(model, state, steps)
        fut, valid_f = future_targets(model, self.adapter, batch, offsets)
        mask = torch.rand(b, max(steps - 1, 0), generator=self.gen) < p_teacher
        logits_f, _ = continue_rollout(model, state, steps, adapter=self.adapter,
                                             future_context=batch.get("future_context"), teacher_heatmaps=fut,
                                             teacher_mask=mask, detach_feedback=c.detach_feedback)
        loss = c.heatmap_loss_weight * heatmap_kl_loss(logits_f, fut, valid_f)
        if c.position_loss_weight > 0:
            loss = loss + c.position_loss_weight * soft_position_loss(
                model, logits_f, offsets, batch["future_xz_m"], valid_f)
        if c.history_loss_weight > 0 and inputs.shape[1] > 1:
            hist_xz = batch["history_xz_m"][:, 1:]
            if is_moving_frame(model):  # step j predicts observed frame j + 1, index j + 2 − T
                t_all = inputs.shape[1]
                offs_h = offsets_of_frames(model, anchor, velocity, list(range(2 - t_all, 1)))
                target_h, valid_h = target_heatmaps(model, hist_xz.to(offs_h.dtype), offs_h, self.adapter.sigma_m)
            else:
                target_h, valid_h = inputs[:, 1:, 0], in_grid(model, hist_xz)
            loss = loss + c.history_loss_weight * heatmap_kl_loss(logits_h[:, :-1], target_h, valid_h)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), c.grad_clip_norm)
        self.optimizer.step()
        return float(loss.detach())

    def _subset(self, epoch: int) -> Sequence[int]:
        n = len(self.train_set)
        order = np.random.default_rng(self.config.seed * 1000 + epoch).permutation(n)
        if self.config.max_train_windows:
            order = order[: self.config.max_train_windows]
        return order.tolist()

    def _validate(self, epoch: int, train_loss: float, p: float, count: int, seconds: float) -> EpochRecord:
        c = self.config
        score, per, loss = validation_scores(self.model, self.val_sets, self.adapter, c.val_batch_size,
                                             self.model_config.frame_rate_hz, c.progress)
        first = next(iter(per.values()))
        rec = EpochRecord(epoch, train_loss, loss, first[0], first[1], p, count, seconds, score=score, val=per)
        if math.isfinite(score) and score < self.best:
            self.best, rec.best = score, True
        self.history.append(rec)
        if rec.best:
            self.model.save(self.out, extra=self._payload_extra())
        self.model.train()
        return rec

    def fit(self) -> list[EpochRecord]:
        c = self.config
        t0 = time.monotonic() - self.elapsed_s
        limit_s = c.time_limit_min * 60 if c.time_limit_min > 0 else math.inf
        per_epoch = math.ceil(len(self._subset(0)) / c.batch_size)
        n_val = ", ".join(f"{k} {len(v)}" for k, v in self.val_sets.items())
        self.log(f"training {sum(p.numel() for p in self.model.parameters())} parameters on "
                 f"{len(self.train_set)} windows ({per_epoch} iterations/epoch), validating on "
                 f"{n_val}; {c.epochs} epochs, time limit "
                 f"{'none' if limit_s == math.inf else f'{c.time_limit_min:g} min'}")
        if self.start_epoch == 0 and not self.history:  # where training starts from (the "cv" prior)
            score, per, loss = validation_scores(self.model, self.val_sets, self.adapter, c.val_batch_size,
                                                 self.model_config.frame_rate_hz)
            self.log(f"before training: val loss {loss:.4f}, score {score:.4f}; {format_validation(per)}")
            if math.isfinite(score):  # the starting point is a candidate too: a run that never beats it keeps it
                self.best = score
                self.model.save(self.out, extra=self._payload_extra())
        stop = False
        for epoch in range(self.start_epoch, c.epochs):
            if stop:
                break
            self.model.train()
            t_epoch = time.monotonic()
            subset = torch.utils.data.Subset(self.train_set, self._subset(epoch))
            loader = window_loader(subset, c.batch_size, False)
            total, count, p = 0.0, 0, 0.0
            bar = progress_bar(loader, f"epoch {epoch + 1}/{c.epochs}", c.progress)
            for batch in bar:
                p = teacher_forcing_probability(c, self.iteration / per_epoch)
                loss = self.train_step(batch, p)
                self.iteration += 1
                total, count = total + loss, count + 1
                if c.progress:
                    bar.set_postfix(loss=f"{total / count:.3f}", tf=f"{p:.2f}")
                if time.monotonic() - t0 > limit_s:
                    self.log(f"time limit of {c.time_limit_min:g} min reached in epoch {epoch + 1} "
                             f"after {count} of {per_epoch} iterations")
                    stop = True
                    break
                if c.val_every_iterations and self.iteration % c.val_every_iterations == 0 and count < per_epoch:
                    rec = self._validate(epoch + 1, total / count, p, count, time.monotonic() - t_epoch)
                    self.elapsed_s = time.monotonic() - t0
                    self._save_last(epoch)  # a resume re-runs this epoch from its start
                    self.log(f"epoch {epoch + 1} iteration {self.iteration}: train loss {rec.train_loss:.4f} "
                             f"(teacher forcing {p:.2f}), val score {rec.score:.4f}; {format_validation(rec.val)}"
                             f"{' (best, saved)' if rec.best else ''}")
            rec = self._validate(epoch + 1, total / max(count, 1), p, count, time.monotonic() - t_epoch)
            self.elapsed_s = time.monotonic() - t0
            self._save_last(epoch + 1)
            self.log(f"epoch {rec.epoch}: train loss {rec.train_loss:.4f} (teacher forcing {p:.2f}), val loss "
                     f"{rec.val_loss:.4f}, val score {rec.score:.4f}; {format_validation(rec.val)}; {rec.iterations} it in "
                     f"{rec.seconds:.0f} s{' (best, saved)' if rec.best else ''}")
        return self.history


def train_forecaster(
    model_config: ForecastModelConfig,
    config: ForecastTrainConfig,
    adapter: AdapterConfig,
    train_set: Dataset,
    val_set: Dataset | Mapping[str, Dataset],
    out: str | PathLike,
    *,
    resume: str | PathLike | None = None,
    extra: Mapping[str, Any] | None = None,
    log: Callable[[str], None] = print,
) -> list[EpochRecord]:
    """Train and keep the best checkpoint at ``out`` (see :class:`ForecastTrainer`).

    Args:
        model_config: the model's ``[model]`` config.
        config: the ``[train]`` settings (epochs, learning rate, seeds, loss weights, time limit).
        adapter: the adapter settings the windows were rendered with.
        train_set: the training windows.
        val_set: one validation dataset, or several by name (the selection score is their mean
            ratio to the strongest baseline, :func:`forecast.evaluation.evaluate.validation_scores`).
        out: the best checkpoint's path (the resumable state goes to :func:`last_path`).
        resume: a ``.last.pt`` file to continue from.
        extra: more entries stored in every checkpoint.
        log: where progress lines go.

    Returns:
        The :class:`EpochRecord` of each validation.

    Raises:
        BevappsError: no training or no validation windows.
        InputFormatError: an ``init_checkpoint`` or ``resume`` file that is unreadable, of
            another model config, or not a resumable training state.
    """
    return ForecastTrainer(model_config, config, adapter, train_set, val_set, out, resume=resume, extra=extra,
                           log=log).fit()
