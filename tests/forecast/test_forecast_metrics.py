"""ADE / FDE / miss rate / INFER's top-k metric on hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from forecast.evaluation.metrics import (
    displacement_errors,
    format_metric_table,
    heatmap_peaks,
    horizon_steps,
    summarise_errors,
    topk_peak_errors,
)
from bevcore.errors import BevappsError
from layout.grid import BevGrid

K = np.arange(1, 31)
TRUE = np.stack([np.zeros(30), 10 + 1.0 * K], -1)[None]  # straight ahead at 10 m/s, 10 Hz


def test_constant_offset_gives_that_error_everywhere():
    pred = TRUE + [0.0, 1.0]
    rows = summarise_errors(displacement_errors(pred, TRUE))
    for r in rows:
        assert (r.ade_m, r.fde_m, r.miss_rate, r.windows) == (pytest.approx(1.0), pytest.approx(1.0), 0.0, 1)
        assert r.infer_topk_m is None
    assert [r.horizon_s for r in rows] == [1.0, 2.0, 3.0]


def test_growing_error_hand_worked():
    # error 0.1 m per future frame (a 1 m/s speed error): e_k = 0.1 k
    pred = TRUE.copy()
    pred[..., 0] += 0.1 * K
    r1, r2, r3 = summarise_errors(displacement_errors(pred, TRUE))
    assert r1.ade_m == pytest.approx(0.55) and r1.fde_m == pytest.approx(1.0)  # mean(0.1 … 1.0)
    assert r2.ade_m == pytest.approx(1.05) and r2.fde_m == pytest.approx(2.0)  # mean(0.1 … 2.0)
    assert r3.ade_m == pytest.approx(1.55) and r3.fde_m == pytest.approx(3.0)  # mean(0.1 … 3.0)
    assert (r1.miss_rate, r2.miss_rate, r3.miss_rate) == (0.0, 0.0, 1.0)  # a miss is FDE > 2 m


def test_means_over_windows_and_nan_truth():
    true = np.repeat(TRUE, 2, 0)
    pred = true.copy()
    pred[0] += [0.0, 3.0]  # window 0: 3 m off, window 1: perfect
    true[1, 15:] = np.nan  # window 1 has no truth after 1.5 s: not in FDE at 2 and 3 s
    r1, r2, r3 = summarise_errors(displacement_errors(pred, true))
    assert (r1.ade_m, r1.fde_m, r1.miss_rate, r1.windows) == (1.5, 1.5, 0.5, 2)
    assert (r3.ade_m, r3.fde_m, r3.miss_rate, r3.windows) == (1.5, 3.0, 1.0, 1)


def _blobs(grid: BevGrid, cells: list[tuple[int, int]], values: list[float]) -> np.ndarray:
    h = np.zeros(grid.shape, np.float32)
    for (r, c), v in zip(cells, values):
        h[r, c] = v
    return h


def test_heatmap_peaks_are_local_maxima_in_order():
    grid = BevGrid(32)
    h = _blobs(grid, [(5, 5), (5, 6), (20, 20), (30, 1)], [0.9, 0.5, 0.7, 0.2])  # (5, 6) is no peak
    peaks, valid = heatmap_peaks(h, grid, k=5)
    assert valid.tolist() == [True, True, True, False, False]  # (30, 1) is one; zero cells are none
    np.testing.assert_allclose(peaks[:3], grid.cells_to_metres(np.array([[5, 5], [20, 20], [30, 1]])))
    # a map without a plateau: a strictly decreasing ramp has one peak only
    ramp = np.add.outer(np.arange(32), np.arange(32)).astype(np.float32)[::-1, ::-1].copy()
    _, valid = heatmap_peaks(ramp, grid, k=5)
    assert valid.tolist() == [True, False, False, False, False]


def test_topk_errors_pick_the_nearest_peak():
    grid = BevGrid(32)  # 1.25 m cells
    h = _blobs(grid, [(5, 5), (20, 20)], [0.9, 0.7])
    second = grid.cells_to_metres(np.array([20, 20]))
    maps = np.stack([h, h])[None]  # (W=1, T=2, N, N)
    true = np.stack([second, second + [0.0, 1.0]])[None]
    err = topk_peak_errors(maps, true, grid, k=2)
    np.testing.assert_allclose(err, [[0.0, 1.0]], atol=1e-9)
    # with k = 1 only the highest peak counts
    err1 = topk_peak_errors(maps, true, grid, k=1)
    assert err1[0, 0] == pytest.approx(np.linalg.norm(grid.cells_to_metres(np.array([5, 5])) - second))


def test_infer_metric_is_a_mean_over_frames_up_to_the_horizon():
    e = np.zeros((1, 30))
    top = np.tile(np.arange(1, 31) * 0.1, (1, 1))
    r1, _, r3 = summarise_errors(e, topk_errors_m=top)
    assert r1.infer_topk_m == pytest.approx(0.55) and r3.infer_topk_m == pytest.approx(1.55)


@pytest.mark.parametrize(("horizons", "rate", "message"), [
    ((4.0,), 10.0, "4.0 s"), ((0.05,), 10.0, "whole number"), ((1.0,), 7.5, "whole number"),
], ids=["too-long", "sub-frame", "odd-rate"])
def test_bad_horizons(horizons, rate, message):
    with pytest.raises(BevappsError, match=message):
        horizon_steps(horizons, rate, 30)


def test_shape_errors_and_table():
    with pytest.raises(BevappsError, match=r"\(W, T, 2\)"):
        displacement_errors(np.zeros((2, 3, 2)), np.zeros((2, 4, 2)))
    rows = summarise_errors(np.full((1, 30), 0.5), topk_errors_m=np.full((1, 30), 0.25))
    table = format_metric_table({"model": rows, "constant-velocity": summarise_errors(np.ones((1, 30)))})
    lines = table.splitlines()
    assert "INFER top-5 m" in lines[0] and len(lines) == 2 + 6
    assert lines[2].split()[-1] == "0.250" and lines[-1].split()[-1] == "n/a"


def test_turning_windows_hand_worked():
    from forecast.evaluation.metrics import turning_windows

    k = np.arange(10.0)
    hist = np.stack([np.zeros(10), 1.0 * k], -1)  # 10 m/s straight ahead
    straight = np.stack([np.zeros(30), 9 + 1.0 * K], -1)
    # turns right by 20° after 1 s and keeps that heading
    a = np.radians(20.0)
    d = np.where(K[:, None] <= 10, [0.0, 1.0], [np.sin(a), np.cos(a)])
    turn = np.array([0.0, 9.0]) + np.cumsum(d, axis=0)
    # the same turn at 1 m/s (0.1 m per frame): too slow to count
    slow_hist, slow_turn = hist * 0.1, turn * 0.1
    # only 10° of heading change: not a turn
    b = np.radians(10.0)
    d10 = np.where(K[:, None] <= 10, [0.0, 1.0], [np.sin(b), np.cos(b)])
    turn10 = np.array([0.0, 9.0]) + np.cumsum(d10, axis=0)
    got = turning_windows(np.stack([hist, hist, slow_hist, hist]), np.stack([straight, turn, slow_turn, turn10]))
    assert got.tolist() == [False, True, False, False]


def test_best_of_k_takes_the_candidate_closest_at_each_horizon():
    """Argoverse's minADE / minFDE: at each horizon the candidate with the lowest error there,
    and that candidate's ADE (not the lowest ADE of any candidate)."""
    from forecast.evaluation.metrics import summarise_best_of_k

    e = np.zeros((1, 2, 30))
    e[0, 0] = 0.5  # 0.5 m off all the way
    e[0, 1, :] = 4.0
    e[0, 1, 25:] = 0.0  # far on the way, exact over the last 5 frames
    rows = summarise_best_of_k(e)  # horizons 1, 2, 3 s = frames 10, 20, 30
    assert [r.fde_m for r in rows] == [0.5, 0.5, 0.0]
    assert rows[0].ade_m == 0.5 and rows[1].ade_m == 0.5
    assert rows[2].ade_m == pytest.approx(4.0 * 25 / 30)  # the best-final candidate's ADE
    assert [r.miss_rate for r in rows] == [0.0, 0.0, 0.0]
