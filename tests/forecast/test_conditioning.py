"""forecast.network.conditioning: the fitted history, the stationary gate and the shared standing
motion, by hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from forecast.baselines import least_squares_velocity
from forecast.network.conditioning import (
    RAW,
    HistoryConditioning,
    conditioned_forecast,
    fitted_history,
    least_squares_speed_mps,
    pool_standing,
)

T = np.arange(10, dtype=np.float64)


def test_a_parabola_is_its_own_fit_and_jitter_shrinks():
    parabola = np.stack([0.05 * T**2 + 0.3 * T - 2.0, 0.8 * T + 10.0], axis=1)[None]
    np.testing.assert_allclose(fitted_history(parabola, 2), parabola, atol=1e-9)
    # a line is kept by every order >= 1; order 0 gives its mean
    line = np.stack([0.5 * T, 1.0 * T], axis=1)[None]
    np.testing.assert_allclose(fitted_history(line, 1), line, atol=1e-9)
    np.testing.assert_allclose(fitted_history(line, 0), np.broadcast_to(line.mean(1, keepdims=True), line.shape))
    rng = np.random.default_rng(0)
    jitter = rng.normal(0.0, 0.05, (200, 10, 2))
    fitted = fitted_history(parabola + jitter, 2) - parabola
    # 3 of 10 degrees of freedom kept: the residual jitter's variance is 3/10 of it on average
    assert np.var(fitted) == pytest.approx(0.3 * np.var(jitter), rel=0.1)
    assert fitted_history(parabola, 9).tolist() == parabola.tolist()  # order >= H - 1: unchanged


def test_least_squares_speed():
    line = np.stack([0.3 * T, 0.4 * T], axis=1)[None]  # 0.5 m a frame
    assert least_squares_speed_mps(line, 10.0) == pytest.approx([5.0])


def test_the_gate_forecasts_standing_targets_with_the_line_and_the_rest_with_the_network():
    rng = np.random.default_rng(1)
    standing = np.array([[4.0, 20.0]]) + rng.normal(0.0, 0.04, (10, 2))  # a parked car's jittering blob
    moving = np.stack([np.full(10, -3.0), 10.0 + T], axis=1)  # 10 m/s straight ahead
    past = np.stack([standing, moving])
    seen = []

    def network(history):
        seen.append(history)
        return np.full((len(history), 30, 2), 99.0)

    c = HistoryConditioning(fit_order=2, stationary_mps=1.0)
    out = conditioned_forecast(past, 30, network, c, 10.0)
    np.testing.assert_allclose(seen[0], fitted_history(past, 2))  # the network gets the fitted history
    np.testing.assert_allclose(out[0], least_squares_velocity(past[:1], 30)[0])  # standing: the line
    assert (out[1] == 99.0).all()  # moving: the network
    raw = conditioned_forecast(past, 30, network, RAW, 10.0)
    np.testing.assert_array_equal(seen[-1], past)  # RAW: the centres as observed, no gate
    assert (raw == 99.0).all()
    # skip_standing: the network sees the moving target only, and the result is the same
    calls = []

    def moving_only(history, rows):
        calls.append(rows.tolist())
        return network(history)

    np.testing.assert_array_equal(conditioned_forecast(past, 30, moving_only, c, 10.0, skip_standing=True), out)
    np.testing.assert_allclose(seen[-1], fitted_history(past[1:], 2))
    assert calls == [[1]]
    assert conditioned_forecast(past[:1], 30, moving_only, c, 10.0, skip_standing=True).shape == (1, 30, 2)
    assert calls == [[1]]  # all standing: no network call


def _line(start_xz, velocity_mps):
    return np.asarray(start_xz, np.float64) + T[:, None] * np.asarray(velocity_mps, np.float64) / 10.0


def test_the_standing_targets_of_a_frame_share_their_median_motion():
    # three standing targets of frame 0 (exact lines), one alone in frame 1, one moving in frame 0
    a, b, c = _line([1, 10], [0.2, 0.0]), _line([-5, 20], [0.1, 0.1]), _line([6, 30], [0.3, -0.1])
    alone, moving = _line([0, 15], [0.5, 0.5]), _line([-3, 10], [0.0, 10.0])
    past = np.stack([a, b, c, alone, moving])
    given = np.full((5, 30, 2), 7.0)  # the rows pool_standing must not touch keep this
    c02 = HistoryConditioning(stationary_mps=1.5, pool_sigma_mps=0.2)
    out = pool_standing(past, given, np.array([0, 0, 0, 1, 0]), c02, 10.0)
    # the shared motion: the component-wise median (0.2, 0) m/s; b and c lie 0.1414 m/s from it, so
    # their weight is 0.02 / (0.02 + 0.04) = 1/3; a lies on it
    expected = {0: [0.2, 0.0], 1: [0.2 - 0.1 / 3, 0.1 / 3], 2: [0.2 + 0.1 / 3, -0.1 / 3]}
    j = np.arange(1, 31)[:, None] + 4.5  # frames after the observed centres' mean time
    for row, v in expected.items():
        np.testing.assert_allclose(out[row], past[row].mean(0) + j * np.asarray(v) / 10.0, atol=1e-12)
    assert (out[3:] == 7.0).all()  # alone in its frame; moving: untouched
    # no pooling: sigma 0, or every target in its own frame
    assert (pool_standing(past, given, np.arange(5), c02, 10.0) == 7.0).all()
    assert (pool_standing(past, given, np.zeros(5), HistoryConditioning(pool_sigma_mps=0.0), 10.0) == 7.0).all()
    # a car pulling away, 1 m/s from the median (under the gate's 1.5 m/s), keeps most of its own
    # motion: weight 1 / 1.04
    away = _line([2, 12], [1.2, 0.0])
    far = pool_standing(np.stack([a, a + 1.0, away]), np.zeros((3, 30, 2)), np.zeros(3), c02, 10.0)
    np.testing.assert_allclose(far[2], away.mean(0) + j * np.array([0.2 + 1.0 / 1.04, 0.0]) / 10.0, atol=1e-12)
    with pytest.raises(BevappsError, match="3 groups differ"):
        pool_standing(past, given, np.zeros(3), c02, 10.0)


def test_the_forecast_of_one_frame_pools_its_standing_targets():
    rng = np.random.default_rng(2)
    drift = np.array([0.3, -0.2])  # m/s: the ego poses' error, shared by the parked cars
    parked = np.stack([_line(x0, drift) + rng.normal(0.0, 0.03, (10, 2)) for x0 in ([3, 12], [-4, 25], [8, 33])])
    out = conditioned_forecast(parked, 30, lambda h: np.zeros((len(h), 30, 2)), HistoryConditioning(), 10.0)
    own = least_squares_velocity(parked, 30)
    velocity = lambda f: (f[:, -1] - f[:, 0]) / 2.9  # noqa: E731  m/s along each forecast
    # the pooled velocities lie nearer the shared drift than the targets' own
    assert np.abs(velocity(out) - drift).max() < np.abs(velocity(own) - drift).max()
    np.testing.assert_array_equal(  # groups: each target its own frame gives the lines
        conditioned_forecast(parked, 30, lambda h: np.zeros((len(h), 30, 2)), HistoryConditioning(), 10.0,
                             groups=np.arange(3)), own)


@pytest.mark.parametrize("kw, message", [
    ({"fit_order": -1}, "fit_order"), ({"fit_order": 4}, "fit_order"), ({"fit_order": True}, "fit_order"),
    ({"stationary_mps": -0.1}, "stationary_mps"), ({"stationary_mps": float("nan")}, "stationary_mps"),
    ({"pool_sigma_mps": -1.0}, "pool_sigma_mps"), ({"pool_sigma_mps": 1e9}, r"pool_sigma_mps must be in \[0, 100\] m/s"),
], ids=["negative-order", "order-4", "bool-order", "negative-speed", "nan-speed", "negative-sigma", "huge-sigma"])
def test_bad_settings_are_refused(kw, message):
    with pytest.raises(BevappsError, match=message):
        HistoryConditioning(**kw)


def test_bad_histories_and_networks_are_refused():
    with pytest.raises(BevappsError, match="past_xz_m must be finite"):
        fitted_history(np.full((1, 10, 2), np.nan), 2)
    with pytest.raises(BevappsError, match="network returned"):
        conditioned_forecast(np.zeros((2, 10, 2)), 30, lambda h: np.zeros((2, 29, 2)), HistoryConditioning())
