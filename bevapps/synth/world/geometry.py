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
    """(M, 2) polyline → (M', 2) points every ``ds_m`` of arc length (first and last kept)."""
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
    """Unit tangents (M, 2) of a polyline (M, 2) (central differences)."""
    d = np.gradient(points, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def right_normal(d: np.ndarray) -> np.ndarray:
    """Right-hand normal of directions (..., 2) in (x, z): (dx, dz) → (dz, −dx)."""
    return np.stack([d[..., 1], -d[..., 0]], axis=-1)


def heading_to_rotation_y(direction_xz: np.ndarray) -> np.ndarray:
    """KITTI rotation_y of a length axis pointing along ``direction_xz`` (..., 2)."""
    d = np.asarray(direction_xz, dtype=np.float64)
    return np.arctan2(-d[..., 1], d[..., 0])


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles (radians) wrapped into [−π, π)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def project_s(points: np.ndarray, xz: np.ndarray) -> float:
    """Arc length (resampled polyline ``points``) of the vertex nearest to ``xz``."""
    return float(np.argmin(np.hypot(*(points - xz).T))) * ROUTE_DS_M
