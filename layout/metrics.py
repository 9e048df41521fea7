"""Layout metrics: per-class IoU and precision, the official way and the clean way.

A cell is *occupied* when its probability is > 0.5 (boolean grids are taken as they are);
for a 2-class softmax that is the official ``argmax``.

The official MonoLayout evaluation (``utils.mean_IU`` / ``mean_precision`` added into a
2-vector per frame, then divided by the number of frames) has rules for frames that have
nothing to score, which come from a numpy broadcast: when the class list of a frame holds
only "free", the free-class score is added to the occupied-class slot too. In effect:

* a frame with no occupied cell in prediction **and** truth scores IoU **1**;
* a frame with no occupied cell in the truth scores precision **1** (whatever false
  positives it has), unless every cell is predicted occupied (then 0);
* a frame whose prediction has no occupied cell scores precision **0**.

``empty_frames_score_one=True`` reproduces those rules (and the per-frame mean over all
frames), for numbers comparable with the paper. The default, clean, per-frame means skip the
frames where the score is undefined (IoU: empty union; precision: empty prediction); the
``*_pooled`` scores sum intersections and unions over all frames first.

With a visibility mask (True = cell visible from the camera), ``iou_occluded`` is the pooled
IoU over the cells that are *not* visible: MonoLayout's "amodal" (hallucinated) region.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from bevcore.errors import BevappsError
from layout.types import Layout

__all__ = ["ClassScores", "LayoutScorer", "evaluate_layouts", "frame_iou", "frame_precision", "occupied"]


def occupied(grid_values: np.ndarray, name: str = "grid") -> np.ndarray:
    """Which cells are occupied: boolean grids as they are, numbers ``> 0.5``.

    Args:
        grid_values: (N, N) bool, or numeric occupancy probabilities in [0, 1] (array-like).
        name: how messages name the grid.

    Returns:
        (N, N) bool (``grid_values`` itself when it is already bool).

    Raises:
        BevappsError: if the grid is not 2-D, or neither boolean nor numeric.
    """
    a = np.asarray(grid_values)
    if a.ndim != 2:
        raise BevappsError(f"{name} must be a 2-D grid, got shape {a.shape}")
    if a.dtype == np.bool_:
        return a
    if not np.issubdtype(a.dtype, np.number):
        raise BevappsError(f"{name} must be boolean or numeric, got {a.dtype}")
    return a > 0.5


def _pair(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, t = occupied(pred, "prediction"), occupied(truth, "truth")
    if p.shape != t.shape:
        raise BevappsError(f"prediction {p.shape} and truth {t.shape} grids differ in shape")
    return p, t


def frame_iou(pred: np.ndarray, truth: np.ndarray, *, empty_frames_score_one: bool = False) -> float:
    """IoU of one frame's occupied cells.

    Both empty: 1.0 with ``empty_frames_score_one`` (official), else NaN (undefined).

    Args:
        pred: (N, N) predicted grid, bool or probabilities (see :func:`occupied`).
        truth: (N, N) true grid, bool or probabilities.
        empty_frames_score_one: the official rule for empty frames.

    Returns:
        The IoU in [0, 1], or NaN.

    Raises:
        BevappsError: if a grid is not a 2-D boolean or numeric array, or the shapes differ.
    """
    p, t = _pair(pred, truth)
    union = int(np.count_nonzero(p | t))
    if union == 0:
        return 1.0 if empty_frames_score_one else math.nan
    return int(np.count_nonzero(p & t)) / union


def frame_precision(pred: np.ndarray, truth: np.ndarray, *, empty_frames_score_one: bool = False) -> float:
    """Precision of one frame's occupied cells.

    Official rules (``empty_frames_score_one``): truth empty → 1.0 unless all cells are
    predicted occupied (→ 0.0); prediction empty → 0.0. Clean: prediction empty → NaN.

    Args:
        pred: (N, N) predicted grid, bool or probabilities (see :func:`occupied`).
        truth: (N, N) true grid, bool or probabilities.
        empty_frames_score_one: the official rules for empty frames.

    Returns:
        The precision in [0, 1], or NaN.

    Raises:
        BevappsError: if a grid is not a 2-D boolean or numeric array, or the shapes differ.
    """
    p, t = _pair(pred, truth)
    n_pred = int(np.count_nonzero(p))
    if empty_frames_score_one:
        if not t.any():
            return 0.0 if p.all() else 1.0
        return int(np.count_nonzero(p & t)) / n_pred if n_pred else 0.0
    return int(np.count_nonzero(p & t)) / n_pred if n_pred else math.nan


@dataclass(frozen=True)
class ClassScores:
    """Scores of one class over a set of frames (NaN where undefined).

    Args:
        iou: per-frame mean IoU (official averaging).
        precision: per-frame mean precision.
        iou_pooled: IoU from intersections and unions summed over frames.
        precision_pooled: Σ∩ / Σ predicted cells.
        recall_pooled: Σ∩ / Σ true cells.
        iou_occluded: pooled IoU on the cells not visible (needs visibility masks).
        frames: frames seen.
        frames_iou: frames that entered the per-frame IoU mean.
        frames_precision: frames that entered the per-frame precision mean.
        empty_frames_score_one: whether the official empty-frame rules were applied.
    """

    iou: float
    precision: float
    iou_pooled: float
    precision_pooled: float
    recall_pooled: float
    iou_occluded: float
    frames: int
    frames_iou: int
    frames_precision: int
    empty_frames_score_one: bool

    def to_dict(self) -> dict[str, float | int | bool | None]:
        """JSON-ready: NaN becomes None."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}


def _ratio(num: int, den: int) -> float:
    return float(num) / den if den else math.nan


class LayoutScorer:
    """Accumulates one class's scores frame by frame: ``update(pred, truth[, visible])``, ``result()``.

    Args:
        empty_frames_score_one: apply the official empty-frame rules (see the module docstring).
    """

    def __init__(self, *, empty_frames_score_one: bool = False) -> None:
        self.empty_frames_score_one = bool(empty_frames_score_one)
        self.reset()

    def reset(self) -> None:
        self._iou_sum = 0.0
        self._precision_sum = 0.0
        self._frames = self._frames_iou = self._frames_precision = 0
        self._inter = self._union = self._n_pred = self._n_truth = 0
        self._occ_inter = self._occ_union = 0
        self._occ_frames = 0

    def update(self, pred: np.ndarray, truth: np.ndarray, visible: np.ndarray | None = None) -> None:
        """Add one frame.

        Args:
            pred: (N, N) predicted grid, bool or probabilities (see :func:`occupied`).
            truth: (N, N) true grid, bool or probabilities.
            visible: (N, N) bool visibility mask, True = visible from the camera; None: this frame
                does not count towards ``iou_occluded``.

        Raises:
            BevappsError: if a grid is not a 2-D boolean or numeric array, the shapes differ, or
                ``visible`` is not an (N, N) bool array.
        """
        p, t = _pair(pred, truth)
        iou = frame_iou(p, t, empty_frames_score_one=self.empty_frames_score_one)
        precision = frame_precision(p, t, empty_frames_score_one=self.empty_frames_score_one)
        self._frames += 1
        if not math.isnan(iou):
            self._iou_sum += iou
            self._frames_iou += 1
        if not math.isnan(precision):
            self._precision_sum += precision
            self._frames_precision += 1
        inter = p & t
        self._inter += int(np.count_nonzero(inter))
        self._union += int(np.count_nonzero(p | t))
        self._n_pred += int(np.count_nonzero(p))
        self._n_truth += int(np.count_nonzero(t))
        if visible is not None:
            v = np.asarray(visible)
            if v.shape != p.shape or v.dtype != np.bool_:
                raise BevappsError(f"visibility mask must be a {p.shape} bool grid, got {v.shape} {v.dtype}")
            hidden = ~v
            self._occ_inter += int(np.count_nonzero(inter & hidden))
            self._occ_union += int(np.count_nonzero((p | t) & hidden))
            self._occ_frames += 1

    def result(self) -> ClassScores:
        return ClassScores(
            iou=_ratio_f(self._iou_sum, self._frames_iou),
            precision=_ratio_f(self._precision_sum, self._frames_precision),
            iou_pooled=_ratio(self._inter, self._union),
            precision_pooled=_ratio(self._inter, self._n_pred),
            recall_pooled=_ratio(self._inter, self._n_truth),
            iou_occluded=_ratio(self._occ_inter, self._occ_union) if self._occ_frames else math.nan,
            frames=self._frames,
            frames_iou=self._frames_iou,
            frames_precision=self._frames_precision,
            empty_frames_score_one=self.empty_frames_score_one,
        )


def _ratio_f(total: float, count: int) -> float:
    return float(total) / count if count else math.nan


def evaluate_layouts(
    predictions: Iterable[Layout],
    truths: Iterable[Layout],
    *,
    kinds: Sequence[str] = ("road", "vehicle"),
    visibility: Iterable[np.ndarray | None] | None = None,
    empty_frames_score_one: bool = False,
) -> dict[str, ClassScores]:
    """Score predicted layouts against true ones, frame by frame, for each kind.

    Args:
        predictions: the predicted :class:`Layout` of each frame.
        truths: the true :class:`Layout` of each frame, as many as ``predictions``.
        kinds: the kinds to score, from ``("road", "vehicle")``.
        visibility: one (N, N) bool mask per frame (True = visible), or None per frame or overall.
        empty_frames_score_one: the official rules for frames with nothing to score.

    Returns:
        {kind: :class:`ClassScores`}.

    Raises:
        BevappsError: for an unknown kind, sequences of different lengths, or a grid (or mask)
            that :meth:`LayoutScorer.update` refuses.
    """
    bad = [k for k in kinds if k not in ("road", "vehicle")]
    if bad:
        raise BevappsError(f"unknown layout kind(s) {bad}; valid: road, vehicle")
    scorers = {k: LayoutScorer(empty_frames_score_one=empty_frames_score_one) for k in kinds}
    preds, trues = list(predictions), list(truths)
    if len(preds) != len(trues):
        raise BevappsError(f"{len(preds)} predicted layouts but {len(trues)} true ones")
    masks = [None] * len(preds) if visibility is None else list(visibility)
    if len(masks) != len(preds):
        raise BevappsError(f"{len(preds)} layouts but {len(masks)} visibility masks")
    for pred, true, mask in zip(preds, trues, masks):
        for k, scorer in scorers.items():
            scorer.update(getattr(pred, k), getattr(true, k), mask)
    return {k: s.result() for k, s in scorers.items()}
