"""Association strategies and mask IoU by counting, on hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from tracking.associate import get_association, greedy_iou, hungarian_iou, mask_iou, no_association


def test_greedy_and_hungarian_differ_where_they_should():
    # greedy takes 0.6 first and leaves track 1 with nothing above the gate;
    # the optimal assignment takes 0.5 + 0.5 = 1.0 > 0.6
    iou = np.array([[0.6, 0.5], [0.5, 0.0]])
    t, d = greedy_iou(iou, 0.1)
    assert list(zip(t.tolist(), d.tolist())) == [(0, 0)]
    t, d = hungarian_iou(iou, 0.1)
    assert sorted(zip(t.tolist(), d.tolist())) == [(0, 1), (1, 0)]


def test_gate_and_empty_matrices():
    iou = np.array([[0.04, 0.0], [0.0, 0.3]])
    for f in (greedy_iou, hungarian_iou):
        t, d = f(iou, 0.05)
        assert list(zip(t.tolist(), d.tolist())) == [(1, 1)]
        t, d = f(np.zeros((0, 3)), 0.05)
        assert len(t) == len(d) == 0
        t, d = f(np.zeros((2, 2)), 0.0)  # zero overlap never matches, even with sigma_iou = 0
        assert len(t) == 0
    assert len(no_association(iou, 0.0)[0]) == 0


def test_mask_iou_by_counting():
    labels = np.zeros((8, 8), np.int32)
    labels[0:2, 0:2] = 1  # 4 cells
    labels[4:8, 4:6] = 2  # 8 cells
    # track 0: cells (0,1), (1,1), (1,2), (2,2): 2 inside det 1 -> IoU 2 / (4 + 4 - 2)
    # track 1: (4,4), (5,4) inside det 2 and (9,9), (-1,3) off the grid -> IoU 2 / (4 + 8 - 2)
    cells = np.array([[0, 1], [1, 1], [1, 2], [2, 2], [4, 4], [5, 4], [9, 9], [-1, 3]])
    index = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    iou = mask_iou(cells, index, 2, labels, 2)
    np.testing.assert_allclose(iou, [[2 / 6, 0.0], [0.0, 2 / 10]])
    np.testing.assert_allclose(mask_iou(cells, index, 2, labels, 2, det_area=np.array([4, 8])), iou)
    assert mask_iou(cells[:0], index[:0], 0, labels, 2).shape == (0, 2)


def test_unknown_association_lists_valid_ones():
    with pytest.raises(BevappsError, match="greedy-iou, hungarian-iou, none"):
        get_association("sort")
