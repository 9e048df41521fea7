"""Plane geometry of the synthetic world: polylines resampled by arc length, tangents, normals and
KITTI headings, all in the ground-plane ``(x, z)`` frame, metres (docs/synthetic.md)."""

from __future__ import annotations

import math

import numpy as np

from bevcore.errors import BevappsError

__all__ = ["ROUTE_DS_M", "heading_to_rotation_y", "project_s", "resample_polyline", "right_normal", "tangents",
           "wrap_angle"]

ROUTE_DS_M = 0.5  # spacing of every resampled polyline (centrelines, lanes, routes), metres


def resample_polyline(points_xz_m: np.ndarray, ds_m: float = ROUTE_DS_M) -> np.ndarray:
    """(M, 2) polyline → (M', 2) points every ``ds_m`` of arc length (first and last kept).

    Repeated points are dropped first. The last point is the end of the polyline; the step
    before it may be shorter than ``ds_m``.

    Args:
        points_xz_m: (M, 2) vertices ``(x, z)``, metres.
        ds_m: the spacing along the arc, metres.

    Returns:
        (M', 2) float64 points ``(x, z)``, metres, M' >= 2.

    Raises:
        BevappsError: fewer than two distinct points.
    """
    p = np.asarray(points_xz_m, dtype=np.float64)
    seg = np.hypot(*np.diff(p, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) < 2:
        raise BevappsError(f"a polyline needs two distinct points, got {len(p)}")
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    n = max(2, int(math.floor(s[-1] / ds_m)) + 1)
    t = np.minimum(np.arange(n) * ds_m, s[-1])
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents of a polyline (central differences, one-sided at the ends).

    Args:
        points: (M, 2) vertices ``(x, z)``, metres (M >= 2).

    Returns:
        (M, 2) unit vectors along the polyline.
    """
    d = np.gradient(points, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def right_normal(d: np.ndarray) -> np.ndarray:
    """Right-hand normal of directions in (x, z): (dx, dz) → (dz, −dx).

    Args:
        d: (..., 2) directions ``(dx, dz)``.

    Returns:
        (..., 2) the directions turned a quarter turn to the right (same length).
    """
    return np.stack([d[..., 1], -d[..., 0]], axis=-1)


def heading_to_rotation_y(direction_xz: np.ndarray) -> np.ndarray:
    """KITTI rotation_y of a length axis pointing along ``direction_xz``.

    Args:
        direction_xz: (..., 2) directions ``(dx, dz)`` in the ground plane (any length).

    Returns:
        (...) ``atan2(−dz, dx)``, radians in [−π, π].
    """
    d = np.asarray(direction_xz, dtype=np.float64)
    return np.arctan2(-d[..., 1], d[..., 0])


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into [−π, π).

    Args:
        a: angles, radians (any shape).

    Returns:
        The same shape, radians in [−π, π).
    """
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def project_s(points: np.ndarray, xz: np.ndarray) -> float:
    """Arc length along a resampled polyline of its vertex nearest to ``xz``.

    Args:
        points: (M, 2) polyline resampled every :data:`ROUTE_DS_M` (``(x, z)``, metres).
        xz: (2,) the point ``(x, z)``, metres.

    Returns:
        The arc length of that vertex, metres (a multiple of :data:`ROUTE_DS_M`).
    """
    return float(np.argmin(np.hypot(*(points - xz).T))) * ROUTE_DS_M
