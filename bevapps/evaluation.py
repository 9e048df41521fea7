"""The tracking evaluation protocol on KITTI (BEV centre distance, motmetrics).

Ground truth: ``Car`` objects whose ``(x, z)`` lies in x ∈ [−20, 20], z ∈ [0, 40] m (bounds
inclusive). ``Van`` and ``Truck`` are ignored: a prediction on one (within 2 m of its
centre, or on its footprint grown by 0.3 m) that matches no car is neither a true nor a
false positive, as in the KITTI devkit; so is a prediction whose ground point projects
into a ``DontCare`` image region (those have no 3D position). Predictions outside the
region are dropped. Matches are gated at 2 m.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import math

from bevapps.kitti import Calibration, KittiObjects, KittiTracking, read_labels
from layout.errors import BevappsError, InputFormatError
from tracking.metrics import FrameTruth, MotAccumulator, summarise

__all__ = [
    "ROI_X_M",
    "ROI_Z_M",
    "accumulate_sequence",
    "evaluate_sequences",
    "format_table",
    "in_roi",
    "read_results_dir",
]

ROI_X_M = (-20.0, 20.0)
ROI_Z_M = (0.0, 40.0)
IGNORED_TYPES = ("Van", "Truck")


def check_gate(gate_m: float) -> float:
    """The match gate must be a positive, finite number of metres."""
    if isinstance(gate_m, bool) or not isinstance(gate_m, (int, float)) or not math.isfinite(gate_m) or gate_m <= 0:
        raise BevappsError(f"gate_m must be a positive finite distance in metres, got {gate_m!r}")
    return float(gate_m)


def in_roi(xz_m: np.ndarray) -> np.ndarray:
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


def accumulate_sequence(
    labels: KittiObjects,
    results: KittiObjects,
    num_frames: int,
    calib: Calibration | None = None,
    gate_m: float = 2.0,
) -> MotAccumulator:
    """Score one sequence's results against its labels with the protocol above.

    Both must lie in frames ``0 … num_frames−1`` (read them with the sequence's length, see
    :func:`read_results_dir`, to have the offending line named); ``gate_m`` must be a positive
    finite distance."""
    check_gate(gate_m)
    for name, objs in (("ground truth", labels), ("results", results)):
        late = (objs.frame < 0) | (objs.frame >= num_frames)
        if late.any():
            raise BevappsError(f"{name}: frame {int(objs.frame[late][0])} is outside the sequence's "
                               f"{num_frames} frames")
    acc = MotAccumulator(gate_m)
    gt_frames = labels.split_by_frame(num_frames)
    pred_frames = results.split_by_frame(num_frames)
    for t in range(num_frames):
        gt, pred = gt_frames[t], pred_frames[t]
        cars = gt[(gt.type == "Car") & in_roi(gt.centre_xz_m)]
        ignored = gt[np.isin(gt.type, IGNORED_TYPES)]
        pred = pred[in_roi(pred.centre_xz_m)]
        truth = FrameTruth(cars.track_id, cars.centre_xz_m, ignored.centre_xz_m, ignored.size_lw_m, ignored.rotation_y_rad)
        dontcare = gt[gt.type == "DontCare"]
        acc.update(t, truth, pred.track_id, pred.centre_xz_m, ignore_pred=_in_dontcare(pred, dontcare, calib))
    return acc


def evaluate_sequences(
    dataset: KittiTracking,
    results: dict[str, KittiObjects],
    gate_m: float = 2.0,
    accumulators: dict[str, MotAccumulator] | None = None,
) -> dict[str, dict[str, float]]:
    """Score results per sequence (``{seq: objects}``) against the dataset's labels; per
    sequence and ``"overall"`` rows of :func:`tracking.metrics.summarise`. Pass a dict as
    ``accumulators`` to get each sequence's :class:`MotAccumulator` back (per-frame events)."""
    check_gate(gate_m)
    accs = {
        seq: accumulate_sequence(dataset.labels(seq), objs, dataset.num_frames(seq), dataset.calibration(seq), gate_m)
        for seq, objs in results.items()
    }
    if accumulators is not None:
        accumulators.update(accs)
    return summarise(accs)


def read_results_dir(results_dir: str | Path, seqs: list[str] | None = None,
                     dataset: KittiTracking | None = None) -> dict[str, KittiObjects]:
    """``DIR/NNNN.txt`` KITTI tracking results → ``{seq: objects}``; every requested
    sequence must have a file (an empty file means no predictions). With ``dataset``, every
    frame must lie inside the sequence's length as ``track`` takes it
    (:meth:`KittiTracking.length`), else the error names the line."""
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
    ("IDSW", "IDSW", "{:d}"),
    ("FP", "FP", "{:d}"),
    ("FN", "FN", "{:d}"),
    ("GT", "GT", "{:d}"),
    ("mean_err_z_m", "err_z[m]", "{:.3f}"),
    ("mean_err_x_m", "err_x[m]", "{:.3f}"),
    ("mean_l2_m", "L2[m]", "{:.3f}"),
)


def format_table(metrics: dict[str, dict[str, float]]) -> str:
    """A fixed-width text table of :func:`evaluate_sequences`' rows (sequences, then overall)."""
    header = f"{'seq':>8s} " + " ".join(f"{title:>9s}" for _, title, _ in TABLE_COLUMNS)
    lines = [header]
    for name, row in metrics.items():
        cells = []
        for key, _, fmt in TABLE_COLUMNS:
            v = row[key]
            cells.append(f"{'nan' if isinstance(v, float) and v != v else fmt.format(v):>9s}")
        lines.append(f"{name:>8s} " + " ".join(cells))
    return "\n".join(lines)
