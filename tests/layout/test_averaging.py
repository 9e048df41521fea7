"""Weight averaging of MonoLayout checkpoints (layout/network/averaging.py) and `bevapps export-layout`."""

from __future__ import annotations

import pytest
import torch

from bevapps.cli import main
from bevcore.errors import BevappsError, InputFormatError
from layout.network.averaging import average_checkpoints, average_state_dicts
from layout.model_config import MonoLayoutConfig
from layout.network.monolayout import MonoLayout


def test_state_dicts_average_entry_by_entry_and_counters_come_from_the_last():
    a = {"w": torch.tensor([1.0, 2.0]), "h": torch.tensor([0.5], dtype=torch.float16), "n": torch.tensor(4)}
    b = {"w": torch.tensor([3.0, 6.0]), "h": torch.tensor([1.5], dtype=torch.float16), "n": torch.tensor(7)}
    c = {"w": torch.tensor([5.0, 1.0]), "h": torch.tensor([1.0], dtype=torch.float16), "n": torch.tensor(9)}
    out = average_state_dicts([a, b, c])
    assert out["w"].tolist() == [3.0, 3.0]
    assert out["h"].dtype == torch.float16 and out["h"].item() == 1.0
    assert out["n"].item() == 9
    assert average_state_dicts([a])["w"].tolist() == [1.0, 2.0]


def test_state_dicts_of_other_architectures_are_refused():
    a = {"w": torch.zeros(2), "b": torch.zeros(1)}
    with pytest.raises(BevappsError, match="other keys than the first.*'b'"):
        average_state_dicts([a, {"w": torch.zeros(2)}])
    with pytest.raises(BevappsError, match=r"'w' is torch.float32 \(3,\)"):
        average_state_dicts([a, {"w": torch.zeros(3), "b": torch.zeros(1)}])
    with pytest.raises(BevappsError, match="at least one"):
        average_state_dicts([])


def _saved(tmp_path, name, seed, kinds=("road",), size=128):
    torch.manual_seed(seed)
    model = MonoLayout(MonoLayoutConfig(kinds=kinds, input_height_px=size, input_width_px=size))
    with torch.no_grad():  # batch-norm statistics that differ between the two files
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2.0)
    return model.save(tmp_path / name), model


def test_checkpoints_average_weights_and_batch_norm_statistics(tmp_path):
    pa, a = _saved(tmp_path, "a.pt", 0)
    pb, b = _saved(tmp_path, "b.pt", 1)
    avg = average_checkpoints([pa, pb])
    assert not avg.training
    sa, sb, s = a.state_dict(), b.state_dict(), avg.state_dict()
    for key in ("encoder.trunk.conv1.weight", "encoder.trunk.bn1.running_mean", "encoder.trunk.bn1.running_var"):
        assert torch.allclose(s[key], (sa[key] + sb[key]) / 2, atol=1e-6), key
    # a model averaged with itself is itself: the same layouts
    same = average_checkpoints([pa, pa])
    x = torch.rand(1, 3, 128, 128, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        assert torch.allclose(same(x)["road"], a.eval()(x)["road"], atol=1e-6)


def test_checkpoints_of_another_configuration_are_refused_naming_the_file(tmp_path):
    pa, _ = _saved(tmp_path, "a.pt", 0)
    pv, _ = _saved(tmp_path, "vehicle.pt", 1, kinds=("vehicle",))
    with pytest.raises(InputFormatError, match="vehicle.pt: model configuration"):
        average_checkpoints([pa, pv])
    with pytest.raises(BevappsError, match="at least one"):
        average_checkpoints([])


def test_export_layout_writes_the_average_and_the_int8_format(tmp_path, capsys):
    pa, a = _saved(tmp_path, "a.pt", 0)
    pb, b = _saved(tmp_path, "b.pt", 1)
    out = tmp_path / "avg.pt"
    assert main(["export-layout", str(pa), str(pb), "--out", str(out)]) == 0
    assert "the average of" in capsys.readouterr().out
    key = "encoder.trunk.conv1.weight"
    want = (a.state_dict()[key] + b.state_dict()[key]) / 2
    assert torch.allclose(MonoLayout.load(out).state_dict()[key], want, atol=1e-6)
    small = tmp_path / "avg_int8.pt"
    assert main(["export-layout", str(out), "--out", str(small), "--int8"]) == 0
    assert small.stat().st_size < out.stat().st_size / 2
    got = MonoLayout.load(small).state_dict()[key]
    assert (got - want).abs().max() <= want.abs().max() / 127  # int8 with a per-channel scale
    assert main(["export-layout", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x.pt")]) == 2
    assert "missing.pt" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
