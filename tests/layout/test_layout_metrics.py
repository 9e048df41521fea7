"""Layout IoU / precision on hand-worked grids, with and without the official empty-frame rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevcore.errors import BevappsError
from layout import BevGrid, Layout
from layout.metrics import LayoutScorer, evaluate_layouts, frame_iou, frame_precision, occupied


def grid(cells: list[tuple[int, int]], n: int = 4) -> np.ndarray:
    a = np.zeros((n, n), bool)
    for r, c in cells:
        a[r, c] = True
    return a


# The official evaluation (utils.mean_IU / mean_precision, summed into a 2-vector per frame),
# re-implemented here from its description: per-class scores over the classes present,
# a per-frame list that numpy broadcasts into both slots when only one class is present.
def official_frame_scores(pred: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    pred, true = pred.astype(int), true.astype(int)
    classes = np.union1d(np.unique(pred), np.unique(true))
    iu = []
    for c in classes:
        p, t = pred == c, true == c
        if p.sum() == 0 or t.sum() == 0:
            iu.append(0.0)
            continue
        inter = np.logical_and(p, t).sum()
        iu.append(inter / (t.sum() + p.sum() - inter))
    gt_classes = np.unique(true)
    ap = []
    for c in gt_classes:
        p, t = pred == c, true == c
        n = p.sum()
        ap.append(0.0 if n == 0 else np.logical_and(p, t).sum() / n)
    iou_vec = np.zeros(2) + np.array(iu)  # broadcasts a 1-element list into both slots
    ap_vec = np.zeros(2) + np.array(ap)
    return float(iou_vec[1]), float(ap_vec[1])


PRED = grid([(0, 0), (0, 1)])
TRUE = grid([(0, 1), (1, 1), (2, 1)])
EMPTY = grid([])
FULL = np.ones((4, 4), bool)

CASES = [
    # id, pred, truth, clean IoU, official IoU, clean precision, official precision
    ("overlap", PRED, TRUE, 1 / 4, 1 / 4, 1 / 2, 1 / 2),
    ("identical", TRUE, TRUE, 1.0, 1.0, 1.0, 1.0),
    ("disjoint", grid([(3, 3)]), TRUE, 0.0, 0.0, 0.0, 0.0),
    ("both-empty", EMPTY, EMPTY, math.nan, 1.0, math.nan, 1.0),
    ("false-positive-only", PRED, EMPTY, 0.0, 0.0, 0.0, 1.0),
    ("all-predicted-no-truth", FULL, EMPTY, 0.0, 0.0, 0.0, 0.0),
    ("missed-everything", EMPTY, TRUE, 0.0, 0.0, math.nan, 0.0),
    ("both-full", FULL, FULL, 1.0, 1.0, 1.0, 1.0),
]


@pytest.mark.parametrize(("pred", "true", "iou", "iou_off", "prec", "prec_off"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_frame_scores(pred, true, iou, iou_off, prec, prec_off):
    def same(a, b):
        return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b)

    assert same(frame_iou(pred, true), iou)
    assert same(frame_iou(pred, true, empty_frames_score_one=True), iou_off)
    assert same(frame_precision(pred, true), prec)
    assert same(frame_precision(pred, true, empty_frames_score_one=True), prec_off)
    assert (iou_off, prec_off) == pytest.approx(official_frame_scores(pred, true))


def test_official_flag_matches_the_official_algorithm_on_random_grids():
    rng = np.random.default_rng(0)
    for i in range(300):
        density = [0.0, 0.05, 0.5, 1.0][i % 4]
        pred = rng.random((6, 6)) < density
        true = rng.random((6, 6)) < [0.0, 0.1, 0.5, 1.0][(i // 4) % 4]
        expected = official_frame_scores(pred, true)
        got = (frame_iou(pred, true, empty_frames_score_one=True),
               frame_precision(pred, true, empty_frames_score_one=True))
        assert got == pytest.approx(expected), (i, pred.sum(), true.sum())


def test_probabilities_are_thresholded_above_one_half():
    probs = np.array([[0.5, 0.51], [0.0, 1.0]], np.float32)
    np.testing.assert_array_equal(occupied(probs), [[False, True], [False, True]])
    assert frame_iou(probs, np.array([[True, True], [False, True]])) == pytest.approx(2 / 3)


def test_scorer_means_pooled_and_occluded():
    # frame 1: pred 2 cells, truth 3, overlap 1 → IoU 1/4, precision 1/2
    # frame 2: both empty → clean: skipped; official: IoU 1, precision 1
    # frame 3: pred {(3,3)}, truth {(3,3),(3,2)} → IoU 1/2, precision 1
    visible = np.ones((4, 4), bool)
    visible[2:, :] = False  # rows 2, 3 hidden
    frames = [(PRED, TRUE, visible), (EMPTY, EMPTY, visible), (grid([(3, 3)]), grid([(3, 3), (3, 2)]), visible)]
    clean, official = LayoutScorer(), LayoutScorer(empty_frames_score_one=True)
    for p, t, v in frames:
        clean.update(p, t, v)
        official.update(p, t, v)
    c, o = clean.result(), official.result()
    assert c.frames == o.frames == 3
    assert c.frames_iou == 2 and o.frames_iou == 3
    assert c.iou == pytest.approx((1 / 4 + 1 / 2) / 2)
    assert o.iou == pytest.approx((1 / 4 + 1 + 1 / 2) / 3)
    assert c.precision == pytest.approx((1 / 2 + 1) / 2)
    assert o.precision == pytest.approx((1 / 2 + 1 + 1) / 3)
    # pooled: intersections 1 + 0 + 1 = 2, unions 4 + 0 + 2 = 6, predicted 3, true 5
    assert c.iou_pooled == pytest.approx(2 / 6) == o.iou_pooled
    assert c.precision_pooled == pytest.approx(2 / 3)
    assert c.recall_pooled == pytest.approx(2 / 5)
    # hidden rows 2-3: frame 1 union {(2,1)}, no intersection; frame 3 union 2, intersection 1
    assert c.iou_occluded == pytest.approx(1 / 3)
    d = c.to_dict()
    assert d["iou_occluded"] == pytest.approx(1 / 3) and d["empty_frames_score_one"] is False


def test_scorer_without_frames_or_masks_gives_nan_then_none():
    r = LayoutScorer().result()
    assert math.isnan(r.iou) and math.isnan(r.iou_occluded) and r.frames == 0
    assert r.to_dict()["iou"] is None


def test_evaluate_layouts_per_kind():
    g = BevGrid(size=4, range_m=40.0)

    def lay(road, vehicle):
        return Layout(road=road.astype(np.float32), vehicle=vehicle.astype(np.float32), grid=g)

    preds = [lay(FULL, PRED), lay(FULL, EMPTY)]
    trues = [lay(FULL, TRUE), lay(EMPTY, EMPTY)]
    scores = evaluate_layouts(preds, trues)
    assert scores["road"].iou == pytest.approx(0.5)  # frame 1: 1, frame 2: 0
    assert scores["vehicle"].iou == pytest.approx(1 / 4) and scores["vehicle"].frames_iou == 1
    official = evaluate_layouts(preds, trues, kinds=("vehicle",), empty_frames_score_one=True)
    assert list(official) == ["vehicle"] and official["vehicle"].iou == pytest.approx((1 / 4 + 1) / 2)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: frame_iou(np.zeros((4, 4)), np.zeros((3, 3))), "differ in shape"),
        (lambda: frame_iou(np.zeros(4), np.zeros(4)), "2-D grid"),
        (lambda: frame_iou(np.array([["a"]]), np.array([["b"]])), "boolean or numeric"),
        (lambda: LayoutScorer().update(PRED, TRUE, np.ones((4, 4))), "visibility mask must be"),
        (lambda: evaluate_layouts([], [], kinds=("car",)), "unknown layout kind"),
        (lambda: evaluate_layouts([Layout.empty(BevGrid(4))], []), "1 predicted layouts but 0"),
    ],
    ids=["shape", "1-d", "strings", "float-mask", "kind", "lengths"],
)
def test_bad_inputs(call, message):
    with pytest.raises(BevappsError, match=message):
        call()


def test_scores_are_plain_python_floats():
    """They go into checkpoints loaded with weights_only=True, which refuses numpy scalars."""
    assert type(frame_iou(PRED, TRUE)) is float and type(frame_precision(PRED, TRUE)) is float
    s = LayoutScorer()
    s.update(PRED, TRUE)
    r = s.result()
    assert all(type(getattr(r, k)) is float for k in ("iou", "precision", "iou_pooled", "recall_pooled"))
