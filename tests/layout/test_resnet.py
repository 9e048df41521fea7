"""ResNet-18 written without torchvision: torchvision's state-dict names and shapes."""

from __future__ import annotations

import pytest
import torch

from bevcore.errors import InputFormatError
from layout.network.resnet import check_state_dict, load_resnet_state_dict, resnet18

BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def torchvision_resnet18_keys() -> list[tuple[str, tuple[int, ...]]]:
    """The (key, shape) list of torchvision's ``resnet18().state_dict()``, written out by hand."""

    def bn(prefix: str, c: int) -> list[tuple[str, tuple[int, ...]]]:
        return [(f"{prefix}.{n}", () if n == "num_batches_tracked" else (c,)) for n in BN]

    keys = [("conv1.weight", (64, 3, 7, 7)), *bn("bn1", 64)]
    c_in = 64
    for stage, c in zip((1, 2, 3, 4), (64, 128, 256, 512)):
        for block in (0, 1):
            p = f"layer{stage}.{block}"
            first_in = c_in if block == 0 else c
            keys += [(f"{p}.conv1.weight", (c, first_in, 3, 3)), *bn(f"{p}.bn1", c),
                     (f"{p}.conv2.weight", (c, c, 3, 3)), *bn(f"{p}.bn2", c)]
            if block == 0 and stage > 1:
                keys += [(f"{p}.downsample.0.weight", (c, c_in, 1, 1)), *bn(f"{p}.downsample.1", c)]
        c_in = c
    keys += [("fc.weight", (1000, 512)), ("fc.bias", (1000,))]
    return keys


def random_state(keys: list[tuple[str, tuple[int, ...]]], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, shape in keys:
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(7)
        elif k.endswith("running_var"):
            state[k] = torch.rand(shape, generator=g) + 0.5
        else:
            state[k] = torch.randn(shape, generator=g) * 0.1
    return state


def test_state_dict_keys_and_shapes_equal_torchvision():
    ours = [(k, tuple(v.shape)) for k, v in resnet18().state_dict().items()]
    expected = torchvision_resnet18_keys()
    assert len(expected) == 122
    assert ours == expected


def test_trunk_has_torchvision_keys_without_fc():
    ours = [(k, tuple(v.shape)) for k, v in resnet18(num_classes=None).state_dict().items()]
    assert ours == [kv for kv in torchvision_resnet18_keys() if not kv[0].startswith("fc.")]


def test_torchvision_state_dict_loads_unchanged(tmp_path):
    state = random_state(torchvision_resnet18_keys())
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    loaded = torch.load(path, map_location="cpu", weights_only=True)
    model = resnet18()
    assert load_resnet_state_dict(model, loaded, path) == []
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k]), k
    # ... and strict loading with the plain PyTorch API works as well
    resnet18().load_state_dict(loaded, strict=True)


def test_trunk_drops_fc_and_reports_it():
    model = resnet18(num_classes=None)
    unused = load_resnet_state_dict(model, random_state(torchvision_resnet18_keys()))
    assert unused == ["fc.bias", "fc.weight"]


def test_old_model_zoo_file_without_num_batches_tracked_loads():
    keys = [kv for kv in torchvision_resnet18_keys() if not kv[0].endswith("num_batches_tracked")]
    model = resnet18()
    assert load_resnet_state_dict(model, random_state(keys)) == []
    assert int(model.state_dict()["bn1.num_batches_tracked"]) == 0


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.pop("layer3.0.downsample.0.weight"), "1 missing key(s): layer3.0.downsample.0.weight"),
        (lambda s: s.update({"conv1.weight": torch.zeros(64, 3, 3, 3)}),
         "conv1.weight: file (64, 3, 3, 3), expected (64, 3, 7, 7)"),
        (lambda s: s.update({"fc.bias": [0.0] * 1000}), "fc.bias (list)"),
    ],
    ids=["missing", "mis-shaped", "not-a-tensor"],
)
def test_bad_state_dicts_are_reported_with_the_file(edit, message):
    state = random_state(torchvision_resnet18_keys())
    edit(state)
    with pytest.raises(InputFormatError) as err:
        load_resnet_state_dict(resnet18(), state, "weights/resnet18.pth")
    assert message in str(err.value)
    assert str(err.value).startswith("weights/resnet18.pth: ")


def test_check_state_dict_lists_every_problem():
    state = random_state(torchvision_resnet18_keys())
    for k in ("layer1.0.conv1.weight", "layer2.1.bn2.bias", "layer4.0.conv2.weight"):
        del state[k]
    with pytest.raises(InputFormatError, match="3 missing key"):
        check_state_dict(resnet18(), state, None)


def test_forward_shapes():
    model = resnet18().eval()
    with torch.no_grad():
        assert model(torch.rand(2, 3, 64, 64)).shape == (2, 1000)
        assert model.forward_features(torch.rand(1, 3, 128, 96)).shape == (1, 512, 4, 3)
    with pytest.raises(RuntimeError, match="forward_features"):
        resnet18(num_classes=None)(torch.rand(1, 3, 64, 64))
