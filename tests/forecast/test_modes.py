"""The K modes around the top forecast (forecast.evaluation.modes): hand-worked cases and a fit."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from forecast.evaluation.modes import ModeSpread, fit_mode_spread, mode_errors, trajectory_modes

F = 30


def _straight(speed_mps: float, heading: tuple[float, float] = (0.0, 1.0), b: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(b, F, 2) a constant-velocity top forecast from (2, 10) and (b, 2) its centre."""
    centre = np.tile([2.0, 10.0], (b, 1))
    t = np.arange(1, F + 1) / 10.0
    top = centre[:, None] + speed_mps * t[None, :, None] * np.asarray(heading)[None, None]
    return top, centre


def test_modes_shapes_order_and_the_top_trajectory_first():
    top, centre = _straight(8.0, b=3)
    m = trajectory_modes(top, centre)
    assert m.trajectories_xz_m.shape == (3, 6, F, 2) and m.probabilities.shape == (3, 6)
    np.testing.assert_array_equal(m.trajectories_xz_m[:, 0], top)
    np.testing.assert_allclose(m.probabilities.sum(1), 1.0)
    assert (np.diff(m.probabilities, axis=1) <= 1e-12).all()  # most likely first
    assert (m.probabilities > 0).all()
    # a mode deviates linearly in time: half the final offset at half the horizon
    dev = m.trajectories_xz_m[0] - top[0]
    np.testing.assert_allclose(dev[:, F // 2 - 1], dev[:, -1] * 0.5, atol=1e-12)


def test_a_spread_along_the_track_puts_the_modes_along_it():
    """Spread 3 m along, 0.01 m across: every endpoint lies on the line of travel (x = 2 m
    for travel along +z), on both sides of the top one's end."""
    top, centre = _straight(8.0)
    m = trajectory_modes(top, centre, ModeSpread(along_m=(3.0, 0.0), across_m=(0.01, 0.0)))
    ends = m.trajectories_xz_m[0, :, -1]
    np.testing.assert_allclose(ends[:, 0], 2.0, atol=0.03)
    dz = ends[1:, 1] - top[0, -1, 1]
    assert (dz > 0).any() and (dz < 0).any()
    assert len(np.unique(ends.round(3), axis=0)) == 6
    # turned by 90 degrees: travel along +x, the modes along x
    top_x, centre_x = _straight(8.0, heading=(1.0, 0.0))
    ends_x = trajectory_modes(top_x, centre_x, ModeSpread(along_m=(3.0, 0.0), across_m=(0.01, 0.0))) \
        .trajectories_xz_m[0, :, -1]
    np.testing.assert_allclose(ends_x[:, 1], 10.0, atol=0.03)


def test_the_first_mode_gets_the_centred_disc():
    """A circular spread of σ = 1 m (< the 2 m radius: the disc is 1 m): the first mode's
    disc holds 1 − exp(−1/2) = 0.39 of a Gaussian; renormalised over what the six discs hold
    (less than all of it), the first probability is a little more."""
    top, centre = _straight(0.0)
    m = trajectory_modes(top, centre, ModeSpread(along_m=(1.0, 0.0), across_m=(1.0, 0.0)))
    p = m.probabilities[0]
    assert 1 - np.exp(-0.5) <= p[0] <= 0.55
    assert p[0] > 1.5 * p[1]
    # the other modes sit about one disc away from the centre, all around it
    r = np.linalg.norm(m.trajectories_xz_m[0, 1:, -1] - top[0, -1], axis=-1)
    assert (r > 1.0).all() and (r < 3.0).all()


def test_mode_errors_take_the_best_final_error():
    truth = np.zeros((1, 4, 2))
    truth[0, :, 1] = [1, 2, 3, 4]
    good_end = truth.copy()
    good_end[0, :3, 0] = 5.0  # far on the way, right at the end
    close_path = truth.copy()
    close_path[0, :, 0] = 0.5  # 0.5 m off all the way
    modes = np.stack([close_path, good_end], 1)
    e = mode_errors(modes, np.array([[0.7, 0.3]]), truth)
    assert e["min_fde_m"][0] == 0.0 and e["p_best"][0] == 0.3
    assert e["min_ade_m"][0] == pytest.approx(15.0 / 4)  # the best-final mode's ADE, not the least ADE
    with pytest.raises(BevappsError, match="must agree"):
        mode_errors(modes, np.array([[1.0]]), truth)


def test_fit_recovers_a_known_spread():
    rng = np.random.default_rng(7)
    n = 4000
    speed = rng.uniform(0, 15, n)
    heading = rng.uniform(-np.pi, np.pi, n)
    unit = np.stack([np.cos(heading), np.sin(heading)], -1)
    centre = rng.uniform(-10, 10, (n, 2))
    t = np.arange(1, F + 1) / 10.0
    top = centre[:, None] + (speed[:, None] * unit)[:, None] * t[None, :, None]
    along = rng.normal(0, 0.5 + 0.2 * speed)
    across = rng.normal(0, 0.3 + 0.05 * speed)
    truth = top.copy()
    truth[:, -1] += along[:, None] * unit + across[:, None] * np.stack([-unit[:, 1], unit[:, 0]], -1)
    s = fit_mode_spread(top, centre, truth)
    np.testing.assert_allclose(s.along_m, (0.5, 0.2), atol=0.05)
    np.testing.assert_allclose(s.across_m, (0.3, 0.05), atol=0.03)
    with pytest.raises(BevappsError, match="at least 10"):
        fit_mode_spread(top[:5], centre[:5], truth[:5])


@pytest.mark.parametrize("kwargs, match", [
    ({"along_m": (0.0, 0.1)}, "along_m"),
    ({"across_m": (0.3, float("nan"))}, "across_m"),
    ({"k": 0}, "k must"),
    ({"radius_m": -1.0}, "radius_m"),
])
def test_bad_spreads_are_refused(kwargs, match):
    with pytest.raises(BevappsError, match=match):
        ModeSpread(**kwargs)


def test_bad_inputs_are_refused():
    top, centre = _straight(5.0)
    with pytest.raises(BevappsError, match="centre_xz_m"):
        trajectory_modes(top, centre[:, :1])
    top[0, 3, 0] = np.nan
    with pytest.raises(BevappsError, match="finite"):
        trajectory_modes(top, centre)
