"""KITTI calibration files: the projection matrices and the rigid transforms between IMU, Velodyne
and the rectified camera (:class:`Calibration`)."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bevcore.errors import InputFormatError
from bevcore.files import read_text, text_lines

__all__ = ["Calibration", "read_calibration"]

# canonical name → (accepted spellings, number of values)
_CALIB_KEYS = {
    "P0": (("P0",), 12),
    "P1": (("P1",), 12),
    "P2": (("P2",), 12),
    "P3": (("P3",), 12),
    "R0_rect": (("R0_rect", "R_rect"), 9),
    "Tr_velo_to_cam": (("Tr_velo_to_cam", "Tr_velo_cam"), 12),
    "Tr_imu_to_velo": (("Tr_imu_to_velo", "Tr_imu_velo"), 12),
}


def _to_homogeneous(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


@dataclass(frozen=True, eq=False)
class Calibration:
    """KITTI calibration of one sequence.

    P0…P3: (3, 4) rectified projection matrices (P2 = left colour camera, ``image_02``);
    R0_rect: (3, 3); Tr_velo_to_cam, Tr_imu_to_velo: (3, 4) rigid transforms.
    """

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray

    @property
    def rect_T_imu(self) -> np.ndarray:
        """(4, 4) transform from the IMU frame to the rectified reference camera frame."""
        return _to_homogeneous(self.R0_rect) @ _to_homogeneous(self.Tr_velo_to_cam) @ _to_homogeneous(self.Tr_imu_to_velo)

    @property
    def rect_T_velo(self) -> np.ndarray:
        """(4, 4) transform from Velodyne to the rectified reference camera frame."""
        return _to_homogeneous(self.R0_rect) @ _to_homogeneous(self.Tr_velo_to_cam)

    def project_to_image(self, xyz_m: np.ndarray, camera: int = 2) -> np.ndarray:
        """Pixel coordinates of rectified-camera points, via the projection matrix ``P{camera}``.

        Args:
            xyz_m: (..., 3) float points in the rectified camera frame, metres (z > 0 in front).
            camera: which projection matrix, 0 … 3 (2 = the left colour camera).

        Returns:
            (..., 2) float64 ``(u, v)`` pixel coordinates.

        Raises:
            AttributeError: ``camera`` names no ``P{camera}`` field.
        """
        P = getattr(self, f"P{camera}")
        xyz = np.asarray(xyz_m, dtype=np.float64)
        h = xyz @ P[:, :3].T + P[:, 3]
        return h[..., :2] / h[..., 2:3]


def read_calibration(path: str | os.PathLike) -> Calibration:
    """Read a KITTI calibration file, accepting both key spellings.

    ``R0_rect:``/``R_rect``, ``Tr_velo_to_cam:``/``Tr_velo_cam``, ``Tr_imu_to_velo:``/
    ``Tr_imu_velo`` (with or without the colon).

    Args:
        path: the calibration file.

    Returns:
        The :class:`Calibration` (P0…P3 (3, 4), R0_rect (3, 3), the rigid transforms (3, 4)).

    Raises:
        InputFormatError: naming the file and line of a missing key, a wrong number of values or
            a value that is not a finite number; naming the file, a projection matrix without
            positive focal lengths or a rotation part that is not a rotation.
    """
    path = Path(path)
    text = read_text(path, "calibration file", encoding="ascii")
    alias = {spelling: canon for canon, (spellings, _) in _CALIB_KEYS.items() for spelling in spellings}
    found: dict[str, np.ndarray] = {}
    keys_seen = []
    for i, line in text_lines(text, path):
        parts = line.split()
        if not parts:
            continue
        key = parts[0].rstrip(":")
        keys_seen.append(key)
        if key not in alias:
            continue  # other keys (e.g. S_02, K_02 of the raw calibration) are not needed
        canon = alias[key]
        n = _CALIB_KEYS[canon][1]
        if len(parts) - 1 != n:
            raise InputFormatError(f"{key} must have {n} values, found {len(parts) - 1}", path, i)
        try:
            values = np.array(parts[1:], dtype=np.float64)
        except ValueError:
            bad = next(p for p in parts[1:] if not _is_float(p))
            raise InputFormatError(f"{key}: value {bad!r} is not a number", path, i) from None
        if not np.isfinite(values).all():
            raise InputFormatError(f"{key}: values must be finite", path, i)
        found[canon] = values.reshape(3, 3) if n == 9 else values.reshape(3, 4)
    missing = [k for k in _CALIB_KEYS if k not in found]
    if missing:
        spellings = ", ".join("/".join(_CALIB_KEYS[k][0]) for k in missing)
        raise InputFormatError(f"missing calibration keys {spellings}; {_describe_keys(keys_seen)}", path)
    _check_physical(found, path)
    return Calibration(**found)


def _check_physical(found: dict[str, np.ndarray], path: Path) -> None:
    """Refuse matrices that no camera rig has: a projection with a focal length or a depth row that
    is not positive (an all-zero P2 projects every point to NaN), a rotation that is not one."""
    for key in ("P0", "P1", "P2", "P3"):
        p = found[key]
        if not (p[0, 0] > 0 and p[1, 1] > 0 and p[2, 2] > 0):
            raise InputFormatError(f"{key} is no camera projection: expected positive focal lengths "
                                   f"(P[0,0] {p[0, 0]:g}, P[1,1] {p[1, 1]:g}) and P[2,2] > 0 ({p[2, 2]:g})", path)
    for key in ("R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        r = found[key][:, :3]
        err = float(np.abs(r @ r.T - np.eye(3)).max())
        if err > 1e-2 or np.linalg.det(r) <= 0:
            raise InputFormatError(f"{key}: its 3 × 3 part is not a rotation (|R Rᵀ − I| up to {err:.3g}, "
                                   f"det {np.linalg.det(r):.3g}); expected a rigid transform", path)


_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,31}")


def _describe_keys(keys: list[str], limit: int = 8) -> str:
    """``"keys found: P0, P1, Tr"`` for the message: distinct key-like names only, at most ``limit``,
    so that a file of junk gives a short line rather than its contents."""
    names = list(dict.fromkeys(k for k in keys if _KEY.fullmatch(k)))
    junk = len(keys) - sum(1 for k in keys if _KEY.fullmatch(k))
    text = "keys found: " + (", ".join(names[:limit]) or "none")
    if len(names) > limit:
        text += f" … ({len(names) - limit} more)"
    if junk:
        text += f"; {junk} line(s) do not start with a KEY: name (not a calibration file?)"
    return text


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
