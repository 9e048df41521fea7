"""INFER's SkipLSTMEnDe: official keys and shapes, official checkpoint format, state behaviour, roll-out."""

import numpy as np
import pytest
import torch
import torch.serialization as ser
from torch import nn

from bevcore.errors import BevappsError
from forecast import InferNet
from forecast.inputs.adapter import AdapterConfig
from forecast.inputs.feedback import rollout_input
from forecast.network.infer_net import load_official_checkpoint, save_official_checkpoint



# Keys and shapes of talsperre/INFER Model.py SkipLSTMEnDe(relu, numChannels=5, 256, 256,
# batchnorm=False): convolutions with bias, ConvTranspose2d(in, out, 3, 2, 1, 1) weights
# stored (in, out, 3, 3), ConvLSTMCell.conv = Conv2d(c_in + hidden, 4·hidden, 3).
OFFICIAL_SHAPES = {
    "conv1.weight": (16, 5, 3, 3), "conv1.bias": (16,),
    "conv2.weight": (32, 16, 3, 3), "conv2.bias": (32,),
    "conv3.weight": (64, 32, 3, 3), "conv3.bias": (64,),
    "deconv3.weight": (64, 32, 3, 3), "deconv3.bias": (32,),
    "deconv2.weight": (32, 16, 3, 3), "deconv2.bias": (16,),
    "deconv1.weight": (16, 8, 3, 3), "deconv1.bias": (8,),
    "convlstm.conv.weight": (256, 128, 3, 3), "convlstm.conv.bias": (256,),
    "skip1.conv.weight": (64, 32, 3, 3), "skip1.conv.bias": (64,),
    "skip2.conv.weight": (128, 64, 3, 3), "skip2.conv.bias": (128,),
    "classifier.weight": (1, 8, 1, 1), "classifier.bias": (1,),
}  # fmt: skip


def test_state_dict_matches_official():
    sd = InferNet().state_dict()
    assert {k: tuple(v.shape) for k, v in sd.items()} == OFFICIAL_SHAPES


class _Reference(nn.Module):
    """The official forward pass, written out independently with its in-place ReLU
    (``nn.ReLU(inplace=True)`` applied to the skip hidden states themselves)."""

    def __init__(self, net: InferNet):
        super().__init__()
        self.net = net
        self.act = nn.ReLU(inplace=True)

    def cell(self, m, x, h, c):
        g = m.conv(torch.cat([x, h], 1))
        i, f, o, gg = torch.split(g, m.hidden, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
        return torch.sigmoid(o) * torch.tanh(c), c

    def forward(self, x, s):
        n = self.net
        h, c, h1, c1, h2, c2 = s
        conv1 = nn.functional.max_pool2d(self.act(n.conv1(x)), 2)
        conv2 = nn.functional.max_pool2d(self.act(n.conv2(conv1)), 2)
        conv3 = nn.functional.max_pool2d(self.act(n.conv3(conv2)), 2)
        h, c = self.cell(n.convlstm, conv3, h, c)
        h2, c2 = self.cell(n.skip2, conv2, h2, c2)
        h1, c1 = self.cell(n.skip1, conv1, h1, c1)
        d3 = self.act(n.deconv3(h)) + self.act(h2)  # rectifies h2 in place
        d2 = self.act(n.deconv2(d3)) + self.act(h1)  # rectifies h1 in place
        d1 = self.act(n.deconv1(d2))
        return n.classifier(d1), (h, c, h1, c1, h2, c2)


def _perturb(net: InferNet, seed: int = 0) -> InferNet:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))  # non-zero biases, negative hidden states
    return net.eval()


def test_step_reproduces_the_official_state_behaviour():
    torch.manual_seed(0)
    net = _perturb(InferNet())
    ref = _Reference(net)
    x = torch.rand(5, 2, 5, 32, 32)
    s_net = s_ref = None
    with torch.no_grad():
        for t in range(5):
            out, s_net = net.step(x[t], s_net)
            ref_out, s_ref = ref(x[t], s_ref if s_ref is not None else net.zero_state(x[t]))
            torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-6)
            for a, b in zip(s_net, s_ref):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert (s_net[2] >= 0).all() and (s_net[4] >= 0).all()  # h1, h2 rectified
    assert (s_net[0] < 0).any()  # h is not
    # switching the rectification off changes the outputs from the second frame on
    plain = InferNet(rectify_skip_state=False)
    plain.load_state_dict(net.state_dict())
    plain.eval()
    with torch.no_grad():
        o1, s1 = plain.step(x[0])
        o2, _ = plain.step(x[1], s1)
        r1, rs1 = net.step(x[0])
        r2, _ = net.step(x[1], rs1)
    torch.testing.assert_close(o1, r1)
    assert (o2 - r2).abs().max() > 1e-6


def _save_like_pytorch_04(path, net: InferNet):
    """INFER's train.py checkpoint dict, pre-zip container, storages tagged cuda:0."""
    original = ser.location_tag
    ser.location_tag = lambda storage: "cuda:0"
    try:
        save_official_checkpoint(
            path,
            net,
            epoch=41,
            train_loss=1.25,
            valid_loss=2.5,
            optimizer=torch.optim.Adam(net.parameters(), lr=1e-4),
            legacy_format=True,
        )
    finally:
        ser.location_tag = original
    data = path.read_bytes()
    assert b"cuda:0" in data and not data.startswith(b"PK")  # legacy, GPU-tagged
    # numpy 1.x (which wrote the official files) spells the scalar reconstructor this way
    path.write_bytes(data.replace(b"cnumpy._core.multiarray\nscalar\n", b"cnumpy.core.multiarray\nscalar\n"))


def test_from_official_checkpoint(tmp_path):
    torch.manual_seed(1)
    net = _perturb(InferNet(), seed=1)
    path = tmp_path / "checkpoint_future.tar"
    _save_like_pytorch_04(path, net)
    ckpt = load_official_checkpoint(path)
    assert set(ckpt) == {"epoch", "model_state_dict", "optimizer_state_dict", "train_loss", "valid_loss"}
    assert isinstance(ckpt["valid_loss"], np.float64) and ckpt["epoch"] == 41
    loaded = InferNet.from_official(path)
    assert not loaded.training
    assert all(p.device.type == "cpu" for p in loaded.parameters())
    for k, v in net.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)


def test_checkpoint_errors(tmp_path):
    sd = InferNet().state_dict()
    bad = dict(sd)
    bad.pop("skip1.conv.bias")
    bad["bn1.weight"] = torch.zeros(16)
    torch.save({"epoch": 0, "model_state_dict": bad}, tmp_path / "keys.tar")
    with pytest.raises(BevappsError, match=r"1 missing key\(s\): skip1.conv.bias; 1 unknown key\(s\): bn1.weight"):
        InferNet.from_official(tmp_path / "keys.tar")
    wrong = dict(sd)
    wrong["conv1.weight"] = torch.zeros(16, 4, 3, 3)  # a 4-channel model
    torch.save({"model_state_dict": wrong}, tmp_path / "shape.tar")
    with pytest.raises(BevappsError, match=r"conv1.weight: file \(16, 4, 3, 3\), expected \(16, 5, 3, 3\)"):
        InferNet.from_official(tmp_path / "shape.tar")
    torch.save({"model_state_dict": sd, "rng": np.random.default_rng(0)}, tmp_path / "pickle.tar")
    with pytest.raises(BevappsError, match="refused"):
        InferNet.from_official(tmp_path / "pickle.tar")
    (tmp_path / "junk.tar").write_bytes(b"not a checkpoint")
    with pytest.raises(BevappsError, match="cannot read"):
        InferNet.from_official(tmp_path / "junk.tar")
    with pytest.raises(BevappsError, match="not found"):
        InferNet.from_official(tmp_path / "absent.tar")
    with pytest.raises(BevappsError, match=r"\(B, 5, S, S\)"):
        InferNet().step(torch.zeros(1, 4, 256, 256))


def _rollout(net: InferNet, size: int) -> torch.Tensor:
    observed = torch.rand(10, 1, 5, size, size)
    cfg = AdapterConfig(context="frozen")
    outs, state = [], None
    with torch.no_grad():
        for t in range(10):
            out, state = net.step(observed[t], state)
        for _ in range(30):
            out, state = net.step(rollout_input(out, observed[-1], cfg), state)
            outs.append(out)
    return torch.cat(outs)


def test_one_second_plus_three_second_rollout_small(tmp_path):
    """10 observed + 30 fed-back frames with an official-format file (small input: fast)."""
    torch.manual_seed(2)
    path = tmp_path / "checkpoint.tar"
    _save_like_pytorch_04(path, _perturb(InferNet(), seed=2))
    rollout = _rollout(InferNet.from_official(path), 32)
    assert rollout.shape == (30, 1, 32, 32) and torch.isfinite(rollout).all()


@pytest.mark.slow
def test_one_second_plus_three_second_rollout_256(tmp_path):
    """The same at INFER's 256² (the official models' input size)."""
    torch.manual_seed(3)
    path = tmp_path / "checkpoint.tar"
    _save_like_pytorch_04(path, _perturb(InferNet(), seed=3))
    rollout = _rollout(InferNet.from_official(path), 256)
    assert rollout.shape == (30, 1, 256, 256) and torch.isfinite(rollout).all()
