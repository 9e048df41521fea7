import numpy as np
import pytest

from layout import BevappsError, BevGrid, Layout


def test_valid_layout():
    lay = Layout.empty(frame=3, time_s=0.3)
    assert lay.road.shape == (128, 128) and lay.frame == 3


@pytest.mark.parametrize(
    ("road", "match"),
    [
        (np.zeros((64, 64), np.float32), "shape"),
        (np.zeros((128, 128), np.float64), "float32"),
        (np.full((128, 128), np.nan, np.float32), "non-finite"),
        (np.full((128, 128), 1.5, np.float32), r"\[0, 1\]"),
        ([[0.0]], "numpy array"),
    ],
    ids=["shape", "dtype", "nan", "range", "list"],
)
def test_invalid_layout(road, match):
    with pytest.raises(BevappsError, match=match):
        Layout(road=road, vehicle=np.zeros((128, 128), np.float32), grid=BevGrid())


def test_negative_frame():
    z = np.zeros((128, 128), np.float32)
    with pytest.raises(BevappsError, match="frame"):
        Layout(z, z, frame=-1)
