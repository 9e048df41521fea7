"""Offline smoothing of finished tracks: a Rauch–Tung–Striebel smoother on the ground plane.

A blob's centre jitters from frame to frame by far more than a vehicle moves: the layout
network's footprints change shape (most along the viewing ray, with range). Once a sequence
is over, every track is known whole, so each reported centre can use the observations after
it as well as those before: a constant-velocity Kalman filter forward over the track's life
and the RTS smoother backward (filterpy's ``batch_filter`` and ``rts_smoother``, with
:class:`~tracking.kalman.ConstantVelocityModel`'s matrices). Frames where the track was not
seen are predicted through, not reported.

The smoother runs in the world frame of the sequence's ego poses (``frame0_T_cam``): a
parked car stands still there while the camera drives past it. Without poses it runs in the
camera frame, which is the tracker's own assumption when it has no ego motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from bevcore.constants import KITTI_CAMERA_HEIGHT_M
from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges
from tracking.kalman import ConstantVelocityModel, ground_to_world, world_to_ground

__all__ = ["SmoothingConfig", "smooth_centres"]

# The diffuse start of every track (position m, speed m/s standard deviations): unlike the
# online filter's at-rest start, it pulls neither the first centres nor the speed.
_DIFFUSE_M, _DIFFUSE_M_S = 100.0, 100.0


@dataclass(frozen=True)
class SmoothingConfig:
    """enabled: smooth the written track centres; process_noise: the constant-velocity model's
    white-noise acceleration (m²/s³); measurement_noise_m: the standard deviation of a blob
    centre about the vehicle's true centre (m). Only their ratio moves the smoothed centres
    much: a larger ``process_noise`` or a smaller ``measurement_noise_m`` follows the blobs
    more closely."""

    enabled: bool = False
    process_noise: float = 2.0
    measurement_noise_m: float = 0.4

    def __post_init__(self) -> None:
        if not (self.process_noise > 0 and self.measurement_noise_m > 0):
            raise BevappsError(f"smoothing: process_noise ({self.process_noise}) and measurement_noise_m "
                               f"({self.measurement_noise_m}) must be positive")
        check_ranges("SmoothingConfig", self, {"process_noise": (1e-6, 1e4, "m²/s³"),
                                               "measurement_noise_m": (1e-4, 100.0, "m")})

    def model(self, frame_rate_hz: float) -> ConstantVelocityModel:
        """The constant-velocity model of these settings at one frame per ``1 / frame_rate_hz`` s.

        Args:
            frame_rate_hz: the sequence's frame rate, Hz.

        Returns:
            The :class:`ConstantVelocityModel` (the smoother starts each track diffuse, not with
            the model's initial covariance).
        """
        return ConstantVelocityModel(dt_s=1.0 / frame_rate_hz, process_noise=self.process_noise,
                                     measurement_noise_m=self.measurement_noise_m)


def _smooth_one(frames: np.ndarray, xz: np.ndarray, model: ConstantVelocityModel) -> np.ndarray:
    """RTS-smoothed (n, 2) positions of one track seen at sorted, distinct ``frames``."""
    span = np.arange(frames[0], frames[-1] + 1)
    seen = dict(zip(frames.tolist(), xz))
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F, kf.Q, kf.H, kf.R = model.F, model.Q, model.H, model.R
    kf.x = np.array([xz[0, 0], xz[0, 1], 0.0, 0.0])
    kf.P = np.diag([_DIFFUSE_M**2] * 2 + [_DIFFUSE_M_S**2] * 2)  # no prior: the blobs alone decide
    means, covs, _, _ = kf.batch_filter([seen.get(t) for t in span.tolist()])
    smoothed, _, _, _ = kf.rts_smoother(means, covs)
    return smoothed[frames - span[0], :2]


def smooth_centres(
    frame: np.ndarray,
    track_id: np.ndarray,
    centre_xz_m: np.ndarray,
    config: SmoothingConfig,
    frame_rate_hz: float = 10.0,
    poses: np.ndarray | None = None,
    camera_height_m: float = KITTI_CAMERA_HEIGHT_M,
) -> np.ndarray:
    """Each track's centres, smoothed over its whole life (see the module docstring).

    Args:
        frame: (N,) int frame of each row.
        track_id: (N,) int track of each row; a track has at most one row per frame.
        centre_xz_m: (N, 2) float ``(x, z)`` centres in each frame's camera frame, metres.
        config: the smoother's noise settings (``enabled`` is not looked at).
        frame_rate_hz: the sequence's frame rate, Hz.
        poses: (T, 4, 4) ``frame0_T_cam`` rigid poses covering every frame, metres; None to
            smooth in the camera frame.
        camera_height_m: the camera's height above the road, metres (the ground points' ``y``).

    Returns:
        (N, 2) float64 smoothed ``(x, z)`` in each row's camera frame, metres, row for row.
        Tracks of fewer than three rows are returned unchanged.

    Raises:
        BevappsError: mismatched shapes, a track with two rows in one frame, or poses that do
            not cover every frame.
    """
    frame, track_id = np.asarray(frame, np.int64), np.asarray(track_id, np.int64)
    centre = np.asarray(centre_xz_m, np.float64)
    if centre.shape != (len(frame), 2) or track_id.shape != frame.shape:
        raise BevappsError(f"smooth_centres: frame {frame.shape}, track_id {track_id.shape} and "
                           f"centre_xz_m {centre.shape} must be (N,), (N,) and (N, 2)")
    out = centre.copy()
    if len(frame) == 0:
        return out
    if poses is not None:
        poses = np.asarray(poses, np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) <= frame.max() or frame.min() < 0:
            raise BevappsError(f"smooth_centres: poses of shape {poses.shape} do not cover frames "
                               f"{frame.min()}…{frame.max()}")
        world = ground_to_world(centre, poses[frame], camera_height_m)
        points = world[:, [0, 2]]
    else:
        points = centre
    model = config.model(frame_rate_hz)
    order = np.lexsort((frame, track_id))
    same = (np.diff(track_id[order]) == 0) & (np.diff(frame[order]) == 0)
    if same.any():
        i = order[np.flatnonzero(same)[0]]
        raise BevappsError(f"smooth_centres: track {track_id[i]} has two rows in frame {frame[i]}")
    starts = np.flatnonzero(np.r_[True, np.diff(track_id[order]) != 0])
    for rows in np.split(order, starts[1:]):
        if len(rows) < 3:
            continue
        smoothed = _smooth_one(frame[rows], points[rows], model)
        if poses is None:
            out[rows] = smoothed
        else:
            w = world[rows].copy()
            w[:, 0], w[:, 2] = smoothed[:, 0], smoothed[:, 1]
            out[rows] = world_to_ground(w, poses[frame[rows]])
    return out
