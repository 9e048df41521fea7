"""Test-time flip averaging (layout.network.flip_average) on a small seeded network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from layout.network.flip_average import occupancy_probabilities
from layout.images import load_image
from layout.network.monolayout import monolayout_road_vehicle


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return monolayout_road_vehicle(128).eval()


def _image(seed: int) -> torch.Tensor:
    return torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(seed))


def test_without_flip_it_is_the_softmax_of_the_logits(model):
    x = _image(1)
    probs = occupancy_probabilities(model, x)
    with torch.no_grad():
        logits = model.logits(x)
    for kind in ("road", "vehicle"):
        np.testing.assert_allclose(probs[kind], torch.softmax(logits[kind], 1)[:, 1].numpy(), atol=1e-6)
        assert probs[kind].shape == (2, 32, 32) and probs[kind].dtype == np.float32


def test_flip_average_is_the_mean_with_the_mirrored_back_mirror_layout(model):
    x = _image(2)
    with torch.no_grad():
        plain = occupancy_probabilities(model, x)
        mirror = occupancy_probabilities(model, torch.flip(x, dims=[3]))
        both = occupancy_probabilities(model, x, flip_average=True)
    for kind in ("road", "vehicle"):
        # mirrored back across the grid's columns (lateral x), not its rows (depth)
        np.testing.assert_allclose(both[kind], 0.5 * (plain[kind] + mirror[kind][:, :, ::-1]), atol=1e-5)
        assert not np.allclose(both[kind], plain[kind], atol=1e-4)


def test_flip_averaged_layouts_are_mirror_equivariant(model):
    x = _image(3)
    with torch.no_grad():
        a = occupancy_probabilities(model, x, flip_average=True)
        b = occupancy_probabilities(model, torch.flip(x, dims=[3]), flip_average=True)
        sym = occupancy_probabilities(model, 0.5 * (x + torch.flip(x, dims=[3])), flip_average=True)
    for kind in ("road", "vehicle"):
        np.testing.assert_allclose(b[kind], a[kind][:, :, ::-1], atol=1e-5)
        # a mirror-symmetric image gives a mirror-symmetric layout
        np.testing.assert_allclose(sym[kind], sym[kind][:, :, ::-1], atol=1e-5)


def test_predict_follows_the_model_setting(model):
    rng = np.random.default_rng(4)
    image = rng.integers(0, 256, size=(96, 200, 3), dtype=np.uint8)
    model.flip_average = True
    try:
        averaged = model.predict(image)
    finally:
        model.flip_average = False
    plain = model.predict(image)
    x = torch.from_numpy(load_image(image, 128, 128))[None]
    with torch.no_grad():
        expected = occupancy_probabilities(model, x.float(), flip_average=True)
    np.testing.assert_allclose(averaged.vehicle, expected["vehicle"][0], atol=1e-6)
    assert not np.allclose(averaged.vehicle, plain.vehicle, atol=1e-4)


def test_the_commands_flip_average_the_packaged_model_only_by_default(tmp_path):
    from bevapps.commands.common import load_layout_model

    assert load_layout_model(None).flip_average is True
    assert load_layout_model(None, flip_average=False).flip_average is False
    torch.manual_seed(0)
    path = monolayout_road_vehicle(128).save(tmp_path / "small.pt")
    assert load_layout_model(path).flip_average is False
    assert load_layout_model(path, flip_average=True).flip_average is True
