"""Blob extraction: hand-worked footprints, edge completion, splitting, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import rasterise_boxes
from tracking.blobs import BlobConfig, extract_blobs

GRID = BevGrid()


def _car(x, z, l, w, yaw, value=1.0):
    return rasterise_boxes(np.array([[x, z]]), np.array([[l, w]]), np.array([yaw]), GRID, values=np.array([value]))


def test_hand_worked_car_footprint():
    # 4 m x 2 m car at x = 0, z = 10 m, rotation_y = -pi/2 (length along +z) fills
    # rows 90-101 and cols 61-66 (test_raster.py); centroid row 95.5, col 63.5.
    occ = _car(0.0, 10.0, 4.0, 2.0, -np.pi / 2).occupancy
    dets = extract_blobs(occ, GRID)
    assert len(dets) == 1
    # x = (63.5 + 0.5) * 0.3125 - 20 = 0.0; z = 40 - (95.5 + 0.5) * 0.3125 = 10.0
    np.testing.assert_allclose(dets.centre_xz_m[0], [0.0, 10.0], atol=1e-9)
    # 12 x 6 cells = 3.75 m x 1.875 m (a cell is filled when its centre is inside)
    np.testing.assert_allclose(dets.size_lw_m[0], [3.75, 1.875], atol=1e-6)
    assert dets.yaw_rad[0] == pytest.approx(-np.pi / 2)
    assert dets.area_m2[0] == pytest.approx(72 * GRID.cell_area_m2)
    assert dets.score[0] == pytest.approx(1.0)
    assert (dets.label_image == 1).sum() == 72 and set(np.unique(dets.label_image)) == {0, 1}


def test_yaw_along_x_and_mean_vs_peak_score():
    occ = _car(-5.0, 20.0, 4.5, 1.8, 0.0, value=0.8).occupancy
    occ[occ > 0] = np.where(np.arange((occ > 0).sum()) % 2 == 0, 0.8, 0.6).astype(np.float32)
    mean = extract_blobs(occ, GRID, BlobConfig(score="mean"))
    peak = extract_blobs(occ, GRID, BlobConfig(score="peak"))
    assert mean.yaw_rad[0] == pytest.approx(0.0, abs=1e-6)
    assert mean.size_lw_m[0, 0] > mean.size_lw_m[0, 1]
    assert mean.score[0] == pytest.approx(0.7, abs=0.01)
    assert peak.score[0] == pytest.approx(0.8)


def test_empty_grid_and_area_limits():
    assert len(extract_blobs(np.zeros(GRID.shape, np.float32), GRID)) == 0
    occ = _car(0.0, 10.0, 4.0, 2.0, -np.pi / 2).occupancy
    assert len(extract_blobs(occ, GRID, BlobConfig(min_area_m2=8.0))) == 0  # 7.03 m² < 8
    assert len(extract_blobs(occ, GRID, BlobConfig(max_area_m2=7.0))) == 0


def test_edge_completion_moves_the_centre_of_a_cut_car_outward():
    # a 4.2 m car along z whose front is cut by the far edge (z = 40 m): only 2.5 m visible
    occ = _car(3.0, 39.35, 4.2, 1.8, -np.pi / 2).occupancy
    plain = extract_blobs(occ, GRID)
    completed = extract_blobs(occ, GRID, BlobConfig(edge_completion=True))
    z_near = 39.35 - 2.1  # the visible rear end
    assert plain.centre_xz_m[0, 1] == pytest.approx(z_near + 2.65 / 2, abs=0.2)  # centre of what is seen
    assert completed.centre_xz_m[0, 1] == pytest.approx(z_near + 4.2 / 2, abs=0.2)  # a whole car's centre
    assert completed.centre_xz_m[0, 0] == pytest.approx(plain.centre_xz_m[0, 0])


def test_size_prior_split_cuts_two_touching_cars():
    # two cars nose to tail along z with no gap: one blob of 8.4 m x 1.8 m
    occ = np.maximum(_car(0.0, 10.0, 4.2, 1.8, -np.pi / 2).occupancy, _car(0.0, 14.2, 4.2, 1.8, -np.pi / 2).occupancy)
    assert len(extract_blobs(occ, GRID)) == 1
    split = extract_blobs(occ, GRID, BlobConfig(split="size-prior"))
    assert len(split) == 2
    z = np.sort(split.centre_xz_m[:, 1])
    np.testing.assert_allclose(z, [10.0, 14.2], atol=0.35)
    assert set(np.unique(split.label_image)) == {0, 1, 2}


@pytest.mark.parametrize(
    "grid_values, message",
    [
        (np.zeros((64, 64), np.float32), "shape"),
        (np.zeros((128, 128), np.float64), "float32"),
        (np.full((128, 128), np.nan, np.float32), "non-finite"),
        (np.full((128, 128), 1.5, np.float32), r"\[0, 1\]"),
        ([[0.0]], "numpy array"),
    ],
)
def test_bad_grids_are_clear_errors(grid_values, message):
    with pytest.raises(BevappsError, match=message):
        extract_blobs(grid_values, GRID)


def test_odd_grids_are_bounded():
    # all occupied: one giant blob, dropped by max_area_m2 (1600 m² > 200 m²)
    assert len(extract_blobs(np.ones(GRID.shape, np.float32), GRID)) == 0
    assert len(extract_blobs(np.ones(GRID.shape, np.float32), GRID, BlobConfig(max_area_m2=2000.0))) == 1
    # a checkerboard: 8192 one-cell blobs (4-connectivity), all below min_area_m2
    checker = ((np.add.outer(np.arange(128), np.arange(128)) % 2) == 0).astype(np.float32)
    assert len(extract_blobs(checker, GRID)) == 0
    tiny = extract_blobs(checker, GRID, BlobConfig(min_area_m2=0.0))
    assert len(tiny) == 8192 and tiny.label_image.max() == 8192
    assert len(extract_blobs(checker, GRID, BlobConfig(connectivity=8, max_area_m2=2000.0))) == 1


def test_bad_config_values():
    for kwargs in ({"threshold": 1.0}, {"connectivity": 6}, {"split": "watershed"}, {"score": "max"},
                   {"min_area_m2": 5.0, "max_area_m2": 1.0}):
        with pytest.raises(BevappsError):
            BlobConfig(**kwargs)
