"""MOT metrics on the ground plane, on a hand-worked two-car sequence."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from tracking.metrics import FrameTruth, MotAccumulator, ignored_predictions, summarise


def _truth(ids, xz, ignore=np.zeros((0, 2))):
    return FrameTruth(np.asarray(ids), np.asarray(xz, float).reshape(-1, 2), np.asarray(ignore, float).reshape(-1, 2))


def test_hand_worked_sequence():
    acc = MotAccumulator(gate_m=2.0)
    # frame 0: both cars found, errors (0.1, 0) and (0, -0.2)
    acc.update(0, _truth([1, 2], [[0, 10], [5, 20]]), [7, 8], [[0.1, 10], [5, 19.8]])
    # frame 1: car 2 missed (FN); a false positive 3 m from anything (FP)
    acc.update(1, _truth([1, 2], [[0, 11], [5, 21]]), [7, 9], [[0, 11.3], [-5, 30]])
    # frame 2: car 1 now predicted with id 8: an identity switch; car 2 found by id 8? no: by 10
    acc.update(2, _truth([1, 2], [[0, 12], [5, 22]]), [8, 10], [[0, 12], [5, 22.4]])
    m = summarise({"s": acc})["s"]
    # GT 6, FN 1, FP 1, switches: car 1 7→8 and car 2 8→10 = 2; MOTA = 1 - (1 + 1 + 2) / 6
    assert (m["GT"], m["FN"], m["FP"], m["IDSW"]) == (6, 1, 1, 2)
    assert m["MOTA"] == pytest.approx(1 - 4 / 6)
    # matched errors: |dx| = 0.1, 0, 0, 0, 0 ; |dz| = 0, 0.2, 0.3, 0, 0.4 over 5 matches
    assert m["mean_err_x_m"] == pytest.approx(0.1 / 5)
    assert m["mean_err_z_m"] == pytest.approx(0.9 / 5)
    l2 = np.mean([0.1, 0.2, 0.3, 0.0, 0.4])
    assert m["mean_l2_m"] == pytest.approx(l2)
    assert m["MOTP_m"] == pytest.approx(l2)
    counts = acc.frame_counts(4)
    assert counts["matches"].tolist() == [2, 1, 2, 0]
    assert counts["false_positives"].tolist() == [0, 1, 0, 0]
    assert counts["misses"].tolist() == [0, 1, 0, 0]
    assert counts["switches"].tolist() == [0, 0, 2, 0]


def test_predictions_on_ignored_objects_are_neither_tp_nor_fp():
    acc = MotAccumulator()
    # a van at (10, 15) is ignored: a prediction on it vanishes; one 5 m away is an FP
    acc.update(0, _truth([1], [[0, 10]], ignore=[[10, 15]]), [1, 2, 3], [[0, 10], [10.5, 15], [15, 15]])
    m = summarise({"s": acc})["s"]
    assert (m["FP"], m["FN"], m["matches"]) == (1, 0, 1)
    assert acc.num_ignored == 1


def test_footprint_ignore_and_errors():
    acc = MotAccumulator()
    truth = FrameTruth(np.zeros(0, int), np.zeros((0, 2)), np.array([[0.0, 20.0]]), np.array([[12.0, 2.5]]),
                       np.array([-np.pi / 2]))  # a 12 m truck along z
    acc.update(0, truth, [1, 2], [[0.0, 25.5], [0.0, 27.0]])  # 5.5 m from its centre but on it; 7 m: off
    assert acc.num_ignored == 1
    with pytest.raises(BevappsError, match="duplicate"):
        acc.update(1, _truth([], []), [1, 1], [[0, 1], [0, 2]])
    with pytest.raises(BevappsError):
        MotAccumulator(gate_m=0.0)


def test_optional_predictions_count_only_where_they_match():
    """Predictions of another class than the scored one: a Van-typed prediction on a car is
    a true positive, one on nothing is neither TP nor FP; as in the devkit, both types
    compete in one assignment, so the nearer prediction takes a car."""
    acc = MotAccumulator()
    truth = _truth([1, 2], [[0, 10], [5, 20]])
    # preds: 1 optional on car 1, 2 optional on nothing, 3 regular on nothing (FP); car 2 missed
    acc.update(0, truth, [1, 2, 3], [[0.2, 10], [-8, 30], [12, 35]], optional_pred=np.array([True, True, False]))
    # a regular prediction 0.3 m from car 1 and the optional one 0.1 m from it: the optional
    # one keeps car 1 (no switch), the regular one is left over, a false positive
    acc.update(1, truth, [4, 1, 5], [[0.3, 10], [0.1, 10], [5, 20]], optional_pred=np.array([False, True, False]))
    m = summarise({"s": acc})["s"]
    assert (m["GT"], m["matches"], m["IDSW"], m["FP"], m["FN"]) == (4, 3, 0, 2, 1)
    assert acc.num_ignored == 1


def test_dontcare_applies_after_matching():
    """The devkit's order: match first, then ignore the unmatched predictions in DontCare
    regions. Masking them before matching would drop the prediction on car 1 (a miss) and
    give (matches, FN, FP, ignored) = (0, 1, 1, 2) for frame 0."""
    acc = MotAccumulator()
    # frame 0: car 1 under a DontCare box, predicted there (TP); a prediction in a DontCare
    # box on nothing (ignored); one outside any box on nothing (FP)
    acc.update(0, _truth([1], [[0, 10]]), [1, 2, 3], [[0.3, 10], [-10, 30], [10, 30]],
               dontcare_pred=np.array([True, True, False]))
    m = summarise({"s": acc})["s"]
    assert (m["matches"], m["FN"], m["FP"], acc.num_ignored) == (1, 0, 1, 1)
    # frame 1: two predictions in a DontCare box near car 1: the nearer one is matched, the
    # other is left unmatched and ignored (not an FP); a DontCare prediction on an ignored van
    # is ignored too
    acc.update(1, _truth([1], [[0, 11]], ignore=[[8, 20]]), [1, 4, 5], [[0, 11.1], [0.6, 11], [8.2, 20]],
               dontcare_pred=np.array([True, True, True]))
    m = summarise({"s": acc})["s"]
    assert (m["matches"], m["FN"], m["FP"], m["IDSW"], acc.num_ignored) == (2, 0, 1, 0, 3)
    np.testing.assert_array_equal(
        ignored_predictions(np.array([[0.3, 10.0], [-10, 30]]), _truth([1], [[0, 10]]), 2.0,
                            dontcare_pred=np.array([True, True])), [False, True])


def test_a_prediction_on_an_ignored_object_is_ignored_even_when_typed_as_the_class():
    """Assigned to an ignored van (nearer than the car): ignored, and the car is missed."""
    truth = _truth([1], [[0, 10]], ignore=[[1.5, 10]])
    assert ignored_predictions(np.array([[1.4, 10.0]]), truth, 2.0).tolist() == [True]
    # with two predictions, each object gets one: the car's counts, the van's is ignored
    assert ignored_predictions(np.array([[1.4, 10.0], [0.1, 10.0]]), truth, 2.0).tolist() == [True, False]
