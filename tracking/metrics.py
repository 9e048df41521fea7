"""CLEAR-MOT and identity metrics on the ground plane (motmetrics, centre distance).

A frame is given as ground-truth ids and centres, the objects to ignore (those of a
neighbouring class, e.g. vans and trucks when cars are scored), and the predicted ids and
centres. Distances are Euclidean in metres, gated at ``gate_m``.

Which predictions are neither true nor false positives follows the KITTI devkit's order
(``evaluate_tracking.py``): **first** one optimal assignment of all predictions to the
ground truth and the ignored objects together, **then** the ignore rules for what it
leaves. A prediction assigned to an ignored object is ignored; an unassigned one is
ignored when it is of another type than the class scored, lies in a ``DontCare`` region,
or lies on an ignored object (within the gate of its centre, or on its footprint); every
other prediction is scored by motmetrics. A prediction on a labelled car inside a
``DontCare`` region is therefore a true positive, not dropped before matching.

The same kept predictions feed HOTA (:mod:`tracking.hota`), with the similarity
``1 − d / Z`` and ``Z = 2 · gate_m`` (4 m at the 2 m gate), so that alpha = 0.5 is the gate.
"""

from __future__ import annotations

from dataclasses import dataclass

import motmetrics as mm
import numpy as np
from scipy.optimize import linear_sum_assignment

from bevcore.errors import BevappsError
from tracking.hota import HotaAccumulator, combine_counts

__all__ = ["FrameTruth", "MotAccumulator", "ignored_predictions", "summarise"]

_METRICS = ["mota", "motp", "idf1", "num_switches", "num_false_positives", "num_misses", "num_objects",
            "num_matches", "num_unique_objects", "mostly_tracked", "mostly_lost"]
_UNMATCHED = 1e6  # the cost of a pair beyond the gate


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """One frame's ground truth.

    gt_id: (G,) int track ids of the objects of the class scored; gt_xz_m: (G, 2) their
    ground centres (m). ignore_xz_m: (I, 2) centres of the objects to ignore (m) and,
    optionally, their footprints ignore_size_lw_m (I, 2) (length, width, m) and
    ignore_yaw_rad (I,): an unassigned prediction on a footprint grown by
    ``footprint_margin_m`` (m) is ignored too.
    """

    gt_id: np.ndarray
    gt_xz_m: np.ndarray
    ignore_xz_m: np.ndarray
    ignore_size_lw_m: np.ndarray | None = None
    ignore_yaw_rad: np.ndarray | None = None
    footprint_margin_m: float = 0.3


def _pairwise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1) if len(a) and len(b) else np.zeros((len(a), len(b)))


def ignored_predictions(pred_xz_m: np.ndarray, truth: FrameTruth, gate_m: float,
                        dontcare_pred: np.ndarray | None = None,
                        optional_pred: np.ndarray | None = None) -> np.ndarray:
    """Which predictions are neither true nor false positives, in the devkit's order.

    Args:
        pred_xz_m: (P, 2) predicted ground centres, m.
        truth: the frame's ground truth and ignored objects.
        gate_m: the largest centre distance of a pair, m.
        dontcare_pred: (P,) bool, predictions that lie in a ``DontCare`` region.
        optional_pred: (P,) bool, predictions of another type than the class scored.

    Returns:
        (P,) bool: True for a prediction that one optimal assignment (minimum total
        distance among the largest number of pairs within the gate) of every prediction to
        ground truth ∪ ignored objects gives an ignored object, or that it leaves
        unassigned while it is optional, in a ``DontCare`` region, within the gate of an
        ignored centre or on an ignored footprint. A prediction assigned to ground truth
        is never ignored, whatever its type or region.
    """
    pred_xz = np.asarray(pred_xz_m, np.float64).reshape(-1, 2)
    num_pred, num_gt = len(pred_xz), len(truth.gt_xz_m)
    assigned = np.full(num_pred, -1, np.int64)  # target per prediction: ground truth, then ignored objects
    targets = np.concatenate([np.asarray(truth.gt_xz_m, np.float64).reshape(-1, 2),
                              np.asarray(truth.ignore_xz_m, np.float64).reshape(-1, 2)])
    if num_pred and len(targets):
        d = _pairwise(pred_xz, targets)
        cost = np.where(d <= gate_m, d, _UNMATCHED)
        p, t = linear_sum_assignment(cost)
        ok = cost[p, t] < _UNMATCHED
        assigned[p[ok]] = t[ok]
    unassigned = assigned < 0
    rule = np.zeros(num_pred, bool)
    for flags in (dontcare_pred, optional_pred):
        if flags is not None:
            rule |= np.asarray(flags, bool).reshape(num_pred)
    if len(truth.ignore_xz_m) and unassigned.any():
        rule |= _on_ignored(pred_xz, truth, gate_m)
    return (assigned >= num_gt) | (unassigned & rule)


def _on_ignored(pred_xz: np.ndarray, truth: FrameTruth, gate_m: float) -> np.ndarray:
    """(P,) bool: predictions within the gate of an ignored centre or on an ignored
    footprint grown by the truth's margin."""
    near = (_pairwise(pred_xz, truth.ignore_xz_m) <= gate_m).any(axis=1)
    if truth.ignore_size_lw_m is not None:
        d = pred_xz[:, None, :] - truth.ignore_xz_m[None, :, :]
        cos, sin = np.cos(truth.ignore_yaw_rad), np.sin(truth.ignore_yaw_rad)
        along = d[..., 0] * cos - d[..., 1] * sin
        across = d[..., 0] * sin + d[..., 1] * cos
        half = truth.ignore_size_lw_m / 2 + truth.footprint_margin_m
        near |= ((np.abs(along) <= half[:, 0]) & (np.abs(across) <= half[:, 1])).any(axis=1)
    return near


class MotAccumulator:
    """Accumulate one sequence's frames; :meth:`errors` gives the per-axis errors of matches.

    The predictions it keeps also go to ``hota``, a :class:`~tracking.hota.HotaAccumulator`
    whose similarity reaches 0 at twice the gate.

    Args:
        gate_m: the largest centre distance of a match, m (positive).

    Raises:
        BevappsError: a gate that is not positive.
    """

    def __init__(self, gate_m: float = 2.0):
        if gate_m <= 0:
            raise BevappsError(f"gate_m must be positive, got {gate_m}")
        self.gate_m = gate_m
        self.acc = mm.MOTAccumulator(auto_id=False)
        self.hota = HotaAccumulator(2 * gate_m)
        self._gt: dict[tuple[int, int], np.ndarray] = {}
        self._pred: dict[tuple[int, int], np.ndarray] = {}
        self.num_ignored = 0

    def update(self, frame: int, truth: FrameTruth, pred_id: np.ndarray, pred_xz_m: np.ndarray,
               dontcare_pred: np.ndarray | None = None, optional_pred: np.ndarray | None = None) -> None:
        """Score one frame.

        Args:
            frame: the frame number (increasing).
            truth: its ground truth and ignored objects.
            pred_id: (P,) int predicted track ids, unique in the frame.
            pred_xz_m: (P, 2) predicted ground centres, m.
            dontcare_pred: (P,) bool, predictions in a ``DontCare`` region: ignored unless
                the assignment gives them ground truth (see :func:`ignored_predictions`).
            optional_pred: (P,) bool, predictions of another type than the class scored:
                they count only where the assignment gives them ground truth.

        Raises:
            BevappsError: duplicate predicted ids in the frame.
        """
        pred_id = np.asarray(pred_id, np.int64)
        pred_xz = np.asarray(pred_xz_m, np.float64).reshape(-1, 2)
        if len(np.unique(pred_id)) != len(pred_id):
            raise BevappsError(f"frame {frame}: duplicate predicted track ids {pred_id.tolist()}")
        keep = ~ignored_predictions(pred_xz, truth, self.gate_m, dontcare_pred, optional_pred)
        self.num_ignored += int((~keep).sum())
        pred_id, pred_xz = pred_id[keep], pred_xz[keep]
        d = _pairwise(truth.gt_xz_m, pred_xz)
        d = np.where(d <= self.gate_m, d, np.nan)
        self.acc.update(truth.gt_id.tolist(), pred_id.tolist(), d, frameid=frame)
        self.hota.update(truth.gt_id, truth.gt_xz_m, pred_id, pred_xz)
        for i, g in zip(truth.gt_id.tolist(), truth.gt_xz_m):
            self._gt[(frame, i)] = g
        for i, p in zip(pred_id.tolist(), pred_xz):
            self._pred[(frame, i)] = p

    def frame_counts(self, num_frames: int) -> dict[str, np.ndarray]:
        """Per-frame event counts of the accumulated frames.

        Args:
            num_frames: T, the frames 0 … T−1 counted (events of later frames are dropped).

        Returns:
            ``matches`` (switches included), ``false_positives``, ``misses``, ``switches``:
            each a (T,) int64 array of counts per frame.
        """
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
    """Per-sequence and overall metrics of accumulated sequences.

    Args:
        accumulators: ``{name: MotAccumulator}``, one per sequence.

    Returns:
        ``{name: row}`` and ``"overall"``: MOTA, MOTP_m (mean matched distance, m), IDF1,
        HOTA, DetA, AssA, LocA (:mod:`tracking.hota`; overall from the sequences' summed
        counts, as TrackEval combines them), IDSW, FP, FN, GT, matches, and MonoLayout's
        mean absolute error in z and in x and mean L2 over matched pairs (``mean_err_z_m``, ``mean_err_x_m``, ``mean_l2_m``, m).
    """
    names = list(accumulators)
    mh = mm.metrics.create()
    summary = mh.compute_many([accumulators[n].acc for n in names], metrics=_METRICS, names=names,
                              generate_overall=len(names) > 1)
    hota = {n: accumulators[n].hota.counts() for n in names}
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
            **(combine_counts(hota.values()) if key == "overall" else hota[key]).result().as_row(),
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
