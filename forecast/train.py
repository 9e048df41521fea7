"""Training and evaluation of the ConvLSTM-ENet forecaster on adapter windows.

Inputs are :class:`forecast.dataset.ForecastWindows` (one per split, split **by
sequence**); the command layer (``bevapps train-forecast``) builds them from KITTI.

**Loss.** Every step's scores are a distribution over the grid (spatial softmax), and the
target is the adapter's Gaussian heatmap of the true centre, normalised to sum to 1; the
loss is the KL divergence between the two (cross-entropy minus the target's entropy, so a
perfect prediction scores 0), averaged over the predicted frames whose true centre lies
on the grid. Why not INFER's per-cell MSE: with one small Gaussian in 16 384 cells the MSE
is dominated by background cells, its trivial minimum (all zeros) is close to optimal, and
its gradient towards the right place is tiny; the KL of a spatial softmax has no such
collapse, is scale-free (so min–max feedback sees the same map shape as the observed
channel), gives multi-modal heatmaps for INFER's top-5 metric, and its soft-argmax is the
expected position. The 30 roll-out steps carry the loss; the 9 next-frame predictions made
while pre-conditioning add ``history_loss_weight`` × theirs (cheap extra supervision).

**Teacher forcing, scheduled** (Bengio et al. 2015): at roll-out step k the target channel
is the true heatmap with probability ``p`` and the model's own fed-back heatmap
otherwise, drawn per window and step; ``p`` decays linearly per iteration from
``teacher_forcing_start`` to ``teacher_forcing_end`` over ``teacher_forcing_decay_epochs``
epochs, after which training is fully autoregressive, as at test time. Context channels
follow the adapter (frozen by default).

**Optimisation.** Adam, gradient-norm clipping, seeded (torch and numpy; shuffling per
epoch from the seed), lateral mirror of the whole window with probability
``mirror_probability`` (columns flipped, x → −x: physically valid in KITTI's camera frame,
the grid being symmetric about x = 0). After each epoch the model rolls out the
validation windows autoregressively; the checkpoint with the lowest validation ADE at
the last horizon is kept at ``out``; ``out``'s ``.last.pt`` sibling holds everything to
resume (optimizer, epoch, history, RNG state). ``time_limit_min`` stops cleanly (validate,
save) when the wall-clock budget is spent.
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
from torch.utils.data import DataLoader, Dataset

from forecast.baselines import BASELINES
from forecast.dataset import collate_samples
from forecast.infer_adapter import AdapterConfig
from forecast.metrics import (
    HorizonMetrics,
    best_of_k_trajectories,
    displacement_errors,
    summarise_best_of_k,
    summarise_errors,
    topk_peak_errors,
)
from forecast.model import CHECKPOINT_FORMAT, ConvLSTMENet, ForecastModelConfig, RolloutState, heatmap_positions
from layout.errors import BevappsError, InputFormatError
from layout.monolayout import load_weights_file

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
        overlap = sorted(set(self.train_sequences) & set(self.val_sequences))
        if overlap:
            raise BevappsError(f"train.train_sequences and train.val_sequences share {', '.join(overlap)}: "
                               "the validation split is by sequence")
        if not self.train_sequences:
            raise BevappsError("train.train_sequences must name at least one sequence")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# -- pieces ------------------------------------------------------------------------------------------------


def teacher_forcing_probability(config: ForecastTrainConfig, epoch_progress: float) -> float:
    """``p`` after ``epoch_progress`` epochs (fractional): linear from start to end, then end."""
    if config.teacher_forcing_decay_epochs <= 0:
        return config.teacher_forcing_end
    a = min(1.0, max(0.0, epoch_progress / config.teacher_forcing_decay_epochs))
    return config.teacher_forcing_start + a * (config.teacher_forcing_end - config.teacher_forcing_start)


def heatmap_kl_loss(logits: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Mean KL(target ‖ softmax(logits)) over valid maps.

    logits, target: (..., N, N) (target ≥ 0, normalised here to sum to 1); valid: (...)
    bool. Maps with (near) zero target mass are skipped too. Returns a scalar (0 without
    any valid map).
    """
    q = target.flatten(-2).clamp_min(0)
    mass = q.sum(-1)
    ok = valid & (mass > 1e-6)
    if not ok.any():
        return logits.sum() * 0.0
    q = q[ok] / mass[ok, None]
    logp = torch.log_softmax(logits.flatten(-2)[ok], dim=-1)
    kl = (q * (torch.log(q.clamp_min(1e-30)) - logp)).sum(-1)
    return kl.mean()


def soft_position_loss(model: ConvLSTMENet, logits: Tensor, offsets_xz_m: Tensor, true_xz_m: Tensor,
                       valid: Tensor) -> Tensor:
    """Mean distance, metres, between the soft-argmax (expectation) of each predicted map
    (logits (B, S, N, N) on frames with offsets (B, S, 2)) and the true centre (B, S, 2),
    over the ``valid`` (B, S) maps: ADE itself, differentiable (integral regression), so the
    heatmaps' expectation is trained to be where the target goes, not only their shape."""
    if not bool(valid.any()):
        return logits.sum() * 0.0
    pos = heatmap_positions(model.heatmap(logits), model.head_grid, "soft-argmax") + offsets_xz_m
    err = torch.linalg.vector_norm(pos - torch.nan_to_num(true_xz_m.to(pos.dtype)), dim=-1)
    return err[valid].mean()


def mirror_batch(batch: Mapping[str, Any], flip: Tensor) -> dict[str, Any]:
    """Lateral mirror (x → −x) of the windows where ``flip (B,)`` is True: columns of every
    map reversed, x of every centre negated. Returns a new dict; the input is untouched."""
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


def future_targets(model: ConvLSTMENet, adapter: AdapterConfig, batch: Mapping[str, Any],
                   offsets: Tensor) -> tuple[Tensor, Tensor]:
    """The true future heatmaps on the frames the model predicts on, and which are valid:
    the adapter's maps on the grid for ``frame = "grid"``; for ``"cv"`` Gaussians (the
    adapter's sigma) of the true centres on each step's constant-velocity frame."""
    if not model.moving_frame:
        return batch["future_heatmaps"], batch["future_in_grid"]
    xz = batch["future_xz_m"].to(offsets.dtype)
    finite = torch.isfinite(xz).all(-1)
    maps, inside = model.target_heatmaps(torch.nan_to_num(xz), offsets, adapter.sigma_m)
    return maps, inside & finite


def _in_grid(model: ConvLSTMENet, xz_m: Tensor) -> Tensor:
    return torch.from_numpy(model.grid.contains(xz_m.detach().cpu().numpy()))


def _check_batch_grid(model: ConvLSTMENet, batch: Mapping[str, Any]) -> None:
    n = batch["inputs"].shape[-1]
    if n != model.config.grid_size:
        raise BevappsError(f"the windows are on a {n}² grid, the model on {model.config.grid_size}² "
                           f"({model.grid}); use the adapter's native grid of that size")


# -- evaluation ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class WindowPredictions:
    """Per-window results. model_xz_m, true_xz_m: (W, F, 2) metres; baselines: every
    :data:`forecast.baselines.BASELINES` method's (W, F, 2) on the same observed centres;
    history_xz_m: (W, T_obs, 2) those centres; topk_errors_m: (W, F) best-of-top-k
    heatmap-peak errors; best_of_k_xz_m: (W, k, F, 2) the model's k candidate trajectories
    (:func:`forecast.metrics.best_of_k_trajectories`); future_in_grid: (W, F); loss: mean
    autoregressive KL over the windows."""

    model_xz_m: np.ndarray
    baselines: dict[str, np.ndarray]
    true_xz_m: np.ndarray
    topk_errors_m: np.ndarray
    future_in_grid: np.ndarray
    loss: float
    sequence: list[str] = field(default_factory=list)
    history_xz_m: np.ndarray | None = None
    best_of_k_xz_m: np.ndarray | None = None

    @property
    def cv_xz_m(self) -> np.ndarray:
        return self.baselines["constant-velocity"]

    @property
    def kalman_xz_m(self) -> np.ndarray:
        return self.baselines["kalman-cv"]


def _loader(dataset: Dataset, batch_size: int, shuffle: bool, seed: int = 0) -> DataLoader:
    g = torch.Generator().manual_seed(seed)
    return DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, collate_fn=collate_samples, generator=g,
                      num_workers=0)


@torch.no_grad()
def predict_windows(
    model: ConvLSTMENet,
    dataset: Dataset,
    adapter: AdapterConfig,
    *,
    batch_size: int = 16,
    top_k: int = 5,
    progress: bool = False,
) -> WindowPredictions:
    """Roll the model out (autoregressively, as at test time) and run both baselines on
    every window of ``dataset``."""
    was_training = model.training
    model.eval()
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("model", "true", "topk", "in_grid", "hist", "bok",
                                                          *BASELINES)}
    seqs: list[str] = []
    losses, n = 0.0, 0
    for batch in _progress(_loader(dataset, batch_size, False), "eval", progress):
        _check_batch_grid(model, batch)
        steps = batch["future_xz_m"].shape[1]
        state = model.precondition(batch["inputs"], batch["history_xz_m"])
        logits, _ = model.continue_rollout(state, steps, adapter=adapter, future_context=batch.get("future_context"))
        heat = model.heatmap(logits)
        b = heat.shape[0]
        offsets = model.output_offsets(state, steps)
        target, valid = future_targets(model, adapter, batch, offsets)
        losses += float(heatmap_kl_loss(logits, target, valid)) * b
        n += b
        true = batch["future_xz_m"].numpy()
        hist = batch["history_xz_m"].numpy()
        off = offsets.cpu().numpy().astype(np.float64)
        traj = (model.positions(heat) + offsets).cpu().numpy().astype(np.float64)
        parts["model"].append(traj)
        heat_np = heat.cpu().numpy()
        # a peak q of a map on its frame is the point q + offset: compare q with truth − offset
        parts["topk"].append(topk_peak_errors(heat_np, true - off, model.head_grid, top_k))
        parts["bok"].append(best_of_k_trajectories(traj, heat_np[:, -1], off[:, -1], model.head_grid, top_k))
        for name, fn in BASELINES.items():
            parts[name].append(fn(hist, steps))
        parts["true"].append(true)
        parts["hist"].append(hist.astype(np.float64))
        parts["in_grid"].append(batch["future_in_grid"].numpy())
        seqs.extend(batch["sequence"])
    if was_training:
        model.train()
    if not n:
        raise BevappsError("no windows to evaluate")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return WindowPredictions(cat["model"], {name: cat[name] for name in BASELINES}, cat["true"], cat["topk"],
                             cat["in_grid"], losses / n, seqs, cat["hist"], cat["bok"])


def evaluate_methods(
    p: WindowPredictions,
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0),
    frame_rate_hz: float = 10.0,
    miss_threshold_m: float = 2.0,
    windows: np.ndarray | None = None,
    best_of_k: bool = True,
) -> dict[str, list[HorizonMetrics]]:
    """The metric rows of the model (top-1 and, with ``best_of_k``, its best of k candidate
    trajectories) and every baseline (optionally on a subset of windows).

    Horizons longer than the windows' future are dropped (with none left: the whole future).
    """
    sel = slice(None) if windows is None else windows
    steps = p.true_xz_m.shape[1]
    horizons_s = tuple(h for h in horizons_s if round(h * frame_rate_hz) <= steps) or (steps / frame_rate_hz,)
    kw = {"horizons_s": horizons_s, "frame_rate_hz": frame_rate_hz, "miss_threshold_m": miss_threshold_m}
    true = p.true_xz_m[sel]
    out = {"convlstm-enet": summarise_errors(displacement_errors(p.model_xz_m[sel], true),
                                             topk_errors_m=p.topk_errors_m[sel], **kw)}
    if best_of_k and p.best_of_k_xz_m is not None:
        cand = p.best_of_k_xz_m[sel]  # (W, k, F, 2)
        err = np.linalg.norm(cand - true[:, None], axis=-1)  # (W, k, F)
        out[f"convlstm-enet best-of-{cand.shape[1]}"] = summarise_best_of_k(err, **kw)
    for name, xz in p.baselines.items():
        out[name] = summarise_errors(displacement_errors(xz[sel], true), **kw)
    return out


# -- training -------------------------------------------------------------------------------------------------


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


def validation_scores(model: ConvLSTMENet, val_sets: Mapping[str, Dataset], adapter: AdapterConfig,
                      batch_size: int, frame_rate_hz: float, progress: bool = False
                      ) -> tuple[float, dict[str, list[float]], float]:
    """Roll out every validation set: (score, per set [ADE, FDE, ratio of ADE to the
    strongest baseline's on that set] at the last horizon, mean loss). score: the mean ratio."""
    per, ratios, losses = {}, [], []
    for name, data in val_sets.items():
        pred = predict_windows(model, data, adapter, batch_size=batch_size, progress=progress)
        rows = evaluate_methods(pred, frame_rate_hz=frame_rate_hz, best_of_k=False)
        m = rows["convlstm-enet"][-1]
        best = min(v[-1].ade_m for k, v in rows.items() if k in BASELINES)
        ratio = m.ade_m / best if best > 0 else float("nan")
        per[name] = [m.ade_m, m.fde_m, ratio]
        ratios.append(ratio)
        losses.append(pred.loss)
    return float(np.mean(ratios)), per, float(np.mean(losses))


def _fmt_val(per: Mapping[str, list[float]]) -> str:
    return "; ".join(f"{k}: ADE {v[0]:.3f} FDE {v[1]:.3f} m ({v[2]:.3f}× best baseline)" for k, v in per.items())


def _progress(iterable: Any, desc: str, enabled: bool) -> Any:
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, leave=False, dynamic_ncols=True)


def last_path(out: str | PathLike) -> Path:
    """Where the resumable state of a run writing ``out`` lives: ``NAME.last.pt`` beside it."""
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
        c, model = self.config, self.model
        _check_batch_grid(model, batch)
        b = batch["inputs"].shape[0]
        flip = torch.rand(b, generator=self.gen) < c.mirror_probability
        batch = mirror_batch(batch, flip)
        inputs, fut = batch["inputs"], batch["future_heatmaps"]
        steps = fut.shape[1]
        logits_h, lstm = model.observe(inputs, history_xz_m=batch["history_xz_m"])
        anchor, velocity = model.frame_motion(inputs, batch["history_xz_m"]) if model.moving_frame else (None, None)
        state = RolloutState(lstm, logits_h[:, -1], inputs[:, -1], True, anchor, velocity, 1)
        offsets = model.output_offsets(state, steps)
        fut, valid_f = future_targets(model, self.adapter, batch, offsets)
        mask = torch.rand(b, max(steps - 1, 0), generator=self.gen) < p_teacher
        logits_f, _ = model.continue_rollout(state, steps, adapter=self.adapter,
                                             future_context=batch.get("future_context"), teacher_heatmaps=fut,
                                             teacher_mask=mask, detach_feedback=c.detach_feedback)
        loss = c.heatmap_loss_weight * heatmap_kl_loss(logits_f, fut, valid_f)
        if c.position_loss_weight > 0:
            loss = loss + c.position_loss_weight * soft_position_loss(
                model, logits_f, offsets, batch["future_xz_m"], valid_f)
        if c.history_loss_weight > 0 and inputs.shape[1] > 1:
            hist_xz = batch["history_xz_m"][:, 1:]
            if model.moving_frame:  # step j predicts observed frame j + 1, index j + 2 − T
                t_all = inputs.shape[1]
                offs_h = model.frame_offsets(anchor, velocity, list(range(2 - t_all, 1)))
                target_h, valid_h = model.target_heatmaps(hist_xz.to(offs_h.dtype), offs_h, self.adapter.sigma_m)
            else:
                target_h, valid_h = inputs[:, 1:, 0], _in_grid(model, hist_xz)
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
            self.log(f"before training: val loss {loss:.4f}, score {score:.4f}; {_fmt_val(per)}")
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
            loader = _loader(subset, c.batch_size, False)
            total, count, p = 0.0, 0, 0.0
            bar = _progress(loader, f"epoch {epoch + 1}/{c.epochs}", c.progress)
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
                             f"(teacher forcing {p:.2f}), val score {rec.score:.4f}; {_fmt_val(rec.val)}"
                             f"{' (best, saved)' if rec.best else ''}")
            rec = self._validate(epoch + 1, total / max(count, 1), p, count, time.monotonic() - t_epoch)
            self.elapsed_s = time.monotonic() - t0
            self._save_last(epoch + 1)
            self.log(f"epoch {rec.epoch}: train loss {rec.train_loss:.4f} (teacher forcing {p:.2f}), val loss "
                     f"{rec.val_loss:.4f}, val score {rec.score:.4f}; {_fmt_val(rec.val)}; {rec.iterations} it in "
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
    """Train and keep the best checkpoint at ``out`` (see :class:`ForecastTrainer`)."""
    return ForecastTrainer(model_config, config, adapter, train_set, val_set, out, resume=resume, extra=extra,
                           log=log).fit()

