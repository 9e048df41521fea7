"""MonoLayout: architecture and official weight folders (pre-processing, checkpoints: test_monolayout_io.py).

No official checkpoint can be downloaded here, so the official format is written out by
hand below from the official code's module names (``Encoder.resnet_encoder.encoder`` = a
torchvision resnet18 *with* its ``fc``, ``Encoder.conv1/conv2`` = ``Conv3x3`` (``.conv``),
``Decoder.decoder`` = a ``ModuleList`` of 5 × [conv, BN, ReLU, conv, BN] + ``Conv3x3``, and
``Discriminator.main``), plus the unused keys that old checkpoints carry (``fc_mu``,
``fc_sigma``, ``fc`` in the encoder; ``conv_mu``, ``conv_log_sigma`` in the decoder). The
network is checked against a functional re-implementation of the official forward pass
that reads those official keys directly.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from bevcore.errors import BevappsError
from layout import BevGrid, InputFormatError, Layout, MonoLayout
from layout.images import load_image
from layout.model_config import MonoLayoutConfig
from layout.network.monolayout import monolayout_road, monolayout_road_vehicle, monolayout_vehicle
from layout.network.official import load_official_discriminator

from .test_resnet import torchvision_resnet18_keys

DECODER_CHANNELS = (256, 128, 64, 32, 16)
BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


# -- the official file format, by hand -----------------------------------------------------------


def _bn(prefix: str, c: int) -> list[tuple[str, tuple[int, ...]]]:
    return [(f"{prefix}.{n}", () if n == "num_batches_tracked" else (c,)) for n in BN]


def official_encoder_keys(height: int, width: int, old_extras: bool = True) -> list[tuple[str, tuple[int, ...]]]:
    keys = [(f"resnet_encoder.encoder.{k}", s) for k, s in torchvision_resnet18_keys()]  # incl. unused fc.*
    keys += [("conv1.conv.weight", (128, 512, 3, 3)), ("conv1.conv.bias", (128,)),
             ("conv2.conv.weight", (128, 128, 3, 3)), ("conv2.conv.bias", (128,))]
    if old_extras:  # the fully connected layers of early versions of the official Encoder
        features_in = (height // 64) * (width // 64) * 128
        for name in ("fc_mu", "fc_sigma", "fc"):
            keys += [(f"{name}.weight", (2048, features_in)), (f"{name}.bias", (2048,))]
    return keys


def official_decoder_keys(old_extras: bool = True) -> list[tuple[str, tuple[int, ...]]]:
    keys = []
    c_in = 128
    for j, c in enumerate(DECODER_CHANNELS):  # official loop i = 4 … 0, five modules per stage
        keys += [(f"decoder.{5 * j}.weight", (c, c_in, 3, 3)), (f"decoder.{5 * j}.bias", (c,)),
                 *_bn(f"decoder.{5 * j + 1}", c),
                 (f"decoder.{5 * j + 3}.weight", (c, c, 3, 3)), (f"decoder.{5 * j + 3}.bias", (c,)),
                 *_bn(f"decoder.{5 * j + 4}", c)]
        c_in = c
    keys += [("decoder.25.conv.weight", (2, 16, 3, 3)), ("decoder.25.conv.bias", (2,))]
    if old_extras:
        for name in ("conv_mu", "conv_log_sigma"):
            keys += [(f"{name}.weight", (128, 128, 3, 3)), (f"{name}.bias", (128,))]
    return keys


def official_discriminator_keys() -> list[tuple[str, tuple[int, ...]]]:
    return [("main.0.weight", (8, 2, 3, 3)), ("main.2.weight", (16, 8, 3, 3)), *_bn("main.3", 16),
            ("main.5.weight", (32, 16, 3, 3)), *_bn("main.6", 32), ("main.8.weight", (8, 32, 3, 3)),
            *_bn("main.9", 8), ("main.11.weight", (1, 8, 3, 3))]


def random_official_state(keys, seed: int) -> dict[str, torch.Tensor]:
    """He-initialised weights and plausible BN statistics, so activations stay O(1)."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, shape in keys:
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(1000)
        elif k.endswith("running_var"):
            state[k] = torch.rand(shape, generator=g) + 0.5
        elif k.endswith("running_mean") or k.endswith("bias"):
            state[k] = 0.1 * torch.randn(shape, generator=g)
        elif len(shape) == 1:  # BN weight
            state[k] = 1 + 0.1 * torch.randn(shape, generator=g)
        else:
            fan_in = math.prod(shape[1:])
            state[k] = torch.randn(shape, generator=g) * math.sqrt(2 / fan_in)
    return state


def write_official_folder(folder: Path, kind: str, size: int = 128, seed: int = 0) -> dict[str, dict]:
    """kind: "vehicle" / "road" (decoder.pth) or "both" (static_ + dynamic_decoder.pth)."""
    folder.mkdir(parents=True, exist_ok=True)
    encoder = random_official_state(official_encoder_keys(size, size), seed)
    encoder["height"] = size
    encoder["width"] = size
    files = {"encoder.pth": encoder, "discriminator.pth": random_official_state(official_discriminator_keys(), 9)}
    names = ["decoder.pth"] if kind != "both" else ["static_decoder.pth", "dynamic_decoder.pth"]
    for i, name in enumerate(names):
        files[name] = random_official_state(official_decoder_keys(), seed + 1 + i)
    for name, state in files.items():
        torch.save(state, folder / name)
    return files


# -- a functional re-implementation of the official forward pass ------------------------------------


def _bnf(x, s, p):
    return F.batch_norm(x, s[f"{p}.running_mean"], s[f"{p}.running_var"], s[f"{p}.weight"], s[f"{p}.bias"],
                        False, 0.0, 1e-5)


def _reflect_conv(x, s, p):
    return F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), s[f"{p}.weight"], s[f"{p}.bias"])


def official_encoder_forward(s, x):
    e = "resnet_encoder.encoder"
    x = (x - 0.45) / 0.225
    x = F.relu(_bnf(F.conv2d(x, s[f"{e}.conv1.weight"], stride=2, padding=3), s, f"{e}.bn1"))
    x = F.max_pool2d(x, 3, 2, 1)
    for stage in (1, 2, 3, 4):
        for block in (0, 1):
            p = f"{e}.layer{stage}.{block}"
            stride = 2 if stage > 1 and block == 0 else 1
            out = F.relu(_bnf(F.conv2d(x, s[f"{p}.conv1.weight"], stride=stride, padding=1), s, f"{p}.bn1"))
            out = _bnf(F.conv2d(out, s[f"{p}.conv2.weight"], padding=1), s, f"{p}.bn2")
            if f"{p}.downsample.0.weight" in s:
                x = _bnf(F.conv2d(x, s[f"{p}.downsample.0.weight"], stride=stride), s, f"{p}.downsample.1")
            x = F.relu(out + x)
    x = F.max_pool2d(_reflect_conv(x, s, "conv1.conv"), 2)
    return F.max_pool2d(_reflect_conv(x, s, "conv2.conv"), 2)


def official_decoder_forward(s, x):
    for j in range(5):
        i = 5 * j
        x = F.relu(_bnf(F.conv2d(x, s[f"decoder.{i}.weight"], s[f"decoder.{i}.bias"], padding=1), s,
                        f"decoder.{i + 1}"))
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        x = _bnf(F.conv2d(x, s[f"decoder.{i + 3}.weight"], s[f"decoder.{i + 3}.bias"], padding=1), s,
                 f"decoder.{i + 4}")
    return _reflect_conv(x, s, "decoder.25.conv")


def official_preprocess(path: Path, width: int, height: int) -> torch.Tensor:
    """The official test.py: PIL RGB, LANCZOS resize, torchvision ToTensor (uint8 → float / 255)."""
    img = Image.open(path).convert("RGB").resize((width, height), Image.LANCZOS)
    return torch.from_numpy(np.array(img)).permute(2, 0, 1).contiguous().float().div(255).unsqueeze(0)


def make_official_folders(tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    """A one-kind (vehicle) and a road+vehicle official folder of random weights."""
    root = tmp_path_factory.mktemp("official")
    return {
        "vehicle": (root / "vehicle", write_official_folder(root / "vehicle", "vehicle", seed=0)),
        "both": (root / "both", write_official_folder(root / "both", "both", seed=3)),
    }


def make_image_file(tmp_path_factory) -> Path:
    """A 200×150 RGB PNG of noise with a red block."""
    rng = np.random.default_rng(4)
    path = tmp_path_factory.mktemp("img") / "frame.png"
    a = rng.integers(0, 256, (150, 200, 3), dtype=np.uint8)
    a[40:90, 60:160] = (200, 30, 30)
    Image.fromarray(a).save(path)
    return path


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    return make_official_folders(tmp_path_factory)


@pytest.fixture(scope="module")
def image_file(tmp_path_factory) -> Path:
    return make_image_file(tmp_path_factory)


# -- architecture ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("factory", "kinds", "side"),
    [(monolayout_road, ("road",), 128), (monolayout_vehicle, ("vehicle",), 128),
     (monolayout_road_vehicle, ("road", "vehicle"), 128), (monolayout_road_vehicle, ("road", "vehicle"), 256)],
    ids=["road-128", "vehicle-128", "both-128", "both-256"],
)
def test_layout_side_is_a_quarter_of_the_input_side(factory, kinds, side):
    model = factory(side).eval()
    with torch.inference_mode():
        out = model.logits(torch.rand(1, 3, side, side))
    assert tuple(out) == kinds
    assert all(v.shape == (1, 2, side // 4, side // 4) and v.dtype == torch.float32 for v in out.values())
    assert model.grid == BevGrid(size=side // 4, range_m=40.0)


def test_512_px_gives_128_cells():
    model = monolayout_road_vehicle(512).eval()
    with torch.inference_mode():
        out = model.logits(torch.rand(1, 3, 512, 512))
    assert {k: tuple(v.shape) for k, v in out.items()} == {"road": (1, 2, 128, 128), "vehicle": (1, 2, 128, 128)}
    assert model.grid.size == 128 and model.grid.res_m == pytest.approx(40 / 128)


@pytest.mark.slow
def test_1024_px_gives_256_cells():
    model = monolayout_vehicle(1024).eval()
    with torch.inference_mode():
        assert model.logits(torch.rand(1, 3, 1024, 1024))["vehicle"].shape == (1, 2, 256, 256)


def test_rectangular_input():
    model = MonoLayout(MonoLayoutConfig(kinds=("road",), input_height_px=128, input_width_px=256)).eval()
    with torch.inference_mode():
        assert model.logits(torch.rand(2, 3, 128, 256))["road"].shape == (2, 2, 32, 64)
    with pytest.raises(BevappsError, match="not square"):
        model.grid


def test_road_and_vehicle_share_one_encoder():
    model = monolayout_road_vehicle(128)
    names = [k for k in model.state_dict() if k.startswith("encoder.")]
    assert names and all(not k.startswith(("decoders.road.encoder", "decoders.vehicle.encoder"))
                         for k in model.state_dict())
    assert sorted(model.decoders) == ["road", "vehicle"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"input_height_px": 96}, "height must be a positive multiple of 128"),
     ({"input_width_px": 320}, "width must be a positive multiple of 128"),
     ({"kinds": ("car",)}, "unknown layout kind"),
     ({"range_m": -1.0}, "range_m must be positive")],
    ids=["height-96", "width-320", "bad-kind", "negative-range"],
)
def test_bad_config(kwargs, message):
    with pytest.raises(BevappsError, match=message):
        MonoLayoutConfig(**kwargs)


@pytest.mark.parametrize("shape", [(1, 3, 160, 160), (1, 3, 128, 100), (3, 128, 128), (1, 1, 128, 128)],
                         ids=["160-multiple-of-32-only", "width-100", "no-batch", "one-channel"])
def test_logits_rejects_bad_inputs(shape):
    with pytest.raises(BevappsError):
        monolayout_vehicle(128).logits(torch.rand(shape))


# -- official weights -----------------------------------------------------------------------------------


def test_official_single_kind_folder_matches_the_official_forward(official, image_file):
    folder, files = official["vehicle"]
    model = MonoLayout.from_official(folder, kind="vehicle")
    assert not model.training and model.device.type == "cpu" and model.kinds == ("vehicle",)
    assert (model.config.input_height_px, model.config.input_width_px) == (128, 128)

    x = official_preprocess(image_file, 128, 128)
    with torch.inference_mode():
        ours = model.logits(x)["vehicle"]
        ref = official_decoder_forward(files["decoder.pth"], official_encoder_forward(files["encoder.pth"], x))
    assert ours.shape == (1, 2, 32, 32)
    assert ref.abs().max() > 0.1  # the check is not vacuous
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)

    layout = model.predict(image_file)
    assert isinstance(layout, Layout) and layout.grid == BevGrid(32, 40.0)
    expected = torch.softmax(ref, dim=1)[0, 1].numpy()
    np.testing.assert_allclose(layout.vehicle, expected, atol=1e-5)
    assert 0.0 < layout.vehicle.mean() < 1.0
    assert not layout.road.any()  # a vehicle-only model gives an empty road grid


def test_official_road_vehicle_folder(official, image_file):
    folder, files = official["both"]
    both = MonoLayout.from_official(folder)
    assert both.kinds == ("road", "vehicle")
    x = official_preprocess(image_file, 128, 128)
    with torch.inference_mode():
        features = official_encoder_forward(files["encoder.pth"], x)
        ours = both.logits(x)
        torch.testing.assert_close(ours["road"], official_decoder_forward(files["static_decoder.pth"], features),
                                   rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(ours["vehicle"],
                                   official_decoder_forward(files["dynamic_decoder.pth"], features),
                                   rtol=1e-4, atol=1e-4)
    vehicle_only = MonoLayout.from_official(folder, kind="vehicle")
    assert vehicle_only.kinds == ("vehicle",)
    with torch.inference_mode():
        torch.testing.assert_close(vehicle_only.logits(x)["vehicle"], ours["vehicle"])
    lay = both.predict(image_file)
    assert lay.road.any() or lay.vehicle.any()


def test_official_unused_keys_are_filtered_and_listed(official):
    model = MonoLayout.from_official(official["vehicle"][0], kind="road")
    ignored = model.ignored_keys
    assert {"fc_mu.weight", "fc_sigma.bias", "fc.weight", "resnet_encoder.encoder.fc.weight"} <= set(
        ignored["encoder.pth"])
    assert ignored["decoder.pth"] == ["conv_log_sigma.bias", "conv_log_sigma.weight", "conv_mu.bias",
                                      "conv_mu.weight"]


def test_official_folder_round_trip(tmp_path, image_file):
    torch.manual_seed(0)
    model = monolayout_road_vehicle(128).eval()
    written = model.save_official(tmp_path / "w")
    assert sorted(p.name for p in written) == ["dynamic_decoder.pth", "encoder.pth", "static_decoder.pth"]
    enc = torch.load(tmp_path / "w" / "encoder.pth", map_location="cpu", weights_only=True)
    assert enc["height"] == 128 and enc["width"] == 128
    expected_keys = [k for k, _ in official_encoder_keys(128, 128, old_extras=False)
                     if not k.startswith("resnet_encoder.encoder.fc.")]
    assert sorted(k for k in enc if k not in ("height", "width")) == sorted(expected_keys)
    dec = torch.load(tmp_path / "w" / "static_decoder.pth", map_location="cpu", weights_only=True)
    assert sorted(dec) == sorted(k for k, _ in official_decoder_keys(old_extras=False))
    again = MonoLayout.from_official(tmp_path / "w")
    x = load_image(image_file, 128, 128)[None]
    with torch.inference_mode():
        a, b = model.logits(torch.from_numpy(x)), again.logits(torch.from_numpy(x))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def _copy_folder(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


class NotAWeight:
    """Pickled by reference: weights_only loading must refuse it."""

    def __reduce__(self):
        return (print, ("this would run on load",))


@pytest.mark.parametrize(
    ("case", "kind", "bad_file", "message"),
    [
        pytest.param("no-encoder", "vehicle", "encoder.pth", "weights file not found", id="no-encoder"),
        pytest.param("no-decoder", "vehicle", "decoder.pth", "no decoder file", id="no-decoder"),
        pytest.param("no-kind", None, "decoder.pth", "pass kind='road' or kind='vehicle'", id="no-kind"),
        pytest.param("missing-key", "vehicle", "decoder.pth", "1 missing key(s): decoder.3.weight",
                     id="missing-key"),
        pytest.param("mis-shaped", "vehicle", "encoder.pth",
                     "conv2.conv.weight: file (128, 128, 1, 1), expected (128, 128, 3, 3)", id="mis-shaped"),
        pytest.param("bn-missing", "vehicle", "encoder.pth",
                     "resnet_encoder.encoder.layer2.0.downsample.1.running_var", id="bn-missing"),
        pytest.param("no-height", "vehicle", "encoder.pth", "missing the integer 'height' entry", id="no-height"),
        pytest.param("float-width", "vehicle", "encoder.pth", "'width' must be an integer", id="float-width"),
        pytest.param("size-not-128", "vehicle", "encoder.pth", "multiple of 128", id="size-not-128"),
        pytest.param("pickled-code", "vehicle", "decoder.pth", "refused", id="pickled-code"),
        pytest.param("not-torch", "vehicle", "decoder.pth", "cannot read PyTorch weights", id="not-torch"),
        pytest.param("not-a-dict", "vehicle", "decoder.pth", "expected a state dict", id="not-a-dict"),
    ],
)
def test_bad_official_folders_name_the_file(official, tmp_path, case, kind, bad_file, message):
    folder = _copy_folder(official["vehicle"][0], tmp_path / "w")
    enc_path, dec_path = folder / "encoder.pth", folder / "decoder.pth"
    enc = torch.load(enc_path, weights_only=True)
    dec = torch.load(dec_path, weights_only=True)
    if case == "no-encoder":
        enc_path.unlink()
    elif case == "no-decoder":
        dec_path.unlink()
    elif case == "missing-key":
        del dec["decoder.3.weight"]
        torch.save(dec, dec_path)
    elif case == "mis-shaped":
        enc["conv2.conv.weight"] = torch.zeros(128, 128, 1, 1)
        torch.save(enc, enc_path)
    elif case == "bn-missing":
        del enc["resnet_encoder.encoder.layer2.0.downsample.1.running_var"]
        torch.save(enc, enc_path)
    elif case == "no-height":
        del enc["height"]
        torch.save(enc, enc_path)
    elif case == "float-width":
        enc["width"] = 128.0
        torch.save(enc, enc_path)
    elif case == "size-not-128":
        enc["height"] = enc["width"] = 160
        torch.save(enc, enc_path)
    elif case == "pickled-code":
        torch.save({"decoder.0.weight": NotAWeight()}, dec_path)
    elif case == "not-torch":
        dec_path.write_bytes(b"not a checkpoint")
    elif case == "not-a-dict":
        torch.save([torch.zeros(1)], dec_path)
    with pytest.raises(InputFormatError) as err:
        MonoLayout.from_official(folder, kind=kind)
    text = str(err.value)
    assert message in text
    assert err.value.path is not None and Path(err.value.path).name == bad_file


def test_missing_folder():
    with pytest.raises(InputFormatError, match="weights folder not found"):
        MonoLayout.from_official("/nonexistent/monolayout")


def test_official_discriminator_loads(official):
    disc = load_official_discriminator(official["vehicle"][0] / "discriminator.pth").eval()
    with torch.no_grad():
        out = disc(torch.softmax(torch.randn(2, 2, 128, 128), 1))
    assert out.shape == (2, 1, 8, 8)
    assert (out < 0).any() or (out > 1).any()  # logits: no trailing sigmoid
