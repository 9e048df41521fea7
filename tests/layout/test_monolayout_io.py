"""MonoLayout: pre-processing, predict, our checkpoints, fused inference.

The official weight folders these tests start from are written by hand in
``test_monolayout.py`` (fixtures ``official`` and ``image_file``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from bevcore.errors import BevappsError
from layout import InputFormatError, MonoLayout
from bevcore.checkpoints import load_weights_file
from layout.images import load_image
from layout.network.monolayout import monolayout_road, monolayout_road_vehicle, monolayout_vehicle

from .test_monolayout import make_image_file, make_official_folders, official_preprocess


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    return make_official_folders(tmp_path_factory)


@pytest.fixture(scope="module")
def image_file(tmp_path_factory) -> Path:
    return make_image_file(tmp_path_factory)

# -- pre-processing and predict ------------------------------------------------------------------------


def test_load_image_is_the_official_preprocessing(image_file):
    x = load_image(image_file, 256, 128)  # width 256, height 128: aspect not kept
    assert x.shape == (3, 128, 256) and x.dtype == np.float32
    ref = official_preprocess(image_file, 256, 128)[0].numpy()
    np.testing.assert_array_equal(x, ref)
    bicubic = np.asarray(Image.open(image_file).convert("RGB").resize((256, 128), Image.BICUBIC),
                         np.float32).transpose(2, 0, 1) / 255
    assert np.abs(x - bicubic).max() > 1e-3  # really Lanczos
    assert 0.0 <= x.min() and x.max() <= 1.0


def test_load_image_from_arrays_and_colour_modes(image_file, tmp_path):
    rgb = np.asarray(Image.open(image_file).convert("RGB"))
    from_file = load_image(image_file, 128, 128)
    np.testing.assert_array_equal(load_image(rgb, 128, 128), from_file)
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 77, np.uint8)])
    np.testing.assert_array_equal(load_image(rgba, 128, 128), from_file)  # alpha dropped, like convert("RGB")
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    np.testing.assert_array_equal(load_image(tmp_path / "rgba.png", 128, 128), from_file)
    grey = rgb[..., 0]
    g = load_image(grey, 128, 128)
    assert g.shape == (3, 128, 128)
    np.testing.assert_array_equal(g[0], g[2])
    Image.fromarray(grey).save(tmp_path / "grey.png")
    np.testing.assert_array_equal(load_image(tmp_path / "grey.png", 128, 128), g)


@pytest.mark.parametrize(
    ("source", "error", "message"),
    [(np.zeros((8, 8, 3), np.float32), BevappsError, "uint8"),
     (np.zeros((8, 8, 2), np.uint8), BevappsError, "got shape"),
     (42, BevappsError, "file path or a uint8 numpy array")],
    ids=["float-array", "two-channels", "int"],
)
def test_load_image_rejects(source, error, message):
    with pytest.raises(error, match=message):
        load_image(source, 128, 128)


def test_unreadable_and_missing_image_files_are_named(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG not really")
    with pytest.raises(InputFormatError, match="cannot read image") as err:
        load_image(bad, 128, 128)
    assert err.value.path == str(bad)
    with pytest.raises(InputFormatError, match="image file not found"):
        load_image(tmp_path / "absent.jpg", 128, 128)


def test_predict_lists_batches_and_frames(official, image_file):
    model = MonoLayout.from_official(official["both"][0])
    rgb = np.asarray(Image.open(image_file).convert("RGB"))
    single = model.predict(image_file)
    many = model.predict([image_file, rgb, rgb[::-1].copy()], batch_size=2, frames=[5, 6, 7], frame_rate_hz=10.0)
    assert [m.frame for m in many] == [5, 6, 7]
    assert [m.time_s for m in many] == pytest.approx([0.5, 0.6, 0.7])
    np.testing.assert_allclose(many[0].vehicle, single.vehicle, atol=1e-3)  # batch-size-dependent kernels
    np.testing.assert_allclose(many[1].road, single.road, atol=1e-3)
    assert not np.allclose(many[2].road, single.road)
    assert model.predict([]) == []
    with pytest.raises(BevappsError, match="2 images but 1 frame"):
        model.predict([rgb, rgb], frames=[0])


# -- our checkpoints --------------------------------------------------------------------------------


def test_checkpoint_round_trip_is_atomic_and_weights_only(tmp_path):
    torch.manual_seed(1)
    model = monolayout_road(128)
    path = model.save(tmp_path / "ckpt" / "model.pt")
    assert sorted(p.name for p in path.parent.iterdir()) == ["model.pt"]  # no temp file left
    payload = torch.load(path, map_location="cpu", weights_only=True)
    assert payload["format"] == "bevapps.monolayout" and payload["config"]["kinds"] == ["road"]
    loaded = MonoLayout.load(path)
    assert loaded.config == model.config and not loaded.training
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    assert MonoLayout.from_weights(path).kinds == ("road",)
    with pytest.raises(InputFormatError, match="predicts road, not vehicle"):
        MonoLayout.from_weights(path, "vehicle")


def test_compact_checkpoint_is_int8_within_half_a_step(tmp_path):
    torch.manual_seed(2)
    model = monolayout_road_vehicle(128)
    full, compact = model.save(tmp_path / "full.pt"), model.save_compact(tmp_path / "compact.pt")
    assert compact.stat().st_size < 0.3 * full.stat().st_size
    payload = torch.load(compact, map_location="cpu", weights_only=True)
    packed = payload["state_dict"]
    assert packed["storage"] == "int8-per-channel"
    assert packed["values"]["encoder.trunk.conv1.weight"].dtype == torch.int8
    loaded = MonoLayout.load(compact)
    for k, v in model.state_dict().items():
        w = loaded.state_dict()[k]
        if k in packed["scales"]:  # rounding to the nearest of 255 levels per output channel
            step = packed["scales"][k].reshape(-1, *[1] * (v.ndim - 1))
            assert (w - v).abs().le(step / 2 + 1e-7).all(), k
        else:
            assert torch.equal(v, w), k
    x = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        a, b = model.eval()(x), loaded(x)
    for k in a:
        assert torch.allclose(torch.softmax(a[k], 1), torch.softmax(b[k], 1), atol=0.05), k


def test_corrupt_compact_checkpoint_is_named(tmp_path):
    path = monolayout_road(128).save_compact(tmp_path / "c.pt")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    del payload["state_dict"]["scales"]
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(InputFormatError, match="corrupt compact checkpoint"):
        MonoLayout.load(tmp_path / "bad.pt")


def test_foreign_checkpoint_is_refused(tmp_path):
    torch.save({"state_dict": {}}, tmp_path / "x.pt")
    with pytest.raises(InputFormatError, match="not a bevapps MonoLayout checkpoint"):
        MonoLayout.load(tmp_path / "x.pt")
    torch.save({"format": "bevapps.monolayout", "format_version": 1, "config": {"kinds": ["road"], "colour": 1},
                "state_dict": {}}, tmp_path / "y.pt")
    with pytest.raises(InputFormatError, match=r"unknown model config key\(s\) \['colour'\]"):
        MonoLayout.load(tmp_path / "y.pt")


def test_load_weights_file_returns_plain_dict(official):
    state = load_weights_file(official["vehicle"][0] / "encoder.pth")
    assert state["height"] == 128 and isinstance(state["conv1.conv.weight"], torch.Tensor)


def test_optimise_for_inference_rules():
    model = monolayout_vehicle(128)
    with pytest.raises(BevappsError, match="float16 inference is for CUDA"):
        model.optimise_for_inference(dtype=torch.float16)
    model.optimise_for_inference(dtype=torch.bfloat16)
    assert model.dtype == torch.bfloat16 and not model.training
    lay = model.predict(np.zeros((64, 64, 3), np.uint8))
    assert lay.vehicle.dtype == np.float32


def test_legacy_serialisation_of_old_pytorch_loads(official, tmp_path, image_file):
    """Official files predate PyTorch 1.6's zip format: the legacy format loads with weights_only too."""
    src, files = official["vehicle"]
    dst = tmp_path / "legacy"
    dst.mkdir()
    for name in ("encoder.pth", "decoder.pth"):
        torch.save(files[name], dst / name, _use_new_zipfile_serialization=False)
    a = MonoLayout.from_official(dst, kind="vehicle").predict(image_file)
    b = MonoLayout.from_official(src, kind="vehicle").predict(image_file)
    np.testing.assert_array_equal(a.vehicle, b.vehicle)


def test_import_layout_does_not_import_torch():
    import subprocess
    import sys

    code = ("import sys, layout; assert 'torch' not in sys.modules, 'torch imported'; "
            "layout.MonoLayout; assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])


def test_fused_inference_gives_the_same_logits_and_training_drops_it():
    """optimise_for_inference(fuse=True): batch norm folded, sub-pixel up-sampling, channels-last —
    the same function to float rounding, on weights and batch-norm statistics far from the defaults."""
    torch.manual_seed(3)
    model = monolayout_road_vehicle(128)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    x = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        plain = model.eval().logits(x)
        fused = model.optimise_for_inference().logits(x)
        unfused = model.optimise_for_inference(fuse=False).logits(x)
    for k in plain:
        assert fused[k].shape == plain[k].shape and fused[k].is_contiguous()
        torch.testing.assert_close(fused[k], plain[k], rtol=0, atol=1e-5, msg=k)
        torch.testing.assert_close(unfused[k], plain[k], rtol=0, atol=1e-6, msg=k)
    model.optimise_for_inference()
    model.train()
    assert model._fused is None and model._logits_fn == model.forward
