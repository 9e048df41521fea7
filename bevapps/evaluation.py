"""The tracking evaluation protocol on KITTI (BEV centre distance, motmetrics).

Ground truth: ``Car`` objects whose ``(x, z)`` lies in x ∈ [−20, 20], z ∈ [0, 40] m (bounds
inclusive). ``Van`` and ``Truck`` are ignored: a prediction on one (within 2 m of its
centre, or on its footprint grown by 0.3 m) that matches no car is neither a true nor a
false positive, as in the KITTI devkit; so is a prediction whose ground point projects
into a ``DontCare`` image region (those have no 3D position). Predictions outside the
region are dropped. Matches are gated at 2 m.
"""

from __future__ import annotations

import numpy as np

from bevapps.kitti import Calibration, KittiObjects
from tracking.metrics import FrameTruth, MotAccumulator

__all__ = ["ROI_X_M", "ROI_Z_M", "accumulate_sequence", "in_roi"]

ROI_X_M = (-20.0, 20.0)
ROI_Z_M = (0.0, 40.0)
IGNORED_TYPES = ("Van", "Truck")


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
    """Score one sequence's results against its labels with the protocol above."""
    acc = MotAccumulator(gate_m)
    gt_frames = labels.split_by_frame(num_frames)
    results = results[results.frame < num_frames]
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
