"""CLEAR-MOT and identity metrics on the ground plane (motmetrics, centre distance).

A frame is given as ground-truth ids and centres, the centres of objects to ignore (a
prediction on one is neither a true nor a false positive, as in the KITTI devkit), and the
predicted ids and centres. Distances are Euclidean in metres, gated at ``gate_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import motmetrics as mm
import numpy as np
from scipy.optimize import linear_sum_assignment

from layout.errors import BevappsError

__all__ = ["FrameTruth", "MotAccumulator", "summarise"]

_METRICS = ["mota", "motp", "idf1", "num_switches", "num_false_positives", "num_misses", "num_objects",
            "num_matches", "num_unique_objects", "mostly_tracked", "mostly_lost"]


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """gt_id: (G,) int; gt_xz_m: (G, 2); ignore_xz_m: (I, 2) centres of objects to ignore and,
    optionally, their footprints ignore_size_lw_m (I, 2) and ignore_yaw_rad (I,): a
    prediction within the gate of an ignored centre, or on its footprint grown by
    ``footprint_margin_m``, and matched to no ground truth, is ignored."""

    gt_id: np.ndarray
    gt_xz_m: np.ndarray
    ignore_xz_m: np.ndarray
    ignore_size_lw_m: np.ndarray | None = None
    ignore_yaw_rad: np.ndarray | None = None
    footprint_margin_m: float = 0.3


def _pairwise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1) if len(a) and len(b) else np.zeros((len(a), len(b)))


class MotAccumulator:
    """Accumulate one sequence's frames; :meth:`errors` gives the per-axis errors of matches."""

    def __init__(self, gate_m: float = 2.0):
        if gate_m <= 0:
            raise BevappsError(f"gate_m must be positive, got {gate_m}")
        self.gate_m = gate_m
        self.acc = mm.MOTAccumulator(auto_id=False)
        self._gt: dict[tuple[int, int], np.ndarray] = {}
        self._pred: dict[tuple[int, int], np.ndarray] = {}
        self.num_ignored = 0

    def update(self, frame: int, truth: FrameTruth, pred_id: np.ndarray, pred_xz_m: np.ndarray,
               ignore_pred: np.ndarray | None = None, optional_pred: np.ndarray | None = None) -> None:
        """ignore_pred: (P,) bool, predictions that are neither true nor false positives;
        optional_pred: (P,) bool, predictions that count only where they match ground
        truth (e.g. those of another class): an optimal assignment of the predictions to
        the ground truth within the gate, preferring the other predictions, keeps those
        it assigns and ignores the rest."""
        pred_id = np.asarray(pred_id, np.int64)
        pred_xz = np.asarray(pred_xz_m, np.float64).reshape(-1, 2)
        if len(np.unique(pred_id)) != len(pred_id):
            raise BevappsError(f"frame {frame}: duplicate predicted track ids {pred_id.tolist()}")
        keep = np.ones(len(pred_id), bool) if ignore_pred is None else ~np.asarray(ignore_pred, bool)
        if optional_pred is not None and np.any(optional := np.asarray(optional_pred, bool) & keep):
            keep &= ~optional | self._matches_truth(pred_xz, optional & keep, keep, truth)
        if len(truth.ignore_xz_m) and keep.any():
            keep &= ~self._on_ignored(pred_xz, truth)
        self.num_ignored += int((~keep).sum())
        pred_id, pred_xz = pred_id[keep], pred_xz[keep]
        d = _pairwise(truth.gt_xz_m, pred_xz)
        d = np.where(d <= self.gate_m, d, np.nan)
        self.acc.update(truth.gt_id.tolist(), pred_id.tolist(), d, frameid=frame)
        for i, g in zip(truth.gt_id.tolist(), truth.gt_xz_m):
            self._gt[(frame, i)] = g
        for i, p in zip(pred_id.tolist(), pred_xz):
            self._pred[(frame, i)] = p

    def _matches_truth(self, pred_xz: np.ndarray, optional: np.ndarray, candidate: np.ndarray,
                       truth: FrameTruth) -> np.ndarray:
        """(P,) bool: the optional predictions that an optimal assignment of the candidate
        predictions to the ground truth (gated; an optional one costs one gate more, so a
        regular prediction wins a tie) gives a ground-truth object."""
        out = np.zeros(len(pred_xz), bool)
        rows = np.flatnonzero(candidate)
        if len(truth.gt_xz_m) == 0 or len(rows) == 0:
            return out
        d = _pairwise(pred_xz[rows], truth.gt_xz_m)
        cost = np.where(d <= self.gate_m, d + np.where(optional[rows], self.gate_m, 0.0)[:, None], 1e6)
        p, _ = linear_sum_assignment(cost)
        p = p[cost[p, _] < 1e6]
        out[rows[p]] = True
        return out & optional

    def _on_ignored(self, pred_xz: np.ndarray, truth: FrameTruth) -> np.ndarray:
        """Predictions that an optimal assignment to ground truth ∪ ignored gives to an ignored object,
        or that lie within the gate of an ignored object and match no ground truth."""
        targets = np.concatenate([truth.gt_xz_m, truth.ignore_xz_m])
        d = _pairwise(pred_xz, targets)
        cost = np.where(d <= self.gate_m, d, 1e6)
        p, t = linear_sum_assignment(cost)
        ok = cost[p, t] < 1e6
        to_gt = np.zeros(len(pred_xz), bool)
        to_gt[p[ok & (t < len(truth.gt_xz_m))]] = True
        near_ignored = (_pairwise(pred_xz, truth.ignore_xz_m) <= self.gate_m).any(axis=1)
        if truth.ignore_size_lw_m is not None:
            d = pred_xz[:, None, :] - truth.ignore_xz_m[None, :, :]
            cos, sin = np.cos(truth.ignore_yaw_rad), np.sin(truth.ignore_yaw_rad)
            along = d[..., 0] * cos - d[..., 1] * sin
            across = d[..., 0] * sin + d[..., 1] * cos
            half = truth.ignore_size_lw_m / 2 + truth.footprint_margin_m
            near_ignored |= ((np.abs(along) <= half[:, 0]) & (np.abs(across) <= half[:, 1])).any(axis=1)
        return near_ignored & ~to_gt

    def frame_counts(self, num_frames: int) -> dict[str, np.ndarray]:
        """Per-frame event counts, (num_frames,) int each: ``matches`` (switches included),
        ``false_positives``, ``misses``, ``switches``."""
        ev = self.acc.mot_events
        frames = np.asarray(ev.index.get_level_values(0), np.int64)
        out = {}
        for name, types in (("matches", ["MATCH", "SWITCH"]), ("false_positives", ["FP"]), ("misses", ["MISS"]),
                            ("switches", ["SWITCH"])):
            sel = ev.Type.isin(types).to_numpy()
            out[name] = np.bincount(frames[sel], minlength=num_frames)[:num_frames]
        return out

    def errors(self) -> np.ndarray:
        """(M, 2) signed ``(x, z)`` errors prediction − truth of every matched pair, metres."""
        ev = self.acc.mot_events
        ev = ev[ev.Type.isin(["MATCH", "SWITCH"])]
        out = [self._pred[(f, int(h))] - self._gt[(f, int(o))] for (f, _), o, h in zip(ev.index, ev.OId, ev.HId)]
        return np.asarray(out).reshape(-1, 2)


def summarise(accumulators: dict[str, MotAccumulator]) -> dict[str, dict[str, float]]:
    """Per-sequence and ``"overall"`` metrics: MOTA, MOTP (m), IDF1, ID switches, FP, FN, and
    MonoLayout's mean absolute error in z, in x and mean L2 over matched pairs (m)."""
    names = list(accumulators)
    mh = mm.metrics.create()
    summary = mh.compute_many([accumulators[n].acc for n in names], metrics=_METRICS, names=names,
                              generate_overall=len(names) > 1)
    out: dict[str, dict[str, float]] = {}
    for row_name, row in summary.iterrows():
        key = "overall" if row_name == "OVERALL" else str(row_name)
        errs = (np.concatenate([a.errors() for a in accumulators.values()]) if key == "overall"
                else accumulators[key].errors())
        if len(names) == 1:
            key = names[0]
        out[key] = {
            "MOTA": float(row.mota),
            "MOTP_m": float(row.motp) if np.isfinite(row.motp) else float("nan"),
            "IDF1": float(row.idf1),
            "IDSW": int(row.num_switches),
            "FP": int(row.num_false_positives),
            "FN": int(row.num_misses),
            "GT": int(row.num_objects),
            "matches": int(row.num_matches),
            "mean_err_z_m": float(np.abs(errs[:, 1]).mean()) if len(errs) else float("nan"),
            "mean_err_x_m": float(np.abs(errs[:, 0]).mean()) if len(errs) else float("nan"),
            "mean_l2_m": float(np.linalg.norm(errs, axis=1).mean()) if len(errs) else float("nan"),
        }
    if len(names) == 1:
        out["overall"] = dict(out[names[0]])
    return out
