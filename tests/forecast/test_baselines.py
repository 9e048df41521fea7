"""The baselines on hand-worked tracks: straight lines, a turn, a circle, a known noisy line."""

from __future__ import annotations

import numpy as np
import pytest

from forecast.baselines import (
    BASELINES,
    KalmanBaselineConfig,
    constant_turn_rate,
    constant_velocity,
    kalman_constant_velocity,
    least_squares_line,
    least_squares_velocity,
    run_baseline,
)
from bevcore.errors import BevappsError

T = np.arange(10.0)
STRAIGHT = np.stack([1 + 0.5 * T, 5 + 1.0 * T], -1)  # 0.5 m/frame right, 1 m/frame forward
STRAIGHT_FUTURE = np.stack([1 + 0.5 * (9 + np.arange(1, 31)), 5 + 1.0 * (9 + np.arange(1, 31))], -1)
# drives right along z = 10 at 1 m/frame for 6 frames, then turns and drives forward
TURN = np.array([[0, 10], [1, 10], [2, 10], [3, 10], [4, 10], [5, 10], [6, 10], [6, 11], [6, 12], [6, 13]], float)


def test_constant_velocity_straight_line_is_exact():
    np.testing.assert_allclose(constant_velocity(STRAIGHT, 30), STRAIGHT_FUTURE)


def test_constant_velocity_turn_uses_the_last_displacement_only():
    np.testing.assert_allclose(constant_velocity(TURN, 3), [[6, 14], [6, 15], [6, 16]])


def test_constant_velocity_batched_and_missing_frames():
    past = np.stack([STRAIGHT, TURN])
    out = constant_velocity(past, 30)
    assert out.shape == (2, 30, 2)
    np.testing.assert_allclose(out[0], STRAIGHT_FUTURE)
    # last frame missing: displacement of frames 7 → 8 (1 m forward), extrapolated from frame 8
    gap = TURN.copy()
    gap[-1] = np.nan
    np.testing.assert_allclose(constant_velocity(gap, 2), [[6, 14], [6, 15]])
    # frames 8 missing: velocity from frames 7 and 9, divided by the gap of 2 frames
    gap = TURN.copy()
    gap[8] = np.nan
    np.testing.assert_allclose(constant_velocity(gap, 1), [[6, 14]])
    # one observation: stands still; none: NaN
    one = np.full((10, 2), np.nan)
    one[4] = (2.0, 3.0)
    np.testing.assert_allclose(constant_velocity(one, 2), [[2, 3], [2, 3]])
    assert np.isnan(constant_velocity(np.full((10, 2), np.nan), 2)).all()


def test_kalman_straight_line_converges_to_the_truth():
    out = kalman_constant_velocity(STRAIGHT, 30)
    assert np.abs(out - STRAIGHT_FUTURE).max() < 0.05


def test_kalman_turn_is_a_straight_line_between_old_and_new_headings():
    out = kalman_constant_velocity(TURN, 30)
    step = np.diff(out, axis=0)
    np.testing.assert_allclose(step, np.broadcast_to(step[0], step.shape), atol=1e-9)  # constant velocity
    vx, vz = step[0]
    assert vx > 0 and vz > 0  # the filter lags: still partly heading right, already forward
    # its velocity lags the constant-velocity baseline's, so it ends off to the right
    assert out[-1, 0] > constant_velocity(TURN, 30)[-1, 0]


def test_kalman_skips_missing_observations():
    gap = STRAIGHT.copy()
    gap[[3, 6]] = np.nan
    assert np.abs(kalman_constant_velocity(gap, 30) - STRAIGHT_FUTURE).max() < 0.1


@pytest.mark.parametrize(("past", "steps", "message"), [
    (np.zeros((10, 3)), 5, "shape"),
    (np.zeros((2, 0, 2)), 5, "shape"),
    (STRAIGHT, 0, "positive integer"),
    (np.full((10, 2), np.inf), 5, "infinite"),
], ids=["three-columns", "no-frames", "zero-steps", "inf"])
@pytest.mark.parametrize("fn", [constant_velocity, kalman_constant_velocity, least_squares_velocity,
                                constant_turn_rate], ids=["cv", "kalman", "cv-ls", "ctrv"])
def test_bad_input(fn, past, steps, message):
    with pytest.raises(BevappsError, match=message):
        fn(past, steps)


def test_registry_and_config_errors():
    assert set(BASELINES) == {"cv-least-squares", "constant-velocity", "kalman-cv", "ctrv"}
    np.testing.assert_allclose(run_baseline("constant-velocity", STRAIGHT, 30), STRAIGHT_FUTURE)
    with pytest.raises(BevappsError, match="valid: cv-least-squares, constant-velocity, kalman-cv, ctrv"):
        run_baseline("linear", STRAIGHT)
    with pytest.raises(BevappsError, match="measurement_noise_m"):
        KalmanBaselineConfig(measurement_noise_m=0.0)


@pytest.mark.parametrize("fn", [least_squares_velocity, constant_turn_rate], ids=["cv-ls", "ctrv"])
def test_straight_line_is_exact(fn):
    np.testing.assert_allclose(fn(STRAIGHT, 30), STRAIGHT_FUTURE, atol=1e-9)


def test_least_squares_velocity_on_a_known_noisy_line():
    # x = 0.5 k, z = 2 + k with alternating ±0.1 m noise on z: the fit is worked by hand.
    k = np.arange(10.0)
    noise = 0.1 * (-1.0) ** k  # +0.1, −0.1, …; Σ(k − 4.5)·noise = 0.1 · Σ(−1)^k (k − 4.5) = −0.5
    past = np.stack([0.5 * k, 2 + k + noise], -1)
    p_end, v, n = least_squares_line(past)
    # slope correction = −0.5 / Σ(k − 4.5)² = −0.5 / 82.5; mean of the noise = 0
    np.testing.assert_allclose(v[0], [0.5, 1 - 0.5 / 82.5], atol=1e-12)
    np.testing.assert_allclose(p_end[0], [4.5, 2 + 9 - 4.5 * 0.5 / 82.5], atol=1e-12)
    assert n[0] == 10
    out = least_squares_velocity(past, 3)
    np.testing.assert_allclose(out, p_end[0] + np.arange(1, 4)[:, None] * v[0], atol=1e-12)
    # the last displacement sees the noise in full: z 10.1 → 10.9 is 0.8 m per frame, not 1
    assert abs(constant_velocity(past, 1)[0, 1] - (10.9 + 0.8)) < 1e-12


def test_ctrv_continues_a_circle_exactly():
    r, step = 20.0, 0.8  # 8 m/s on a 20 m circle at 10 Hz, turning left (counter-clockwise)
    ang = np.arange(-9, 31) * step / r
    pts = np.stack([r * np.cos(ang) - r + 3.0, r * np.sin(ang) + 10.0], -1)
    np.testing.assert_allclose(constant_turn_rate(pts[:10], 30), pts[10:], atol=1e-9)
    mirrored = pts * [-1.0, 1.0]  # the same circle turning right
    np.testing.assert_allclose(constant_turn_rate(mirrored[:10], 30), mirrored[10:], atol=1e-9)
    # the straight-line baselines leave the circle: after 3 s they are metres off
    assert np.linalg.norm(least_squares_velocity(pts[:10], 30)[-1] - pts[-1]) > 5.0


def test_ctrv_falls_back_to_the_least_squares_line_when_slow_or_short():
    slow = np.stack([np.zeros(10), 5 + 0.02 * T], -1)  # 0.2 m/s: below min_speed_mps
    np.testing.assert_allclose(constant_turn_rate(slow, 5), least_squares_velocity(slow, 5), atol=1e-12)
    short = STRAIGHT[-3:]  # three frames: too few displacements for a yaw rate
    np.testing.assert_allclose(constant_turn_rate(short, 5), least_squares_velocity(short, 5), atol=1e-12)
    assert np.isnan(constant_turn_rate(np.full((10, 2), np.nan), 2)).all()
