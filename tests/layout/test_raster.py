import numpy as np
import pytest

from layout import BevappsError, BevGrid
from layout.raster import box_corners_xz_m, rasterise_boxes

G = BevGrid()


def test_hand_worked_car_along_z():
    """A 4 m × 2 m car at x = 0, z = 10 m, rotation_y = −π/2 (length along +z).

    It spans x ∈ [−1, 1], z ∈ [8, 12]. Columns: (x + 20) / 0.3125 ∈ [60.8, 67.2]; the cells
    whose centre c + 0.5 lies inside are 61 … 66. Rows: (40 − z) / 0.3125 ∈ [89.6, 102.4];
    centres r + 0.5 inside: rows 90 … 101. So exactly 12 × 6 = 72 cells.
    """
    r = rasterise_boxes([[0.0, 10.0]], [[4.0, 2.0]], [-np.pi / 2], G)
    expected = np.zeros(G.shape, bool)
    expected[90:102, 61:67] = True
    assert np.array_equal(r.label_image > 0, expected)
    assert np.array_equal(r.occupancy, expected.astype(np.float32))
    assert r.label_image.max() == 1 and r.label_image.dtype == np.int32


def test_rotation_zero_is_along_x():
    # length along x: x ∈ [−2, 2] → cols (18/0.3125 = 57.6 … 70.4) → 58 … 69; z ∈ [9, 11] → rows 92.8 … 99.2 → 93 … 98
    r = rasterise_boxes([[0.0, 10.0]], [[4.0, 2.0]], [0.0], G)
    rows, cols = np.nonzero(r.label_image)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (93, 98, 58, 69)


def test_corners_convex_and_rotated():
    c = box_corners_xz_m(np.array([[1.0, 5.0]]), np.array([[4.0, 2.0]]), np.array([-np.pi / 2]))[0]
    np.testing.assert_allclose(sorted(map(tuple, np.round(c, 9))), [(0, 3), (0, 7), (2, 3), (2, 7)], atol=1e-9)


def test_subcell_matches_exact_centre_test(rng):
    """Random boxes: a cell is filled iff its centre lies inside the footprint."""
    centres = G.cell_centres_m()
    for _ in range(50):
        c = rng.uniform([-18, 2], [18, 38], (1, 2))
        s = rng.uniform([1.0, 0.5], [8.0, 3.0], (1, 2))
        y = rng.uniform(-np.pi, np.pi, 1)
        d = centres - c[0]
        along = d[..., 0] * np.cos(y[0]) - d[..., 1] * np.sin(y[0])
        across = d[..., 0] * np.sin(y[0]) + d[..., 1] * np.cos(y[0])
        exact = (np.abs(along) <= s[0, 0] / 2) & (np.abs(across) <= s[0, 1] / 2)
        assert np.array_equal(rasterise_boxes(c, s, y, G).label_image > 0, exact)


def test_overlap_nearest_owns_and_max_value():
    r = rasterise_boxes([[0, 10], [0, 11]], [[4, 2], [4, 2]], [-np.pi / 2, -np.pi / 2], G, values=[0.9, 0.6])
    shared = (r.label_image > 0) & (r.occupancy > 0)
    # cells covered by both boxes belong to box 0 (nearer) and carry the larger value 0.9
    rows = np.arange(90, 98)  # z ∈ [9, 12]
    assert (r.label_image[rows, 63] == 1).all()
    assert np.isclose(r.occupancy[rows, 63], 0.9).all()
    assert (r.label_image[87, 63] == 2) and np.isclose(r.occupancy[87, 63], 0.6)
    assert shared.sum() == (r.label_image > 0).sum()


def test_clipped_and_off_grid_boxes():
    r = rasterise_boxes([[0, 0.5], [100, 10], [0, -30]], [[4, 2]] * 3, [-np.pi / 2] * 3, G)
    assert set(np.unique(r.label_image)) == {0, 1}
    assert (r.label_image[-1] == 1).any()  # the box straddling z = 0 is cut at the bottom row


def test_empty():
    r = rasterise_boxes(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), G)
    assert r.occupancy.sum() == 0 and r.label_image.sum() == 0


def test_monolayout_compat_truncation():
    """The official generator truncates to whole cells before drawing.

    x = 0.2, z = 10.2, l = 4.0, w = 1.9, rotation_y = −π/2 at 0.3125 m/cell: centre column
    int(0.2 / 0.3125 + 64) = 64, centre row 128 − int(10.2 / 0.3125 = 32.64) = 96, length
    int(12.8) = 12 and width int(6.08) = 6 cells. The polygon's corners are the integer
    points columns 64 ± 3, rows 96 ± 6, and Pillow fills the pixels on its boundary too:
    columns 61 … 67, rows 90 … 102, 7 × 13 = 91 cells.
    The exact footprint (x ∈ [−0.75, 1.15], z ∈ [8.2, 12.2]) instead covers the cell centres
    of columns 62 … 67 and rows 89 … 101: 6 × 13 = 78 cells.
    """
    args = ([[0.2, 10.2]], [[4.0, 1.9]], [-np.pi / 2], G)
    compat = rasterise_boxes(*args, mode="monolayout_compat").label_image > 0
    expected = np.zeros(G.shape, bool)
    expected[90:103, 61:68] = True
    assert np.array_equal(compat, expected)
    exact = np.zeros(G.shape, bool)
    exact[89:102, 62:68] = True
    assert np.array_equal(rasterise_boxes(*args).label_image > 0, exact)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"size_lw_m": [[-1, 2]]}, "non-negative"),
        ({"centre_xz_m": [[np.nan, 2]]}, "non-finite"),
        ({"values": [1.5]}, r"\[0, 1\]"),
        ({"mode": "fancy"}, "valid modes: subcell, monolayout_compat"),
        ({"yaw_rad": [0.0, 1.0]}, "shape|K"),
    ],
    ids=["negative-size", "nan", "value-range", "unknown-mode", "shape"],
)
def test_bad_boxes(kwargs, match):
    args = {"centre_xz_m": [[0, 10]], "size_lw_m": [[4, 2]], "yaw_rad": [0.0], "grid": G}
    args.update(kwargs)
    with pytest.raises(BevappsError, match=match):
        rasterise_boxes(**args)
