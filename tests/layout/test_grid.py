import numpy as np
import pytest

from layout import BevappsError, BevGrid


def test_defaults_match_monolayout():
    g = BevGrid()
    assert (g.size, g.range_m, g.res_m) == (128, 40.0, 0.3125)
    assert g.shape == (128, 128)


@pytest.mark.parametrize(
    ("xz", "rc"),
    [
        ((-20.0, 39.999), (0, 0)),  # top-left corner cell: far left, 40 m ahead
        ((19.999, 39.999), (0, 127)),  # top-right
        ((-20.0, 0.001), (127, 0)),  # bottom-left, just ahead of the camera
        ((19.999, 0.001), (127, 127)),  # bottom-right
        ((0.0, 0.1), (127, 64)),  # straight ahead of the ego at the bottom centre
        ((-0.001, 0.1), (127, 63)),
        ((0.0, 0.0), (128, 64)),  # the camera itself sits just below the last row
        ((0.0, 40.0), (0, 64)),  # 40 m ahead is still on the grid (row 0)
        ((0.0, 10.0), (96, 64)),  # 10 m ahead: (40 − 10) / 0.3125 = 96
        ((-1.0, 12.0), (89, 60)),  # (40−12)/0.3125 = 89.6, (−1+20)/0.3125 = 60.8
    ],
    ids=["top-left", "top-right", "bottom-left", "bottom-right", "ego", "ego-left", "camera", "40m", "10m", "frac"],
)
def test_metres_to_cells_hand_worked(xz, rc):
    assert tuple(BevGrid().metres_to_cells(np.array(xz))) == rc


def test_round_trip_all_cells():
    g = BevGrid(64, 32.0)
    r, c = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    rc = np.stack([r, c], -1)
    xz = g.cells_to_metres(rc)
    assert np.array_equal(g.metres_to_cells(xz), rc)
    assert g.contains(xz).all()
    np.testing.assert_allclose(g.continuous_to_metres(g.metres_to_continuous(xz)), xz, atol=1e-12)


def test_cell_centre_values():
    g = BevGrid()
    np.testing.assert_allclose(g.cells_to_metres(np.array([0, 0])), [-20 + 0.15625, 40 - 0.15625])
    np.testing.assert_allclose(g.cells_to_metres(np.array([127, 64])), [0.15625, 0.15625])


def test_contains_half_open_bounds():
    g = BevGrid()
    pts = np.array([[-20, 0.01], [20, 10], [0, 40.01], [0, 0.0], [19.99, 40.0]])
    assert g.contains(pts).tolist() == [True, False, False, False, True]
    assert g.cells_in_bounds(g.metres_to_cells(pts)).tolist() == [True, False, False, False, True]


@pytest.mark.parametrize(("size", "range_m"), [(0, 40.0), (-3, 40.0), (128, 0.0), (128, float("nan")), (1.5, 40.0)])
def test_invalid_grid(size, range_m):
    with pytest.raises(BevappsError):
        BevGrid(size, range_m)


def test_bad_shape():
    with pytest.raises(BevappsError, match=r"\(\.\.\., 2\)"):
        BevGrid().metres_to_cells(np.zeros((3, 3)))


@pytest.mark.parametrize("bad", [[[float("nan"), 10.0]], [[0.0, float("inf")]], [[1.0, 2.0], [float("-inf"), 5.0]]],
                         ids=["nan", "inf", "second-point"])
def test_metres_to_cells_names_non_finite_values(bad):
    with pytest.raises(BevappsError, match=r"xz_m must be finite, got non-finite values \(first at point"):
        BevGrid().metres_to_cells(bad)
