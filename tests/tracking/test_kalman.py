"""The stacked constant-velocity Kalman filter against filterpy's equations (the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import predict as kalman_predict
from filterpy.kalman import update as kalman_update

from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import rasterise_boxes
from tracking.blobs import extract_blobs
from tracking.kalman import ConstantVelocityModel, check_rigid_motion, ground_rotation
from tracking.tracker import PRESETS, BlobTracker


def _yaw(angle: float) -> np.ndarray:
    """(4, 4) camera motion: a turn about the camera's y axis and a step forward."""
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [0.05, 0.0, -1.2]
    return T


def test_stacked_filter_equals_filterpy_over_a_random_sequence():
    """Eight tracks, 60 seeded random steps: ego motion, predict, and an update for a random
    subset; states and full covariances agree with filterpy track by track."""
    rng = np.random.default_rng(13)
    model = ConstantVelocityModel(dt_s=0.1, process_noise=4.0, measurement_noise_m=0.15)
    F, Q, H, R = model.F, model.Q, model.H, model.R
    start = rng.uniform(-15, 15, (8, 2))
    rows = model.initial(start)
    ref = [(np.array([x, z, 0.0, 0.0]), np.diag([0.15**2, 0.15**2, 100.0, 100.0])) for x, z in start]
    for step in range(60):
        R_xz, offset = ground_rotation(_yaw(rng.normal(0, 0.03)), 1.65)
        rows = model.predict(rows, R_xz, offset)
        J = np.zeros((4, 4))
        J[:2, :2], J[2:, 2:] = R_xz, R_xz
        c = np.concatenate([offset, [0.0, 0.0]])
        ref = [kalman_predict(J @ x + c, J @ P @ J.T, F, Q) for x, P in ref]
        seen = rng.random(8) < 0.7
        z = rows[seen, :2] + rng.normal(0, 0.3, (int(seen.sum()), 2))
        sub = rows[seen]
        model.update(sub, z)
        rows[seen] = sub
        for i, zi in zip(np.flatnonzero(seen), z):
            ref[i] = kalman_update(ref[i][0], ref[i][1], zi, R, H)
        np.testing.assert_allclose(rows[:, :4], np.stack([x for x, _ in ref]), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(model.full_covariance(rows[:, 4:7]), np.stack([P for _, P in ref]),
                                   rtol=1e-9, atol=1e-12)
    assert step == 59


def test_the_tracker_runs_the_same_filter():
    """A car driving 0.8 m a frame across the grid, the ego turning and driving: the tracker's
    state equals filterpy fed with the blob centres the tracker was given."""
    grid = BevGrid()
    cfg = PRESETS["default"]
    tracker = BlobTracker(cfg, grid)
    rng = np.random.default_rng(5)
    x = P = None
    for t in range(25):
        centre = np.array([[-10.0 + 0.8 * t, 20.0 + 0.1 * t]])
        occ = rasterise_boxes(centre, np.array([[4.2, 1.8]]), np.array([0.0]), grid, values=np.ones(1)).occupancy
        dets = extract_blobs(occ, grid, cfg.blobs, frame=t)
        pose = _yaw(rng.normal(0, 0.02)) if t else None
        tracker.update(dets, pose)
        z = dets.centre_xz_m[0]
        if t == 0:
            x, P = np.array([z[0], z[1], 0.0, 0.0]), np.diag([0.15**2, 0.15**2, 100.0, 100.0])
            continue
        R_xz, offset = ground_rotation(pose, cfg.camera_height_m)
        J = np.zeros((4, 4))
        J[:2, :2], J[2:, 2:] = R_xz, R_xz
        x, P = kalman_predict(J @ x + np.concatenate([offset, [0, 0]]), J @ P @ J.T, tracker.motion_model.F,
                              tracker.motion_model.Q)
        x, P = kalman_update(x, P, z, tracker.motion_model.R, tracker.motion_model.H)
    (state, cov), = tracker.kalman_states().values()
    np.testing.assert_allclose(state, x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cov, P, rtol=1e-9, atol=1e-12)


def test_the_rigid_motion_check_on_floats_agrees_with_the_matrix_definition():
    rng = np.random.default_rng(3)
    for _ in range(20):  # random rotations and translations pass, and come back as their rows
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        rot = q * np.sign(np.diag(r))
        rot = rot if np.linalg.det(rot) > 0 else -rot
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot, rng.normal(0, 5, 3)
        assert check_rigid_motion(m) == m.tolist()
    bad = {"scale": np.diag([1.002, 1.0, 1.0, 1.0]), "reflection": np.diag([-1.0, 1.0, 1.0, 1.0]),
           "last row": np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.01, 1.0]])}
    for m in bad.values():
        with pytest.raises(BevappsError, match="must be a rigid transform"):
            check_rigid_motion(m)
    assert check_rigid_motion(np.diag([1.0004, 1.0, 1.0, 1.0])) is not None  # |RᵀR − I| 8e-4: within 1e-3
    for value in (np.nan, np.inf):
        m = np.eye(4)
        m[1, 3] = value
        with pytest.raises(BevappsError, match="got non-finite values"):
            check_rigid_motion(m, "pose")
    with pytest.raises(BevappsError, match=r"got shape \(3, 4\)"):
        check_rigid_motion(np.eye(4)[:3])
