"""HOTA, DetA, AssA and LocA on the ground plane (centre distance), as TrackEval computes them.

Higher Order Tracking Accuracy (Luiten et al., IJCV 2021) with the similarity of a
ground-truth object and a prediction taken from their BEV centre distance ``d`` (m)::

    S = max(0, 1 - d / Z)

``Z`` is the distance at which the similarity reaches 0 (4 m by default, so that the
localisation threshold alpha = 0.5 is the 2 m gate of the CLEAR-MOT metrics). For every
alpha in 0.05, 0.10, …, 0.95, in TrackEval's order (``trackeval/metrics/hota.py``):

1. over the whole sequence, the association potential of each (ground-truth id, predicted
   id) pair: the sum over frames of ``S / (row sum + column sum − S)`` of the frame's
   similarity matrix, divided by ``n_gt_id + n_pred_id −`` that sum (a soft Jaccard index of
   the two tracks);
2. per frame, one Hungarian assignment maximising ``potential × S``; an assigned pair with
   ``S >= alpha`` (within 1e-9, so that a distance on the gate matches at alpha 0.5) is a
   true positive at alpha, the other objects and predictions are misses and false positives;
3. ``DetA_a = TP / (TP + FN + FP)``; ``AssA_a`` = the mean over the true positives of their
   id pair's ``TPA / (TPA + FNA + FPA)`` (``TPA``: the pair's true positives at alpha,
   ``FNA``/``FPA``: the rest of the ground-truth/predicted track); ``LocA_a`` = the mean
   similarity of the true positives (1 with none); ``HOTA_a = sqrt(DetA_a · AssA_a)``.

HOTA, DetA, AssA and LocA are the means over the alphas. Sequences combine as TrackEval
combines them: their counts and association sums per alpha add up (:func:`combine_counts`),
not their figures. Which predictions are scored at all is decided before, by the caller
(see :class:`tracking.metrics.MotAccumulator`, which feeds the predictions it keeps).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from bevcore.errors import BevappsError

__all__ = ["ALPHAS", "HotaAccumulator", "HotaCounts", "HotaResult", "combine_counts", "similarity"]

#: The localisation thresholds: 0.05, 0.10, …, 0.95 (TrackEval's).
ALPHAS: np.ndarray = np.round(np.arange(1, 20) * 0.05, 2)
_TOL = 1e-9  # S >= alpha − tolerance: d == (1 − alpha)·Z is a match, as a distance on the gate is
_EPS = np.finfo(float).eps


def similarity(gt_xz_m: np.ndarray, pred_xz_m: np.ndarray, zero_distance_m: float = 4.0) -> np.ndarray:
    """BEV similarity of every ground-truth object and prediction.

    Args:
        gt_xz_m: (G, 2) ground-truth centres ``(x, z)``, m.
        pred_xz_m: (P, 2) predicted centres, m.
        zero_distance_m: Z, the centre distance of similarity 0, m.

    Returns:
        (G, P) float64 ``max(0, 1 − d / Z)``.
    """
    gt = np.asarray(gt_xz_m, np.float64).reshape(-1, 2)
    pred = np.asarray(pred_xz_m, np.float64).reshape(-1, 2)
    d = np.linalg.norm(gt[:, None, :] - pred[None, :, :], axis=-1)
    return np.maximum(0.0, 1.0 - d / zero_distance_m)


@dataclass(frozen=True, eq=False)
class HotaCounts:
    """The sums behind HOTA, per alpha (A = ``len(ALPHAS)``), of one or more sequences.

    tp, fn, fp: (A,) int64 detection true positives, misses and false positives;
    loc_sum: (A,) float64 the similarity summed over the true positives; ass_sum: (A,)
    float64 the association score ``TPA / (TPA + FNA + FPA)`` summed over the true positives.
    """

    tp: np.ndarray
    fn: np.ndarray
    fp: np.ndarray
    loc_sum: np.ndarray
    ass_sum: np.ndarray

    def __post_init__(self) -> None:
        for name in ("tp", "fn", "fp", "loc_sum", "ass_sum"):
            if np.shape(getattr(self, name)) != ALPHAS.shape:
                raise BevappsError(f"HotaCounts.{name} must have shape {ALPHAS.shape}, "
                                   f"got {np.shape(getattr(self, name))}")

    def result(self) -> HotaResult:
        """The figures of these counts.

        Returns:
            :class:`HotaResult`: per alpha ``DetA = TP / max(1, TP + FN + FP)``,
            ``AssA = ass_sum / max(1, TP)``, ``LocA = loc_sum / TP`` (1 where TP = 0) and
            ``HOTA = sqrt(DetA · AssA)``; the headline figures are their means over alpha.
        """
        det_a = self.tp / np.maximum(1, self.tp + self.fn + self.fp)
        ass_a = self.ass_sum / np.maximum(1, self.tp)
        loc_a = np.where(self.tp > 0, self.loc_sum / np.maximum(1, self.tp), 1.0)
        hota = np.sqrt(det_a * ass_a)
        return HotaResult(float(hota.mean()), float(det_a.mean()), float(ass_a.mean()), float(loc_a.mean()),
                          hota, det_a, ass_a, loc_a)


@dataclass(frozen=True, eq=False)
class HotaResult:
    """HOTA and its parts: the means over alpha, then the per-alpha (A,) curves.

    hota, det_a, ass_a, loc_a: floats in [0, 1]; hota_alpha, det_a_alpha, ass_a_alpha,
    loc_a_alpha: (A,) float64, one value per entry of :data:`ALPHAS`.
    """

    hota: float
    det_a: float
    ass_a: float
    loc_a: float
    hota_alpha: np.ndarray
    det_a_alpha: np.ndarray
    ass_a_alpha: np.ndarray
    loc_a_alpha: np.ndarray

    def as_row(self) -> dict[str, float]:
        """``{"HOTA", "DetA", "AssA", "LocA"}``: the headline figures, for a metrics table."""
        return {"HOTA": self.hota, "DetA": self.det_a, "AssA": self.ass_a, "LocA": self.loc_a}


def combine_counts(counts: Iterable[HotaCounts]) -> HotaCounts:
    """Sequences together, as TrackEval combines them: every per-alpha sum adds up.

    Args:
        counts: the sequences' :class:`HotaCounts` (none gives all zeros).

    Returns:
        Their element-wise sum.
    """
    counts = list(counts)
    zeros = np.zeros(len(ALPHAS))
    return HotaCounts(*(sum((getattr(c, f) for c in counts), zeros.astype(dtype))
                        for f, dtype in (("tp", np.int64), ("fn", np.int64), ("fp", np.int64),
                                         ("loc_sum", np.float64), ("ass_sum", np.float64))))


class HotaAccumulator:
    """Collect one sequence's frames; :meth:`counts` gives its HOTA sums.

    Args:
        zero_distance_m: Z, the centre distance of similarity 0, m (positive; 4 m = a 2 m
            gate at alpha 0.5).

    Raises:
        BevappsError: a ``zero_distance_m`` that is not positive and finite.
    """

    def __init__(self, zero_distance_m: float = 4.0):
        if not np.isfinite(zero_distance_m) or zero_distance_m <= 0:
            raise BevappsError(f"zero_distance_m must be a positive distance in metres, got {zero_distance_m}")
        self.zero_distance_m = float(zero_distance_m)
        self._frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (gt ids, pred ids, similarity)

    def update(self, gt_id: np.ndarray, gt_xz_m: np.ndarray, pred_id: np.ndarray, pred_xz_m: np.ndarray) -> None:
        """Add one frame (frames in time order; an empty frame may be left out).

        Args:
            gt_id: (G,) int ground-truth track ids, unique in the frame.
            gt_xz_m: (G, 2) their centres, m.
            pred_id: (P,) int predicted track ids, unique in the frame.
            pred_xz_m: (P, 2) their centres, m (only the predictions to score).

        Raises:
            BevappsError: duplicate ids, or ids and centres of different lengths.
        """
        gt_id, pred_id = np.asarray(gt_id, np.int64).reshape(-1), np.asarray(pred_id, np.int64).reshape(-1)
        sim = similarity(gt_xz_m, pred_xz_m, self.zero_distance_m)
        if sim.shape != (len(gt_id), len(pred_id)):
            raise BevappsError(f"{len(gt_id)} ground-truth ids and {len(pred_id)} predicted ids for "
                               f"{sim.shape[0]} and {sim.shape[1]} centres")
        for name, ids in (("ground-truth", gt_id), ("predicted", pred_id)):
            if len(np.unique(ids)) != len(ids):
                raise BevappsError(f"duplicate {name} track ids in a frame: {ids.tolist()}")
        self._frames.append((gt_id, pred_id, sim))

    def counts(self) -> HotaCounts:
        """The sequence's HOTA sums over the frames added so far.

        Returns:
            :class:`HotaCounts` per alpha of :data:`ALPHAS`.
        """
        num_alpha = len(ALPHAS)
        frames = self._frames
        num_gt = sum(len(g) for g, _, _ in frames)
        num_pred = sum(len(p) for _, p, _ in frames)
        gt_ids, gt_count = np.unique(np.concatenate([g for g, _, _ in frames] or [np.zeros(0, np.int64)]),
                                     return_counts=True)
        pred_ids, pred_count = np.unique(np.concatenate([p for _, p, _ in frames] or [np.zeros(0, np.int64)]),
                                         return_counts=True)
        rows = [np.searchsorted(gt_ids, g) for g, _, _ in frames]  # ids → 0 … n−1
        cols = [np.searchsorted(pred_ids, p) for _, p, _ in frames]
        alignment = self._alignment(rows, cols, gt_count, pred_count)
        tp, loc_sum = np.zeros(num_alpha, np.int64), np.zeros(num_alpha)
        pair_keys, pair_hits = [], []  # matched (gt, pred) pairs and at which alphas they hold
        for r, c, (_, _, sim) in zip(rows, cols, frames):
            if sim.size == 0:
                continue
            gi, pj = linear_sum_assignment(-(alignment[r[:, None], c[None, :]] * sim))
            s = sim[gi, pj]
            hit = s[None, :] >= ALPHAS[:, None] - _TOL  # (A, M)
            tp += hit.sum(axis=1)
            loc_sum += (hit * s[None, :]).sum(axis=1)
            pair_keys.append(r[gi] * len(pred_ids) + c[pj])
            pair_hits.append(hit)
        ass_sum = np.zeros(num_alpha)
        if pair_keys:
            keys, inverse = np.unique(np.concatenate(pair_keys), return_inverse=True)
            hits = np.concatenate(pair_hits, axis=1)
            matches = np.stack([np.bincount(inverse, weights=h, minlength=len(keys)) for h in hits])  # (A, U)
            union = gt_count[keys // len(pred_ids)] + pred_count[keys % len(pred_ids)] - matches
            ass_sum = (matches * matches / np.maximum(1, union)).sum(axis=1)
        return HotaCounts(tp, num_gt - tp, num_pred - tp, loc_sum, ass_sum)

    def _alignment(self, rows: list[np.ndarray], cols: list[np.ndarray], gt_count: np.ndarray,
                   pred_count: np.ndarray) -> np.ndarray:
        """(n_gt_id, n_pred_id) association potential: the soft Jaccard index of each id pair."""
        potential = np.zeros((len(gt_count), len(pred_count)))
        for r, c, (_, _, sim) in zip(rows, cols, self._frames):
            if sim.size == 0:
                continue
            denom = sim.sum(axis=0)[None, :] + sim.sum(axis=1)[:, None] - sim
            share = np.divide(sim, denom, out=np.zeros_like(sim), where=denom > _EPS)
            potential[r[:, None], c[None, :]] += share
        union = gt_count[:, None] + pred_count[None, :] - potential
        return np.divide(potential, union, out=np.zeros_like(potential), where=union > 0)
