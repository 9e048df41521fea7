"""The layout network over image files in one process or in two: the same layouts, bad files
skipped with a warning naming them, bad arguments refused. A small random road+vehicle network
(128 px input), seeded; CPU."""

from __future__ import annotations

import numpy as np
import pytest

from bevapps.layout_workers import predict_layouts
from bevcore.errors import BevappsError

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    from PIL import Image

    folder = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(0)
    paths = []
    for i in range(7):
        path = folder / f"{i:06d}.png"
        Image.fromarray(rng.integers(0, 255, (64, 200, 3), dtype=np.uint8)).save(path)
        paths.append(path)
    paths[4].write_bytes(b"not a png")  # one unreadable frame
    return paths


@pytest.fixture(scope="module")
def model():
    from layout import MonoLayout
    from layout.model_config import MonoLayoutConfig

    torch.manual_seed(0)
    m = MonoLayout(MonoLayoutConfig(kinds=("road", "vehicle"), input_height_px=128, input_width_px=128))
    m.flip_average = True
    return m.optimise_for_inference()


def test_two_workers_give_the_layouts_of_one(images, model):
    with pytest.warns(UserWarning, match="000004.png"):
        road1, vehicle1 = predict_layouts(model, images, batch_size=3, workers=1)
    done = []
    with pytest.warns(UserWarning, match="000004.png"):
        road2, vehicle2 = predict_layouts(model, images, batch_size=3, workers=2, on_batch=done.append)
    assert road1.shape == vehicle1.shape == (7, 32, 32)
    assert sorted(done) == [1, 3, 3]  # every batch reported once: 3 + 3 + 1 images
    np.testing.assert_array_equal(road1, road2)  # the same batches in each process: the same floats
    np.testing.assert_array_equal(vehicle1, vehicle2)
    assert not road1[4].any() and not vehicle1[4].any()  # the unreadable frame is empty
    assert road1[3].any() and np.isfinite(vehicle1).all()


@pytest.mark.parametrize("kw, message", [({"batch_size": 0}, "batch_size"), ({"workers": 0}, "workers"),
                                         ({"workers": True}, "workers")], ids=["batch", "workers", "bool"])
def test_bad_arguments(images, model, kw, message):
    with pytest.raises(BevappsError, match=message):
        predict_layouts(model, images, **kw)
