"""forecast.network.conditioning: the fitted history and the stationary gate, by hand-worked cases."""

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


@pytest.mark.parametrize("kw, message", [
    ({"fit_order": -1}, "fit_order"), ({"fit_order": 4}, "fit_order"), ({"fit_order": True}, "fit_order"),
    ({"stationary_mps": -0.1}, "stationary_mps"), ({"stationary_mps": float("nan")}, "stationary_mps"),
], ids=["negative-order", "order-4", "bool-order", "negative-speed", "nan-speed"])
def test_bad_settings_are_refused(kw, message):
    with pytest.raises(BevappsError, match=message):
        HistoryConditioning(**kw)


def test_bad_histories_and_networks_are_refused():
    with pytest.raises(BevappsError, match="past_xz_m must be finite"):
        fitted_history(np.full((1, 10, 2), np.nan), 2)
    with pytest.raises(BevappsError, match="network returned"):
        conditioned_forecast(np.zeros((2, 10, 2)), 30, lambda h: np.zeros((2, 29, 2)), HistoryConditioning())
