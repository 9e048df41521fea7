"""Native (128² at 0.3125 m) and INFER (256² at 0.5 m) grids: hand-worked points and resampling."""

import numpy as np
import pytest

from bevcore.errors import BevappsError
from forecast.inputs.grids import InferGrid, ground_transforms, output_grid, resample, transform_points_xz
from layout import BevGrid



BEV = BevGrid(128, 40.0)
INFER = InferGrid()


# (x, z) metres → native cell, INFER cell; worked by hand:
#   native: row = floor((40 − z) / 0.3125), col = floor((x + 20) / 0.3125)
#   INFER:  row = floor(256 − z / 0.5),     col = floor(128 + x / 0.5)
POINTS = [
    ((0.0, 10.0), (96, 64), (236, 128)),
    ((-20.0, 40.0), (0, 0), (176, 88)),
    ((19.9, 0.1), (127, 127), (255, 167)),
    ((-10.0, 20.0), (64, 32), (216, 108)),
    (
        (5.3, 33.3),
        (21, 80),
        (189, 138),
    ),  # (40−33.3)/0.3125 = 21.44; 25.3/0.3125 = 80.96; 256−66.6 = 189.4; 138.6
]


@pytest.mark.parametrize("xz, native, infer", POINTS, ids=[str(p[0]) for p in POINTS])
def test_hand_worked_points(xz, native, infer):
    assert tuple(BEV.metres_to_cells(np.array(xz))) == native
    assert tuple(INFER.metres_to_cells(np.array(xz))) == infer


# cell centres mapped across the grids, by hand:
#   native (0, 0) centre (−19.84375, 39.84375) → INFER continuous (176.3125, 88.3125) → (176, 88)
#   INFER (176, 88) centre (−19.75, 39.75)       → native continuous (0.8, 0.8)        → (0, 0)
#   native (127, 127) centre (19.84375, 0.15625) → INFER (255.6875, 167.6875)        → (255, 167)
#   INFER (255, 167) centre (19.75, 0.25)        → native (127.2, 127.2)             → (127, 127)
#   native (96, 64) centre (0.15625, 9.84375)    → INFER (236.3125, 128.3125)        → (236, 128)
ROUND_TRIPS = [((0, 0), (176, 88)), ((127, 127), (255, 167)), ((96, 64), (236, 128))]


@pytest.mark.parametrize("native, infer", ROUND_TRIPS, ids=[str(r[0]) for r in ROUND_TRIPS])
def test_cell_round_trips(native, infer):
    assert tuple(INFER.metres_to_cells(BEV.cells_to_metres(np.array(native)))) == infer
    assert tuple(BEV.metres_to_cells(INFER.cells_to_metres(np.array(infer)))) == native


def test_exact_centres():
    np.testing.assert_allclose(BEV.cells_to_metres(np.array([0, 0])), [-19.84375, 39.84375])
    np.testing.assert_allclose(INFER.cells_to_metres(np.array([176, 88])), [-19.75, 39.75])
    np.testing.assert_allclose(
        INFER.metres_to_continuous(np.array([-19.84375, 39.84375])), [176.3125, 88.3125]
    )
    np.testing.assert_allclose(BEV.metres_to_continuous(np.array([-19.75, 39.75])), [0.8, 0.8])


def test_our_square_covers_80_cells_in_the_infer_grid():
    corners = np.array([[-20.0, 40.0], [19.999, 0.001]])
    (r0, c0), (r1, c1) = INFER.metres_to_cells(corners)
    assert (r0, c0, r1, c1) == (176, 88, 255, 167)
    assert r1 - r0 + 1 == 80 and c1 - c0 + 1 == 80


def test_metres_round_trip_and_like(rng):
    xz = rng.uniform([-60, -5], [60, 120], size=(200, 2))
    np.testing.assert_allclose(INFER.continuous_to_metres(INFER.metres_to_continuous(xz)), xz, atol=1e-9)
    like = InferGrid.like(BEV)
    np.testing.assert_allclose(like.metres_to_continuous(xz), BEV.metres_to_continuous(xz), atol=1e-9)
    np.testing.assert_array_equal(like.contains(xz), BEV.contains(xz))


def test_resample_places_a_hot_cell():
    img = np.zeros((1, 128, 128), np.float32)
    img[0, 96, 64] = 1.0  # centre (0.15625, 9.84375)
    out = resample(img, BEV, INFER, mode="nearest")[0]
    assert out.shape == (256, 256)
    assert np.argwhere(out > 0).tolist() == [[236, 128]]
    # everything the native grid does not see is zero
    full = resample(np.ones((1, 128, 128), np.float32), BEV, INFER, mode="nearest")[0]
    assert full[176:256, 88:168].min() == 1.0 and full.sum() == 80 * 80


def test_resample_identity_and_bilinear_native(rng):
    img = rng.random((3, 2, 128, 128)).astype(np.float32)
    same = resample(img, BEV, BEV, np.broadcast_to(np.eye(4), (3, 4, 4)))
    np.testing.assert_allclose(same, img, atol=1e-5)


def test_resample_ego_translation_shifts_rows():
    # the ego drove 2.5 m forward between frame k and the reference frame: ref_T_k moves
    # points 2.5 m towards the camera, i.e. 8 native rows down the image
    T = np.eye(4)
    T[2, 3] = -2.5
    img = np.zeros((1, 128, 128), np.float32)
    img[0, 40, 10] = 1.0
    out = resample(img, BEV, BEV, T[None])[0]
    assert np.argwhere(out > 0.5).tolist() == [[48, 10]]
    np.testing.assert_allclose(transform_points_xz(T, np.array([[1.0, 10.0]])), [[1.0, 7.5]])


def test_ground_transforms_identity_at_reference(rng):
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 2, 3] = np.arange(5) * 1.0  # driving forward 1 m per frame
    T = ground_transforms(poses, np.arange(5), 4)
    np.testing.assert_allclose(T[4], np.eye(4))
    # a point 10 m ahead at frame 0 is 6 m ahead at frame 4
    np.testing.assert_allclose(transform_points_xz(T[0], np.array([[0.0, 10.0]])), [[0.0, 6.0]])
    with pytest.raises(BevappsError, match="poses"):
        ground_transforms(poses, np.arange(6), 4)


def test_bad_grid_arguments():
    with pytest.raises(BevappsError, match="valid: native, infer"):
        output_grid("stretch", BEV)
    with pytest.raises(BevappsError, match="InferGrid.size"):
        InferGrid(size=0)
    with pytest.raises(BevappsError, match=r"\(B, C, 128, 128\)"):
        resample(np.zeros((1, 64, 64), np.float32), BEV, INFER)
