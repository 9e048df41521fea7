"""Ego poses: ORB-SLAM3 pose files, OXTS (GPS/IMU) records and their conversion to camera poses
``world_T_cam`` (T, 4, 4), checked rigid."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from bevapps.kitti.calib import Calibration
from bevapps.kitti.parsing import (
    MAX_COORDINATE_M,
    POSE_ORTHONORMAL_TOL,
    format_values,
    numeric_columns,
    read_rows,
)
from bevcore.errors import InputFormatError

__all__ = ["camera_poses_from_imu", "check_rigid", "oxts_to_imu_poses", "read_orbslam_poses", "read_oxts"]


def read_orbslam_poses(path: str | os.PathLike) -> np.ndarray:
    """Read poses in the KITTI odometry format (12 values a line, row-major ``[R | t]``).

    Args:
        path: the pose file (one line per frame).

    Returns:
        (T, 4, 4) float64 ``frame0_T_cam``: the camera pose at frame k in the camera frame of
        frame 0 (``p_frame0 = T[k] @ p_framek``), metres.

    Raises:
        InputFormatError: naming the file and line of a wrong field count, a non-number, or a
            pose that is not rigid (:func:`check_rigid`); also for a file with no poses.
    """
    path = Path(path)
    rows, lines = read_rows(path, None, (12,))
    if not rows:
        raise InputFormatError("pose file has no poses", path)
    values = numeric_columns(path, rows, lines, list(range(12)), [f"T[{i // 4},{i % 4}]" for i in range(12)])
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = values.reshape(-1, 3, 4)
    check_rigid(poses, path, lines)
    return poses


def check_rigid(poses: np.ndarray, path: str | os.PathLike | None = None, lines: np.ndarray | None = None,
                tol: float = POSE_ORTHONORMAL_TOL) -> None:
    """(T, 4, 4) poses must be rigid.

    Args:
        poses: the poses.
        path: their file, for messages.
        lines: the 1-based line of each pose in ``path``, for messages.
        tol: tolerance of ``RᵀR = I`` and ``det R = 1``.

    Raises:
        InputFormatError: naming the first pose (its line where known) whose rotation is not
            orthonormal with determinant +1 within ``tol``, or whose translation is not finite
            within :data:`MAX_COORDINATE_M`.
    """
    R = poses[:, :3, :3]
    err = np.abs(np.einsum("tji,tjk->tik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = ~(err <= tol) | ~(np.abs(det - 1.0) <= tol) | ~(np.abs(poses[:, :3, 3]) <= MAX_COORDINATE_M).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        if not (err[k] <= tol and abs(det[k] - 1.0) <= tol):
            what = (f"rotation is not orthonormal (|RᵀR − I| up to {err[k]:.3g}, det {det[k]:.6g}; "
                    f"tolerance {tol:g}): not a rigid pose")
        else:
            what = f"translation {format_values(poses[k, :3, 3])} is more than {MAX_COORDINATE_M:g} m from the first frame"
        if lines is not None:
            raise InputFormatError(what, path, int(lines[k]))
        raise InputFormatError(f"pose {k}: {what}", path)


OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az",
    "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy",
    "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip

EARTH_RADIUS_M = 6378137.0


def read_oxts(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI OXTS file: one line a frame, 30 fields.

    Args:
        path: the OXTS file.

    Returns:
        (T, 30) float64, the fields of :data:`OXTS_FIELDS`.

    Raises:
        InputFormatError: naming the file and line of a wrong field count or a non-number.
    """
    path = Path(path)
    rows, lines = read_rows(path, None, (30,))
    if not rows:
        raise InputFormatError("OXTS file has no lines", path)
    values = numeric_columns(path, rows, lines, list(range(30)), list(OXTS_FIELDS))
    bad = (np.abs(values[:, 0]) > 90) | (np.abs(values[:, 1]) > 180) | (np.abs(values[:, 2]) > MAX_COORDINATE_M)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputFormatError(f"latitude/longitude/altitude {format_values(values[k, :3])} out of range", path, int(lines[k]))
    return values


def oxts_to_imu_poses(oxts: np.ndarray) -> np.ndarray:
    """IMU poses from OXTS packets, as the KITTI devkit's ``convertOxtsToPose`` computes them:
    Mercator projection with the scale of the first latitude, rotation
    ``Rz(yaw) · Ry(pitch) · Rx(roll)``, all poses expressed relative to the first.

    Args:
        oxts: (T, ≥6) packets (lat, lon in degrees, alt in metres, roll, pitch, yaw in radians).

    Returns:
        (T, 4, 4) ``imu0_T_imu`` (IMU frame: x forward, y left, z up), metres.
    """
    oxts = np.asarray(oxts, dtype=np.float64)
    lat, lon, alt, roll, pitch, yaw = (oxts[:, i] for i in range(6))
    scale = math.cos(math.radians(lat[0]))
    tx = scale * EARTH_RADIUS_M * np.radians(lon)
    ty = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    tz = alt

    def rot(axis: int, angle: np.ndarray) -> np.ndarray:
        c, s = np.cos(angle), np.sin(angle)
        m = np.tile(np.eye(3), (len(angle), 1, 1))
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        m[:, i, i], m[:, j, j] = c, c
        if axis == 1:  # rotation about y
            m[:, i, j], m[:, j, i] = s, -s
        else:
            m[:, i, j], m[:, j, i] = -s, s
        return m

    R = rot(2, yaw) @ rot(1, pitch) @ rot(0, roll)
    poses = np.tile(np.eye(4), (len(oxts), 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = np.stack([tx, ty, tz], axis=1)
    return np.linalg.inv(poses[0]) @ poses


def camera_poses_from_imu(imu0_T_imu: np.ndarray, calib: Calibration) -> np.ndarray:
    """Turn IMU poses into rectified-camera poses, the convention of :func:`read_orbslam_poses`,
    so either source can drive ego-motion compensation.

    Args:
        imu0_T_imu: (T, 4, 4) IMU poses relative to the first.
        calib: the sequence's calibration (``rect_T_imu``).

    Returns:
        (T, 4, 4) ``frame0_T_cam``, metres.
    """
    cam_T_imu = calib.rect_T_imu
    return cam_T_imu @ imu0_T_imu @ np.linalg.inv(cam_T_imu)
