"""Offline RTS smoothing of finished tracks (tracking.smoothing): hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from tracking import SmoothingConfig, ground_to_world, smooth_centres, world_to_ground

CONFIG = SmoothingConfig(enabled=True, process_noise=2.0, measurement_noise_m=0.4)


def _driving_poses(n: int, turn_rad: float = 0.02, step_m: float = 1.0) -> np.ndarray:
    """(n, 4, 4) ``frame0_T_cam``: the camera drives ``step_m`` forward per frame while turning."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    heading, position = 0.0, np.zeros(3)
    for t in range(n):
        c, s = np.cos(heading), np.sin(heading)
        poses[t, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        poses[t, :3, 3] = position
        position = position + step_m * poses[t, :3, 2]
        heading += turn_rad
    return poses


def _seen_from(world_xz: np.ndarray, poses: np.ndarray, height_m: float = 1.65) -> np.ndarray:
    """Camera-frame ``(x, z)`` of world ground points ``(x, ?, z)`` (their y on the road)."""
    out = []
    for (x, z), pose in zip(world_xz, poses):
        y = pose[1, 3] + height_m  # a level camera: the road lies height_m below it
        cam = pose[:3, :3].T @ (np.array([x, y, z]) - pose[:3, 3])
        out.append(cam[[0, 2]])
    return np.asarray(out)


def test_a_parked_car_seen_from_a_turning_camera_is_kept_exactly_with_poses():
    """Noise-free blobs of a car standing still in the world: its camera-frame centres curve as the
    camera turns past it. In the world frame all measurements agree, so the smoother returns them
    exactly; in the camera frame (no poses) the constant-velocity model cuts the curve."""
    poses = _driving_poses(20)
    seen = _seen_from(np.tile([3.0, 30.0], (20, 1)), poses)
    frame, tid = np.arange(20), np.ones(20, np.int64)
    with_poses = smooth_centres(frame, tid, seen, CONFIG, poses=poses)
    np.testing.assert_allclose(with_poses, seen, atol=1e-9)
    without = smooth_centres(frame, tid, seen, CONFIG)
    assert np.abs(without - seen).max() > 0.05


def test_noise_on_a_straight_drive_is_more_than_halved():
    """A car at 8 m/s along z, blob centres with 0.4 m noise (seeded): the smoothed centres lie
    closer to the truth, by more than half in RMS; the noise-free track is kept (the smoother starts
    diffuse, with no at-rest prior to pull its first centres)."""
    rng = np.random.default_rng(7)
    t = np.arange(40)
    truth = np.column_stack([np.full(40, -2.0), 10.0 + 0.8 * t])
    noisy = truth + rng.normal(0, 0.4, truth.shape)
    frame, tid = t, np.zeros(40, np.int64)
    smoothed = smooth_centres(frame, tid, noisy, CONFIG)
    rms = lambda e: float(np.sqrt((e**2).sum(1).mean()))  # noqa: E731
    assert rms(smoothed - truth) < 0.5 * rms(noisy - truth)
    assert rms(smooth_centres(frame, tid, truth, CONFIG) - truth) < 1e-3


def test_tracks_are_smoothed_apart_gaps_are_predicted_through_and_short_tracks_kept():
    """Two interleaved tracks, one with a three-frame gap, one of two rows: rows stay in place,
    each track is smoothed on its own, the two-row track is returned as it was."""
    frame = np.array([0, 0, 1, 1, 2, 6, 7, 8])
    tid = np.array([1, 2, 1, 2, 1, 1, 1, 1])
    centre = np.array([[0.0, 10.0], [5.0, 20.0], [0.0, 10.5], [5.0, 20.5], [0.0, 11.0],
                       [0.0, 13.0], [0.0, 13.5], [0.0, 14.0]])
    out = smooth_centres(frame, tid, centre, CONFIG)
    np.testing.assert_array_equal(out[tid == 2], centre[tid == 2])
    np.testing.assert_allclose(out[tid == 1], centre[tid == 1], atol=0.05)  # on a line at 5 m/s, gap and all


def test_a_track_that_starts_late_is_smoothed_as_the_same_track_from_frame_0():
    """The same blobs and camera motion, five frames later in the sequence: the same centres."""
    rng = np.random.default_rng(11)
    poses = _driving_poses(25)
    seen = _seen_from(np.tile([-4.0, 25.0], (20, 1)), poses[:20]) + rng.normal(0, 0.3, (20, 2))
    tid = np.full(20, 3)
    early = smooth_centres(np.arange(20), tid, seen, CONFIG, poses=poses[:20])
    late_poses = np.concatenate([np.tile(np.eye(4), (5, 1, 1)), poses[:20]])
    late = smooth_centres(np.arange(5, 25), tid, seen, CONFIG, poses=late_poses)
    np.testing.assert_allclose(late, early, atol=1e-9)


def test_ground_points_go_to_the_world_at_the_camera_height():
    """A camera pitched down by 0.1 rad, 2 m up a slope: the ground point (x, 1.65, z) of its frame
    lands at R (x, 1.65, z) + t, worked by hand, and comes back to (x, z)."""
    c, s = np.cos(0.1), np.sin(0.1)
    pose = np.eye(4)
    pose[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    pose[:3, 3] = [0.5, -2.0, 7.0]
    world = ground_to_world(np.array([[3.0, 20.0]]), pose[None], 1.65)
    np.testing.assert_allclose(world[0], [3.5, -2.0 + 1.65 * c - 20 * s, 7.0 + 1.65 * s + 20 * c])
    np.testing.assert_allclose(world_to_ground(world, pose[None]), [[3.0, 20.0]])
    np.testing.assert_allclose(world_to_ground(world, pose), [[3.0, 20.0]])  # one pose for all points


def test_bad_inputs_are_refused_with_what_was_expected():
    with pytest.raises(BevappsError, match="two rows in frame 1"):
        smooth_centres(np.array([0, 1, 1]), np.zeros(3, np.int64), np.zeros((3, 2)), CONFIG)
    with pytest.raises(BevappsError, match="track 4 has two rows in frame 0"):  # also in a track too short to smooth
        smooth_centres(np.array([0, 0]), np.array([4, 4]), np.zeros((2, 2)), CONFIG)
    with pytest.raises(BevappsError, match="do not cover frames"):
        smooth_centres(np.arange(5), np.zeros(5, np.int64), np.zeros((5, 2)), CONFIG, poses=np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(BevappsError, match=r"must be \(N,\), \(N,\) and \(N, 2\)"):
        smooth_centres(np.arange(3), np.zeros(3, np.int64), np.zeros((3, 3)), CONFIG)
    with pytest.raises(BevappsError, match="must be positive"):
        SmoothingConfig(enabled=True, measurement_noise_m=0.0)
    assert smooth_centres(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), CONFIG).shape == (0, 2)
