"""HOTA on the ground plane: hand-worked cases, and TrackEval's own figures on a fixture."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from tracking.hota import ALPHAS, HotaAccumulator, HotaCounts, combine_counts, similarity
from tracking.metrics import FrameTruth, MotAccumulator, summarise

# (sequence → frames); a frame = (ground-truth ids, their centres (x, z) m, predicted ids, their centres).
# S = 1 - d / 4 m. Sequence "a" has a miss, a false positive, an id switch (10 → 12 on car 1), a pair that
# holds only at low alphas (S 0.375), and a last frame where prediction 12 lies nearer a new car 3 (S 0.875)
# than its own car 1 (S 0.825): the association term of the matching score gives it car 1 (matching on the
# similarity alone gives HOTA 0.4724 for "a", not 0.5228).
FIXTURE = {
    "a": [
        ([1, 2], [(0.0, 10.0), (5.0, 20.0)], [10, 11], [(0.0, 10.4), (5.0, 21.0)]),   # S 0.9, 0.75
        ([1, 2], [(0.0, 11.0), (5.0, 21.0)], [10, 99], [(0.0, 11.8), (-10.0, 30.0)]),  # car 2 missed, 99 an FP
        ([1, 2], [(0.0, 12.0), (5.0, 22.0)], [12, 11], [(0.0, 12.0), (5.0, 24.5)]),    # id switch; S 0.375
        ([1, 2], [(0.0, 13.0), (5.0, 23.0)], [12, 11], [(0.3, 13.4), (5.0, 23.2)]),    # S 0.875, 0.95
        ([1, 3], [(0.0, 14.0), (1.2, 14.0)], [12], [(0.7, 14.0)]),
    ],
    "b": [
        ([7], [(-3.0, 30.0)], [3], [(-3.0, 30.0)]),
        ([], [], [3], [(-3.0, 31.0)]),           # no truth: an FP
        ([7], [(-3.0, 32.0)], [], []),           # a miss
        ([7], [(-3.0, 33.0)], [3], [(-1.8, 34.6)]),  # d = 2 m: S = 0.5
    ],
}

# TrackEval 1.3.0 (PyPI ``trackeval``, installed with --no-deps in a throwaway venv beside numpy and scipy):
# ``trackeval.metrics.HOTA().eval_sequence`` on each sequence of FIXTURE (ids relabelled 0 … n−1 per sequence,
# similarity_scores = max(0, 1 − d / 4) per frame), ``combine_sequences`` for "combined"; the means over alpha of
# its HOTA, DetA, AssA and LocA arrays.
TRACKEVAL = {
    "a": (0.522808871778, 0.567943576032, 0.481793024227, 0.862366854637),
    "b": (0.357894736842, 0.357894736842, 0.357894736842, 0.868421052632),
    "combined": (0.485692458406, 0.509096660993, 0.463913951546, 0.860595238095),
}
# ... and its HOTA_TP per alpha for "combined" (HOTA_FN = 13 − TP, HOTA_FP = 12 − TP)
TRACKEVAL_COMBINED_TP = [10, 10, 10, 10, 10, 10, 10, 9, 9, 9, 8, 8, 8, 8, 8, 7, 5, 4, 3]


def _counts(frames, zero_distance_m=4.0):
    acc = HotaAccumulator(zero_distance_m)
    for frame in frames:
        acc.update(*frame)
    return acc.counts()


def _figures(counts):
    r = counts.result()
    return r.hota, r.det_a, r.ass_a, r.loc_a


@pytest.mark.parametrize("name", list(TRACKEVAL))
def test_matches_trackeval_on_the_fixture(name):
    counts = {k: _counts(v) for k, v in FIXTURE.items()}
    got = combine_counts(counts.values()) if name == "combined" else counts[name]
    assert _figures(got) == pytest.approx(TRACKEVAL[name], abs=1e-10)
    if name == "combined":
        assert got.tp.tolist() == TRACKEVAL_COMBINED_TP
        assert (got.fn + got.tp).tolist() == [13] * 19 and (got.fp + got.tp).tolist() == [12] * 19


def test_sequences_combine_by_their_sums_not_their_figures():
    a, b = _counts(FIXTURE["a"]), _counts(FIXTURE["b"])
    combined = combine_counts([a, b]).result()
    assert combined.hota != pytest.approx((a.result().hota + b.result().hota) / 2, abs=1e-3)
    assert combined.det_a == pytest.approx(np.mean((a.tp + b.tp) / (a.tp + b.tp + a.fn + b.fn + a.fp + b.fp)))


def test_perfect_tracking():
    # two cars over three frames, found with the right ids at d = 0, 0.1, 0.2 m (S = 1, 0.975, 0.95)
    frames = [([1, 2], [(0.0, 10.0 + t), (4.0, 20.0)], [5, 6], [(0.0, 10.0 + t), (4.0 + 0.1 * t, 20.0)])
              for t in range(3)]
    r = _counts(frames).result()
    assert (r.hota, r.det_a, r.ass_a) == pytest.approx((1.0, 1.0, 1.0))
    assert r.loc_a == pytest.approx(np.mean([1, 1, 1, 1, 0.975, 0.95]))


def test_an_id_switch_by_hand():
    # one car over 4 frames, on the spot; predicted id 5 in frames 0-1, then id 6: every detection is a TP,
    # and each TP's id pair covers 2 of the 4 frames: AssA = 2 / (4 + 2 − 2) = 0.5
    frames = [([1], [(0.0, 10.0 + t)], [5 if t < 2 else 6], [(0.0, 10.0 + t)]) for t in range(4)]
    r = _counts(frames).result()
    assert (r.det_a, r.ass_a, r.loc_a) == pytest.approx((1.0, 0.5, 1.0))
    assert r.hota == pytest.approx(np.sqrt(0.5))


def test_a_miss_and_a_false_positive_by_hand():
    # frame 0 found; frame 1 the car is missed and id 9 is 10 m away: TP 1, FN 1, FP 1 at every alpha;
    # the pair (1, 5) has 1 TP of a 2-frame truth and a 1-frame prediction: AssA = 1 / (2 + 1 − 1)
    frames = [([1], [(0.0, 10.0)], [5], [(0.0, 10.0)]), ([1], [(0.0, 11.0)], [9], [(10.0, 11.0)])]
    r = _counts(frames).result()
    assert (r.det_a, r.ass_a, r.loc_a) == pytest.approx((1 / 3, 0.5, 1.0))
    assert r.hota == pytest.approx(np.sqrt(1 / 6))


@pytest.mark.parametrize("distance_m, alphas_matched", [(1.0, 15), (2.0, 10), (0.0, 19), (3.9, 0), (5.0, 0)],
                         ids=["S 0.75", "the 2 m gate is alpha 0.5", "on the spot", "S 0.025", "beyond Z"])
def test_a_match_counts_at_the_alphas_up_to_its_similarity(distance_m, alphas_matched):
    s = max(0.0, 1 - distance_m / 4)
    counts = _counts([([1], [(0.0, 10.0)], [5], [(distance_m * 0.6, 10.0 + distance_m * 0.8)])])
    assert counts.tp.tolist() == [1] * alphas_matched + [0] * (19 - alphas_matched)
    r = counts.result()
    assert r.det_a == pytest.approx(alphas_matched / 19)
    assert r.hota == pytest.approx(alphas_matched / 19)  # DetA_a = AssA_a = 1 or 0
    assert r.loc_a == pytest.approx((alphas_matched * s + 19 - alphas_matched) / 19)  # 1 where nothing matched


def test_empty_sequences():
    nothing = _counts([])
    assert _figures(nothing) == (0.0, 0.0, 0.0, 1.0)
    misses = _counts([([1], [(0.0, 10.0)], [], [])] * 3).result()
    assert (misses.hota, misses.det_a, misses.loc_a) == (0.0, 0.0, 1.0)
    assert combine_counts([]).tp.tolist() == [0] * 19


def test_similarity_and_alphas():
    assert ALPHAS.tolist() == pytest.approx([0.05 * k for k in range(1, 20)])
    s = similarity(np.array([[0.0, 0.0], [3.0, 0.0]]), np.array([[0.0, 4.0], [3.0, 1.0]]))
    np.testing.assert_allclose(s, [[0.0, 1 - np.sqrt(10) / 4], [0.0, 0.75]])
    assert similarity(np.zeros((0, 2)), np.zeros((3, 2))).shape == (0, 3)


@pytest.mark.parametrize("make, match", [
    (lambda: HotaAccumulator(0.0), "zero_distance_m"),
    (lambda: HotaAccumulator(float("nan")), "zero_distance_m"),
    (lambda: HotaAccumulator().update([1, 1], [(0, 1), (0, 2)], [], []), "duplicate ground-truth"),
    (lambda: HotaAccumulator().update([1], [(0, 1)], [3, 3], [(0, 1), (0, 2)]), "duplicate predicted"),
    (lambda: HotaAccumulator().update([1, 2], [(0, 1)], [], []), "ground-truth ids"),
    (lambda: HotaCounts(*([np.zeros(3)] * 5)), "shape"),
], ids=["zero Z", "nan Z", "duplicate truth", "duplicate prediction", "ids vs centres", "counts shape"])
def test_bad_input_raises(make, match):
    with pytest.raises(BevappsError, match=match):
        make()


def test_the_mot_accumulator_feeds_hota_only_the_kept_predictions():
    # a van at (10, 15) is ignored: the prediction on it is no HOTA false positive; the one 5 m away is
    acc = MotAccumulator(gate_m=2.0)
    truth = FrameTruth(np.array([1]), np.array([[0.0, 10.0]]), np.array([[10.0, 15.0]]))
    acc.update(0, truth, [1, 2, 3], [[0.0, 10.0], [10.5, 15.0], [15.0, 15.0]])
    assert acc.hota.zero_distance_m == 4.0
    counts = acc.hota.counts()
    assert counts.tp.tolist() == [1] * 19 and counts.fp.tolist() == [1] * 19 and counts.fn.tolist() == [0] * 19
    row = summarise({"s": acc})["s"]
    assert (row["DetA"], row["AssA"], row["LocA"]) == pytest.approx((0.5, 1.0, 1.0))
    assert row["HOTA"] == pytest.approx(np.sqrt(0.5))


def test_summarise_combines_hota_over_sequences_as_trackeval():
    accs = {}
    for name, frames in FIXTURE.items():
        accs[name] = MotAccumulator(gate_m=2.0)
        for t, (gt_id, gt_xz, pred_id, pred_xz) in enumerate(frames):
            truth = FrameTruth(np.asarray(gt_id, int), np.asarray(gt_xz, float).reshape(-1, 2), np.zeros((0, 2)))
            accs[name].update(t, truth, np.asarray(pred_id, int), np.asarray(pred_xz, float).reshape(-1, 2))
    rows = summarise(accs)
    for name, key in (("a", "a"), ("b", "b"), ("combined", "overall")):
        got = tuple(rows[key][k] for k in ("HOTA", "DetA", "AssA", "LocA"))
        assert got == pytest.approx(TRACKEVAL[name], abs=1e-10)
