"""`bevapps layout`, `train-layout`, `eval-layout` and `bench layout`, in-process, at 128 px."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from bevapps.cli import main

from .test_monolayout import write_official_folder


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, write_layout_dataset) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cli")
    data = write_layout_dataset(root / "data", 6, image_size_px=128, seed=2, n_val=2)
    write_official_folder(root / "official", "both", size=128, seed=5)
    return {"root": root, "data": data, "official": root / "official"}


def test_help_lists_the_layout_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for name in ("layout", "train-layout", "eval-layout", "export-layout", "bench"):
        assert name in out


def test_layout_command_writes_npz_and_png(workdir, capsys):
    out = workdir["root"] / "pred"
    images = workdir["data"] / "images"
    assert main(["layout", "--images", str(images), "--weights", str(workdir["official"]), "--out", str(out),
                 "--batch-size", "4"]) == 0
    assert "wrote 6 layout(s) (road+vehicle, 32² cells)" in capsys.readouterr().out
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([f"{i:06d}.npz" for i in range(6)] + [f"{i:06d}.png" for i in range(6)])
    with np.load(out / "000005.npz") as z:
        assert z["road"].shape == z["vehicle"].shape == (32, 32) and z["road"].dtype == np.float32
        assert int(z["frame"]) == 5 and float(z["time_s"]) == pytest.approx(0.5)
        assert int(z["grid_size"]) == 32 and float(z["range_m"]) == 40.0
        assert list(z["kinds"]) == ["road", "vehicle"]
    assert Image.open(out / "000000.png").size == (32, 32)


def test_layout_command_single_file_and_bad_inputs(workdir, tmp_path, capsys):
    image = workdir["data"] / "images" / "000000.png"
    assert main(["layout", "--images", str(image), "--weights", str(workdir["official"]), "--kind", "vehicle",
                 "--out", str(tmp_path / "one")]) == 0
    with np.load(tmp_path / "one" / "000000.npz") as z:
        assert list(z["kinds"]) == ["vehicle"] and not z["road"].any()
    capsys.readouterr()
    assert main(["layout", "--images", str(image), "--weights", str(tmp_path / "nowhere"),
                 "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "bevapps layout: error:" in err and "nowhere" in err
    assert main(["layout", "--images", str(tmp_path / "none.png"), "--weights", str(workdir["official"]),
                 "--out", str(tmp_path / "x")]) == 2
    assert "none.png: no such image file or folder" in capsys.readouterr().err


def test_train_then_eval(workdir, capsys):
    out = workdir["root"] / "train"
    config = workdir["root"] / "layout.toml"
    config.write_text("[model]\nkinds = ['vehicle']\n[train]\nadversarial_start_epoch = 0\nflip_probability = 1.0\n")
    assert main(["train-layout", "--config", str(config), "--data", str(workdir["data"]), "--out", str(out),
                 "--kinds", "road", "--input-size", "128", "--epochs", "1", "--batch-size", "2", "--lr", "1e-3",
                 "--device", "cpu", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "done: epoch 1" in text and "road mIoU" in text  # --kinds overrides the file's [model] kinds
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "last.pt"]
    payload = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    (record,) = payload["training"]["history"]
    assert record["loss_discriminator"] > 0 and record["loss_adversarial"] > 0  # from epoch 0, as configured
    assert payload["training"]["train_config"]["train"]["flip_probability"] == 1.0

    report = workdir["root"] / "scores.json"
    assert main(["eval-layout", "--data", str(workdir["data"]), "--weights", str(out / "last.pt"),
                 "--json", str(report)]) == 0
    table = capsys.readouterr().out
    assert table.splitlines()[1].startswith("road")
    scores = json.loads(report.read_text())
    assert scores["split"] == "val" and scores["frames"] == 2
    assert set(scores["scores"]) == {"road"}
    assert set(scores["scores"]["road"]) == {"clean", "official"}
    assert scores["scores"]["road"]["official"]["empty_frames_score_one"] is True


def test_eval_saved_predictions(workdir, capsys):
    pred = workdir["root"] / "pred_eval"
    assert main(["layout", "--images", str(workdir["data"] / "images"), "--weights", str(workdir["official"]),
                 "--out", str(pred)]) == 0
    assert main(["eval-layout", "--data", str(workdir["data"]), "--predictions", str(pred),
                 "--split", "all"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[:2] for ln in lines[-2:]] == [["road", "6"], ["vehicle", "6"]]
    only_vehicle = workdir["root"] / "pred_vehicle"
    assert main(["layout", "--images", str(workdir["data"] / "images"), "--weights", str(workdir["official"]),
                 "--kind", "vehicle", "--out", str(only_vehicle)]) == 0
    assert main(["eval-layout", "--data", str(workdir["data"]), "--predictions", str(only_vehicle)]) == 2
    assert "predictions hold vehicle only, not road" in capsys.readouterr().err


def test_bench_layout_command(tmp_path, capsys):
    report = tmp_path / "bench.json"
    assert main(["bench", "layout", "--sizes", "128", "--batch-size", "1", "2", "--iterations", "1",
                 "--warmup", "0", "--threads", "2", "--no-gpu", "--json", str(report)]) == 0
    rows = json.loads(report.read_text())
    assert [(r["network"], r["batch_size"]) for r in rows] == [
        ("monolayout-vehicle", 1), ("resnet18-trunk", 1), ("monolayout-vehicle", 2), ("resnet18-trunk", 2)]
    assert all(r["device"] == "cpu" and r["dtype"] == "fp32" and r["images_per_s"] > 0 for r in rows)
    assert "images/s" in capsys.readouterr().out
    assert main(["bench", "layout", "--sizes", "100", "--no-gpu"]) == 2


def test_layout_command_logs_a_replay(workdir, tmp_path, capsys):
    from bevapps.viz import read_component, summarise_rrd

    out, rrd = tmp_path / "pred", tmp_path / "layout.rrd"
    images = workdir["data"] / "images"
    assert main(["layout", "--images", str(images), "--weights", str(workdir["official"]), "--out", str(out),
                 "--rrd", str(rrd)]) == 0
    summary = summarise_rrd(rrd)
    assert {"/world/camera/image", "/world/bev/vehicles"} <= set(summary.entities)
    assert summary.frames == 6
    # the logged vehicle classes are the saved layout thresholded at 0.5
    logged = read_component(rrd, "world/bev/vehicles", "SegmentationImage:buffer")
    with np.load(out / "000003.npz") as z:
        expected = (z["vehicle"] > 0.5).astype(np.uint8) * 2
    frame = max(f for f in logged if f <= 3)  # unchanged images are not logged again
    np.testing.assert_array_equal(np.asarray(logged[frame], np.uint8).reshape(32, 32), expected)
