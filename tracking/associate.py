"""Association strategies: match tracks to detections from an IoU matrix.

Every strategy has the signature ``(iou (T, D), sigma_iou) -> (track_idx (M,), det_idx (M,))``
and is looked up by name in :data:`ASSOCIATIONS`; an unknown name raises an error listing
the valid ones.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from bevcore.errors import BevappsError

__all__ = ["ASSOCIATIONS", "distance_assign", "get_association", "greedy_iou", "hungarian_iou", "mask_iou",
           "no_association"]

Association = Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]]
_TINY = np.finfo(float).tiny


def mask_iou(track_cells: np.ndarray, track_index: np.ndarray, num_tracks: int, label_image: np.ndarray,
             num_dets: int, det_area: np.ndarray | None = None, track_area: np.ndarray | None = None) -> np.ndarray:
    """IoU of track masks with the detections of a label image, by counting.

    One ``np.bincount`` over (track, label) pairs; no per-pair mask loops. Cells off the grid
    overlap nothing.

    Args:
        track_cells: (P, 2) int ``(row, col)`` cells of all tracks' (predicted) masks, possibly
            off the grid.
        track_index: (P,) int which track (0 … num_tracks − 1) each cell belongs to.
        num_tracks: number of tracks T.
        label_image: (N, N) int32 label image, detection k at value k + 1, background 0.
        num_dets: number of detections D.
        det_area: (D,) cells of each detection, when the caller has them; else counted from
            ``label_image``.
        track_area: (T,) cells of each track mask, when the caller has them; else counted from
            ``track_index``.

    Returns:
        (T, D) float64 IoU; zeros where the union is empty, and a (T, D) zero array when
        either count is 0.
    """
    if num_tracks == 0 or num_dets == 0:
        return np.zeros((num_tracks, num_dets))
    n = label_image.shape[0]
    if det_area is None:
        det_area = np.bincount(label_image.reshape(-1), minlength=num_dets + 1)[1 : num_dets + 1]
    if track_area is None:
        track_area = np.bincount(track_index, minlength=num_tracks)
    r, c = track_cells[:, 0], track_cells[:, 1]
    if 0 <= track_cells.min() and track_cells.max() < n:
        det = label_image[r, c]
    else:  # cells shifted off the grid overlap nothing
        on = (r >= 0) & (r < n) & (c >= 0) & (c < n)
        det = np.zeros(len(r), np.int32)
        det[on] = label_image[r[on], c[on]]
    joint = np.bincount(track_index * (num_dets + 1) + det, minlength=num_tracks * (num_dets + 1))
    inter = joint.reshape(num_tracks, num_dets + 1)[:, 1:].astype(np.float64)
    union = track_area[:, None] + det_area[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def greedy_iou(iou: np.ndarray, sigma_iou: float) -> tuple[np.ndarray, np.ndarray]:
    """The IoU tracker's association: repeatedly take the highest remaining IoU ≥ sigma_iou.

    Args:
        iou: (T, D) IoU of tracks with detections.
        sigma_iou: the smallest IoU of a match (at least the smallest positive float).

    Returns:
        ``(track_idx (M,), det_idx (M,))`` int64 of the matched pairs.
    """
    t_idx, d_idx = np.nonzero(iou >= max(sigma_iou, np.finfo(float).tiny))
    if len(t_idx) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(np.unique(t_idx)) == len(t_idx) and len(np.unique(d_idx)) == len(d_idx):
        return t_idx.astype(np.int64), d_idx.astype(np.int64)  # no conflicts: every candidate is taken
    order = np.argsort(-iou[t_idx, d_idx], kind="stable")
    used_t, used_d = set(), set()
    out_t, out_d = [], []
    for t, d in zip(t_idx[order].tolist(), d_idx[order].tolist()):
        if t in used_t or d in used_d:
            continue
        used_t.add(t)
        used_d.add(d)
        out_t.append(t)
        out_d.append(d)
    return np.asarray(out_t, np.int64), np.asarray(out_d, np.int64)


def hungarian_iou(iou: np.ndarray, sigma_iou: float) -> tuple[np.ndarray, np.ndarray]:
    """The assignment maximising the total IoU of the pairs that reach ``sigma_iou``.

    scipy's ``linear_sum_assignment`` on the gated matrix. When no track and no detection has
    two candidates, the candidates are that assignment and scipy is not called.

    Args:
        iou: (T, D) float IoU of tracks with detections.
        sigma_iou: the smallest IoU of a match (at least the smallest positive float).

    Returns:
        ``(track_idx (M,), det_idx (M,))`` int64 of the matched pairs.
    """
    if iou.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    candidate = iou >= max(sigma_iou, _TINY)
    t, d = candidate.nonzero()
    # no track and no detection with two candidates (a handful of pairs: Python sets are cheaper
    # than array tests)
    t_list, d_list = t.tolist(), d.tolist()
    if len(set(t_list)) == len(t_list) and len(set(d_list)) == len(d_list):
        return t.astype(np.int64, copy=False), d.astype(np.int64, copy=False)
    t, d = linear_sum_assignment(np.where(candidate, -iou, 0.0))
    ok = candidate[t, d]
    return t[ok].astype(np.int64), d[ok].astype(np.int64)


def distance_assign(a_xz_m: np.ndarray, b_xz_m: np.ndarray, gate_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Minimum total distance assignment between points, pairs at most ``gate_m`` apart.

    Args:
        a_xz_m: (A, 2) points, m.
        b_xz_m: (B, 2) points, m.
        gate_m: the largest distance of a pair, m.

    Returns:
        ``(a_idx (M,), b_idx (M,))`` int64 (scipy's ``linear_sum_assignment`` on the gated
        distances).
    """
    if len(a_xz_m) == 0 or len(b_xz_m) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    diff = a_xz_m[:, None, :] - b_xz_m[None, :, :]
    dist = np.sqrt((diff * diff).sum(axis=2))
    near = dist <= gate_m
    if not near.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rows, cols = linear_sum_assignment(np.where(near, dist, 1e9))
    ok = near[rows, cols]
    return rows[ok].astype(np.int64), cols[ok].astype(np.int64)


def no_association(iou: np.ndarray, sigma_iou: float) -> tuple[np.ndarray, np.ndarray]:
    """The "no association" baseline: nothing matches, every detection starts a new track.

    Args:
        iou: (T, D) float IoU of tracks with detections (unused).
        sigma_iou: the smallest IoU of a match (unused).

    Returns:
        ``(track_idx (0,), det_idx (0,))`` empty int64 arrays.
    """
    return np.zeros(0, np.int64), np.zeros(0, np.int64)


ASSOCIATIONS: dict[str, Association] = {
    "greedy-iou": greedy_iou,
    "hungarian-iou": hungarian_iou,
    "none": no_association,
}


def get_association(name: str) -> Association:
    """The strategy of :data:`ASSOCIATIONS` called ``name``.

    Args:
        name: ``"greedy-iou"``, ``"hungarian-iou"`` or ``"none"``.

    Returns:
        The association function ``(iou (T, D), sigma_iou) -> (track_idx (M,), det_idx (M,))``.

    Raises:
        BevappsError: an unknown name (the message lists the valid ones).
    """
    try:
        return ASSOCIATIONS[name]
    except KeyError:
        raise BevappsError(f"unknown association {name!r}; valid: {', '.join(ASSOCIATIONS)}") from None
