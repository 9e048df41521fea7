"""The tracking evaluation protocol on KITTI (BEV centre distance, motmetrics).

One vehicle class is scored at a time (``Car`` by default), in the KITTI devkit's order
(``evaluate_tracking.py``): ground truth = the objects of that class whose ``(x, z)`` lies
in x ∈ [−20, 20], z ∈ [0, 40] m (bounds inclusive); the other vehicle classes (``Van`` and
``Truck`` for ``Car``) are ignored objects. Predictions outside the region are dropped.
Per frame, **first** one optimal assignment (centre distance, gated at 2 m) of every
prediction to the ground truth and the ignored objects together; **then** a prediction
assigned to an ignored object is neither a true nor a false positive, and so is an
unassigned one that is typed as another class, that lies on an ignored object (within
the gate of its centre, or on its footprint grown by 0.3 m), or whose ground point
projects into a ``DontCare`` image region (those have no 3D position). A prediction
assigned to an object of the class counts whatever its vehicle type or region (a true
positive, or an identity switch); a prediction typed as no vehicle (``Pedestrian`` …) is
dropped first; see :func:`tracking.metrics.ignored_predictions`. HOTA, DetA,
AssA and LocA score the same kept predictions in BEV, similarity ``1 − d / Z`` with
``Z`` = twice the gate (:mod:`tracking.hota`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from bevapps.kitti import Calibration, KittiObjects, read_labels
from bevapps.sequence_source import SequenceSource
from bevcore.errors import BevappsError, InputFormatError
from tracking.classes import VEHICLE_CLASSES
from tracking.metrics import FrameTruth, MotAccumulator, summarise

__all__ = [
    "ROI_X_M",
    "ROI_Z_M",
    "accumulate_sequence",
    "class_confusion",
    "format_confusion",
    "evaluate_sequences",
    "format_table",
    "in_roi",
    "read_results_dir",
]

ROI_X_M = (-20.0, 20.0)
ROI_Z_M = (0.0, 40.0)
VEHICLE_TYPES = VEHICLE_CLASSES  # Car, Van, Truck: each can be scored; the others are then ignored


def check_gate(gate_m: float) -> float:
    """The match gate must be a positive, finite number of metres.

    Args:
        gate_m: the centre-distance gate, metres (``int`` or ``float``, not ``bool``).

    Returns:
        ``gate_m`` as a ``float``.

    Raises:
        BevappsError: ``gate_m`` is not a number, not finite, or <= 0.
    """
    if isinstance(gate_m, bool) or not isinstance(gate_m, (int, float)) or not math.isfinite(gate_m) or gate_m <= 0:
        raise BevappsError(f"gate_m must be a positive finite distance in metres, got {gate_m!r}")
    return float(gate_m)


def in_roi(xz_m: np.ndarray) -> np.ndarray:
    """Which ``(x, z)`` points lie in the scored region, x ∈ [−20, 20], z ∈ [0, 40] m (inclusive).

    Args:
        xz_m: (K, 2) float positions ``(x, z)`` in the camera frame, metres.

    Returns:
        (K,) bool, True inside the region.
    """
    x, z = xz_m[:, 0], xz_m[:, 1]
    return (x >= ROI_X_M[0]) & (x <= ROI_X_M[1]) & (z >= ROI_Z_M[0]) & (z <= ROI_Z_M[1])


def _in_dontcare(pred: KittiObjects, dontcare: KittiObjects, calib: Calibration | None) -> np.ndarray:
    if calib is None or len(dontcare) == 0 or len(pred) == 0:
        return np.zeros(len(pred), bool)
    uv = calib.project_to_image(pred.location_xyz_m)
    b = dontcare.bbox_xyxy_px
    inside = (uv[:, None, 0] >= b[None, :, 0]) & (uv[:, None, 0] <= b[None, :, 2])
    inside &= (uv[:, None, 1] >= b[None, :, 1]) & (uv[:, None, 1] <= b[None, :, 3])
    return inside.any(axis=1)


def _check_class(vehicle_class: str) -> str:
    if vehicle_class not in VEHICLE_TYPES:
        raise BevappsError(f"unknown class {vehicle_class!r} to score; valid: {', '.join(VEHICLE_TYPES)}")
    return vehicle_class


def accumulate_sequence(
    labels: KittiObjects,
    results: KittiObjects,
    num_frames: int,
    calib: Calibration | None = None,
    gate_m: float = 2.0,
    vehicle_class: str = "Car",
) -> MotAccumulator:
    """Score one sequence's results for one vehicle class with the protocol above.

    Args:
        labels: the sequence's ground truth (all types, ``DontCare`` included).
        results: the predictions, as KITTI tracking objects with track ids.
        num_frames: the sequence's length; both ``labels`` and ``results`` must lie in frames
            ``0 … num_frames−1`` (read them with the sequence's length, see
            :func:`read_results_dir`, to have the offending line named).
        calib: the sequence's calibration, to drop predictions in ``DontCare`` image regions;
            None to skip that rule.
        gate_m: match gate on the BEV centre distance, metres (positive, finite).
        vehicle_class: the class scored, one of ``Car``, ``Van``, ``Truck``; the other two are
            ignored objects.

    Returns:
        The sequence's :class:`~tracking.metrics.MotAccumulator` (per-frame events).

    Raises:
        BevappsError: a bad ``gate_m``, an unknown ``vehicle_class``, or a frame of ``labels``
            or ``results`` outside ``0 … num_frames−1``.
    """
    check_gate(gate_m)
    _check_class(vehicle_class)
    for name, objs in (("ground truth", labels), ("results", results)):
        late = (objs.frame < 0) | (objs.frame >= num_frames)
        if late.any():
            raise BevappsError(f"{name}: frame {int(objs.frame[late][0])} is outside the sequence's "
                               f"{num_frames} frames")
    others = [c for c in VEHICLE_TYPES if c != vehicle_class]
    acc = MotAccumulator(gate_m)
    gt_frames = labels.split_by_frame(num_frames)
    pred_frames = results.split_by_frame(num_frames)
    for t in range(num_frames):
        gt, pred = gt_frames[t], pred_frames[t]
        objects = gt[(gt.type == vehicle_class) & in_roi(gt.centre_xz_m)]
        ignored = gt[np.isin(gt.type, others)]
        # a prediction typed as no vehicle (Pedestrian, Cyclist, …) is no candidate for a vehicle class,
        # as the devkit loads only the scored class's results
        pred = pred[in_roi(pred.centre_xz_m) & np.isin(pred.type, VEHICLE_TYPES)]
        truth = FrameTruth(objects.track_id, objects.centre_xz_m, ignored.centre_xz_m, ignored.size_lw_m,
                           ignored.rotation_y_rad)
        dontcare = gt[gt.type == "DontCare"]
        acc.update(t, truth, pred.track_id, pred.centre_xz_m, dontcare_pred=_in_dontcare(pred, dontcare, calib),
                   optional_pred=pred.type != vehicle_class)
    return acc


def class_confusion(dataset: SequenceSource, results: dict[str, KittiObjects],
                    gate_m: float = 2.0) -> dict[str, dict[str, int]]:
    """Boxes by labelled class × predicted type, over the sequences of ``results``.

    Per frame, an optimal assignment of the predictions to the labelled vehicles (Car, Van,
    Truck; both in the region), centres within ``gate_m``. Predictions in frames past the
    sequence's length are dropped.

    Args:
        dataset: the dataset whose labels are the ground truth.
        results: ``{seq: objects}`` predictions per sequence id.
        gate_m: match gate on the BEV centre distance, metres.

    Returns:
        ``{label: {type: count}}`` over Car, Van, Truck and ``"none"``: the label ``"none"``
        counts the predictions that match no vehicle, the type ``"none"`` the vehicles no
        prediction matches (and predictions of a non-vehicle type).
    """
    rows = list(VEHICLE_TYPES) + ["none"]
    out = {r: dict.fromkeys(rows, 0) for r in rows}
    for seq, objs in results.items():
        n = dataset.num_frames(seq)
        gt_frames = dataset.labels(seq).split_by_frame(n)
        pred_frames = objs[objs.frame < n].split_by_frame(n)
        for gt, pred in zip(gt_frames, pred_frames):
            gt = gt[np.isin(gt.type, VEHICLE_TYPES) & in_roi(gt.centre_xz_m)]
            pred = pred[in_roi(pred.centre_xz_m)]
            matched_g, matched_p = np.zeros(len(gt), bool), np.zeros(len(pred), bool)
            if len(gt) and len(pred):
                d = np.linalg.norm(gt.centre_xz_m[:, None] - pred.centre_xz_m[None], axis=-1)
                g, p = linear_sum_assignment(np.where(d <= gate_m, d, 1e6))
                ok = d[g, p] <= gate_m
                for i, j in zip(g[ok].tolist(), p[ok].tolist()):
                    out[str(gt.type[i])][_type_column(pred.type[j])] += 1
                matched_g[g[ok]], matched_p[p[ok]] = True, True
            for typ in gt.type[~matched_g].tolist():
                out[typ]["none"] += 1
            for typ in pred.type[~matched_p].tolist():
                out["none"][_type_column(typ)] += 1
    return out


def _type_column(typ: str) -> str:
    return typ if typ in VEHICLE_TYPES else "none"


def format_confusion(confusion: dict[str, dict[str, int]]) -> str:
    """The table of :func:`class_confusion`: rows = labelled class, columns = predicted type.

    Args:
        confusion: ``{label: {type: count}}`` as :func:`class_confusion` returns it (not empty).

    Returns:
        The fixed-width table under a ``label \\ type`` header, no trailing newline.
    """
    cols = list(next(iter(confusion.values())))
    corner = "label \\ type"
    lines = [f"{corner:>12s} " + " ".join(f"{c:>7s}" for c in cols)]
    for label, row in confusion.items():
        lines.append(f"{label:>12s} " + " ".join(f"{row[c]:7d}" for c in cols))
    return "\n".join(lines)


def evaluate_sequences(
    dataset: SequenceSource,
    results: dict[str, KittiObjects],
    gate_m: float = 2.0,
    accumulators: dict[str, MotAccumulator] | None = None,
    vehicle_class: str = "Car",
) -> dict[str, dict[str, float]]:
    """Score results per sequence against the dataset's labels for one vehicle class.

    Args:
        dataset: the dataset whose labels, lengths and calibrations score the results.
        results: ``{seq: objects}`` predictions per sequence id.
        gate_m: match gate on the BEV centre distance, metres (positive, finite).
        accumulators: a dict to receive each sequence's :class:`MotAccumulator` (per-frame
            events), keyed by sequence id; None to not return them.
        vehicle_class: the class scored, one of ``Car``, ``Van``, ``Truck``.

    Returns:
        Per sequence and ``"overall"``, the rows of :func:`tracking.metrics.summarise` (MOTA,
        MOTP_m, IDF1, HOTA, DetA, AssA, LocA, IDSW, FP, FN, GT, errors in metres …).

    Raises:
        BevappsError: a bad ``gate_m``, an unknown ``vehicle_class``, or results outside a
            sequence's frames (see :func:`accumulate_sequence`).
    """
    check_gate(gate_m)
    _check_class(vehicle_class)
    accs = {
        seq: accumulate_sequence(dataset.labels(seq), objs, dataset.num_frames(seq), dataset.calibration(seq), gate_m,
                                 vehicle_class)
        for seq, objs in results.items()
    }
    if accumulators is not None:
        accumulators.update(accs)
    return summarise(accs)


def read_results_dir(results_dir: str | Path, seqs: list[str] | None = None,
                     dataset: SequenceSource | None = None) -> dict[str, KittiObjects]:
    """Read ``DIR/NNNN.txt`` KITTI tracking results into ``{seq: objects}``.

    Every requested sequence must have a file (an empty file means no predictions).

    Args:
        results_dir: the folder of ``NNNN.txt`` files.
        seqs: the sequence ids to read; None for every ``NNNN.txt`` found.
        dataset: when given, every frame must lie inside the sequence's length as ``track``
            takes it (its ``length``), else the error names the line.

    Returns:
        ``{seq: objects}`` in the order of ``seqs`` (sorted when found).

    Raises:
        InputFormatError: the folder does not exist, holds no results files (``seqs`` None), a
            requested sequence has no file, or a file has a bad line (or a frame outside the
            sequence with ``dataset``).
    """
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise InputFormatError("results folder not found", results_dir)
    found = sorted(p.stem for p in results_dir.glob("[0-9][0-9][0-9][0-9].txt"))
    if seqs is None:
        seqs = found
        if not seqs:
            raise InputFormatError("no NNNN.txt results files", results_dir)
    missing = [s for s in seqs if s not in found]
    if missing:
        raise InputFormatError(
            f"no results for sequence(s) {', '.join(missing)}; found: {', '.join(found) or 'none'}", results_dir
        )
    return {s: read_labels(results_dir / f"{s}.txt", *(dataset.length(s) if dataset is not None else ()))
            for s in seqs}


TABLE_COLUMNS = (
    ("MOTA", "MOTA", "{:.4f}"),
    ("MOTP_m", "MOTP[m]", "{:.3f}"),
    ("IDF1", "IDF1", "{:.4f}"),
    ("HOTA", "HOTA", "{:.4f}"),
    ("DetA", "DetA", "{:.4f}"),
    ("AssA", "AssA", "{:.4f}"),
    ("LocA", "LocA", "{:.4f}"),
    ("IDSW", "IDSW", "{:d}"),
    ("FP", "FP", "{:d}"),
    ("FN", "FN", "{:d}"),
    ("GT", "GT", "{:d}"),
    ("mean_err_z_m", "err_z[m]", "{:.3f}"),
    ("mean_err_x_m", "err_x[m]", "{:.3f}"),
    ("mean_l2_m", "L2[m]", "{:.3f}"),
)


def format_table(metrics: dict[str, dict[str, float]]) -> str:
    """A fixed-width text table of :func:`evaluate_sequences`' rows (sequences, then overall).

    Args:
        metrics: ``{name: row}``; each row must hold the keys of ``TABLE_COLUMNS`` (MOTA,
            MOTP_m, IDF1, HOTA, DetA, AssA, LocA, IDSW, FP, FN, GT, mean_err_z_m, mean_err_x_m,
            mean_l2_m).

    Returns:
        One line per row under a header (NaN printed as ``nan``), no trailing newline.

    Raises:
        KeyError: a row lacks one of the columns.
    """
    header = f"{'seq':>8s} " + " ".join(f"{title:>9s}" for _, title, _ in TABLE_COLUMNS)
    lines = [header]
    for name, row in metrics.items():
        cells = []
        for key, _, fmt in TABLE_COLUMNS:
            v = row[key]
            cells.append(f"{'nan' if isinstance(v, float) and v != v else fmt.format(v):>9s}")
        lines.append(f"{name:>8s} " + " ".join(cells))
    return "\n".join(lines)
