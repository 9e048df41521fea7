"""``bevapps cache-forecast`` and ``bevapps train-forecast-residual`` on tiny data: a KITTI root
whose sequences are the first 60 frames of the bundled sample's 0000 (the plumbing, not the
model's quality, is under test)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from bevapps.cli import main
from bevapps.kitti import sample_root
from bevapps.synth.writer import GENERATOR, SYNTH_FORMAT_VERSION
from forecast.network.model import ConvLSTMENet
from forecast.train.cached import load_cache

FRAMES = 60
REPO = Path(__file__).resolve().parents[2]


def tiny_config(path: Path) -> Path:
    """configs/forecast.toml with the tiny root's real training and validation sequences."""
    text = (REPO / "configs" / "forecast.toml").read_text()
    lines = [('train_sequences = ["0000", "0001"]' if ln.startswith("train_sequences =") else
              'val_sequences = ["0002"]' if ln.startswith("val_sequences =") else ln) for ln in text.splitlines()]
    path.write_text("\n".join(lines) + "\n")
    return path


def tiny_root(root: Path, names: list[str], synth: bool = False) -> Path:
    """A KITTI root whose sequences ``names`` are all the bundled 0000, cut to its first frames;
    ``synth``: marked as a bevapps synth root (its ``synth.json``), for the synthetic splits."""
    sample = sample_root()
    lines = (sample / "label_02" / "0000.txt").read_text().splitlines()
    labels = "\n".join(ln for ln in lines if int(ln.split()[0]) < FRAMES) + "\n"
    poses = "\n".join((sample / "ego_pose_orbslam3" / "0000.txt").read_text().splitlines()[:FRAMES]) + "\n"
    for sub in ("label_02", "calib", "ego_pose_orbslam3"):
        (root / sub).mkdir(parents=True)
    for name in names:
        (root / "label_02" / f"{name}.txt").write_text(labels)
        (root / "ego_pose_orbslam3" / f"{name}.txt").write_text(poses)
        shutil.copy(sample / "calib" / "0000.txt", root / "calib" / f"{name}.txt")
    if synth:
        (root / "synth.json").write_text(json.dumps({"generator": GENERATOR, "format_version": SYNTH_FORMAT_VERSION}))
    return root


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("residual")
    kitti = tiny_root(base / "kitti", ["0000", "0001", "0002", "0003"])
    synth = tiny_root(base / "synth", ["0000"], synth=True)
    out = base / "cache"
    assert main(["cache-forecast", "--kitti-root", str(kitti), "--config", str(tiny_config(base / "tiny.toml")),
                 "--test-seq", "0003", "--synth-train", str(synth), "--out", str(out)]) == 0
    return out


def test_cache_forecast_writes_every_split_and_a_manifest(cache_dir):
    manifest = json.loads((cache_dir / "manifest.json").read_text())
    assert set(manifest["splits"]) == {"real_train", "real_val", "real_test", "synth_train"}
    assert manifest["splits"]["real_train"]["sequences"] == ["0000", "0001"]
    assert manifest["splits"]["real_train"]["stride_frames"] == 2
    assert manifest["splits"]["real_val"]["stride_frames"] == 10
    train, val = load_cache(cache_dir / "real_train.pt"), load_cache(cache_dir / "real_val.pt")
    assert len(train) == manifest["splits"]["real_train"]["windows"] > 0
    assert set(train.sequence) == {"0000", "0001"} and set(val.sequence) == {"0002"}
    assert len(train) == 2 * len(load_cache(cache_dir / "synth_train.pt"))  # the same frames, twice
    assert tuple(train.prepared.shape[1:]) == (10, 5, 32, 32) and tuple(train.future_xz_m.shape[1:]) == (30, 2)
    assert (cache_dir / "config.toml").is_file()


def test_train_forecast_residual_writes_a_loadable_checkpoint(cache_dir, tmp_path, capsys):
    out = tmp_path / "run" / "m.pt"
    assert main(["train-forecast-residual", "--cache", str(cache_dir), "--out", str(out), "--iterations", "2",
                 "--val-every-iterations", "1", "--batch-size", "4", "--offset-head", "8", "--freeze-scores"]) == 0
    model = ConvLSTMENet.load(out)
    assert model.config.offset_head == 8
    payload = torch.load(out, weights_only=True)
    assert payload["train_config"]["train_sequences"] == ["0000", "0001"]
    assert [r["iteration"] for r in payload["history"]][0] == 0  # the prior is the first candidate
    assert "val score" in capsys.readouterr().out
    assert "bevapps train-forecast-residual" in out.with_suffix(".log").read_text()
    assert "[train_cached]" in out.with_suffix(".toml").read_text()


def test_train_forecast_residual_road_view_starts_from_a_plain_head(cache_dir, tmp_path):
    """--road-view --init a checkpoint without it: the start (iteration 0) scores as that checkpoint."""
    plain, wide = tmp_path / "plain.pt", tmp_path / "wide.pt"
    common = ["--cache", str(cache_dir), "--val-every-iterations", "1", "--batch-size", "4", "--offset-head", "8",
              "--freeze-scores"]
    assert main(["train-forecast-residual", *common, "--out", str(plain), "--iterations", "1"]) == 0
    assert main(["train-forecast-residual", *common, "--out", str(wide), "--iterations", "1", "--init", str(plain),
                 "--road-view"]) == 0
    model = ConvLSTMENet.load(wide)
    assert model.config.offset_road_view and model.config.offset_head == 8
    start = torch.load(wide, weights_only=True)["history"][0]
    best_plain = [r for r in torch.load(plain, weights_only=True)["history"] if r["best"]][-1]
    assert start["iteration"] == 0 and start["score"] == pytest.approx(best_plain["score"], abs=1e-6)
    assert "road view True" in wide.with_suffix(".log").read_text()


def test_train_forecast_residual_head_fit_records_its_epochs(cache_dir, tmp_path):
    out = tmp_path / "fit.pt"
    assert main(["train-forecast-residual", "--cache", str(cache_dir), "--out", str(out), "--iterations", "1",
                 "--val-every-iterations", "1", "--batch-size", "4", "--offset-head", "8", "--freeze-scores",
                 "--head-fit-epochs", "2", "--road-view"]) == 0
    payload = torch.load(out, weights_only=True)
    assert [r["epoch"] for r in payload["head_fit"]] == [0, 1, 2]
    assert set(payload["head_fit"][0]["val"]) == {"real"}
    assert "head fit: recorded" in out.with_suffix(".log").read_text()


@pytest.mark.parametrize("argv, message", [
    (["--out", "m.ckpt"], "--out m.ckpt: expected a file name ending in .pt"),
    (["--init", "nope.pt"], "--init nope.pt: no such file"),
    (["--cache", "nowhere"], "--cache nowhere: not a folder"),
    (["--synth-weight", "1", "--cache", "{bare}"], "manifest.json: missing: --cache must be a folder written by"),
])
def test_train_forecast_residual_errors_name_the_argument(cache_dir, tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bare").mkdir()
    args = {"--cache": str(cache_dir), "--out": "m.pt", "--synth-weight": "0"}
    args.update({k: v.format(bare=tmp_path / "bare") for k, v in zip(argv[::2], argv[1::2])})
    assert main(["train-forecast-residual", *[x for kv in args.items() for x in kv]]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()


@pytest.mark.parametrize("option, value", [("--lr", "0"), ("--batch-size", "0"), ("--offset-scale-m", "-1"),
                                           ("--time-limit-min", "0")])
def test_train_forecast_residual_refuses_bad_values(tmp_path, capsys, option, value):
    with pytest.raises(SystemExit) as exc:
        main(["train-forecast-residual", "--cache", str(tmp_path), "--out", str(tmp_path / "m.pt"), option, value])
    assert exc.value.code == 2 and option in capsys.readouterr().err


def test_cache_forecast_errors(tmp_path, capsys):
    kitti = tiny_root(tmp_path / "kitti", ["0000", "0001", "0002", "0003"])
    config = str(tiny_config(tmp_path / "tiny.toml"))
    base = ["cache-forecast", "--kitti-root", str(kitti), "--config", config, "--out", str(tmp_path / "c")]
    assert main([*base, "--test-seq", "0002"]) == 2  # 0002 is the validation split too
    assert "sequence 0002 is in both real_val and real_test" in capsys.readouterr().err
    assert main(base) == 2  # the default test split is not in this root
    assert f"--test-seq 0005, 0006, 0009 not in {kitti}" in capsys.readouterr().err
    assert main([*base, "--test-seq", "0003", "--synth-val", str(tmp_path / "none")]) == 2
    assert f"--synth-val {tmp_path / 'none'}: not a folder" in capsys.readouterr().err
    assert not (tmp_path / "c" / "manifest.json").exists()


def test_inputs_of_the_wrong_kind_are_refused(cache_dir, tmp_path, capsys):
    """A real KITTI root as a synthetic split, a cache file swapped for another split's, and a
    config table no forecast config has (issue 27, item 4)."""
    kitti = tiny_root(tmp_path / "kitti", ["0000", "0001", "0002", "0003"])
    config = tiny_config(tmp_path / "tiny.toml")
    base = ["cache-forecast", "--kitti-root", str(kitti), "--config", str(config), "--test-seq", "0003",
            "--out", str(tmp_path / "c")]
    assert main([*base, "--synth-train", str(kitti)]) == 2
    assert f"--synth-train {kitti}: not a bevapps synth root" in capsys.readouterr().err
    config.write_text(config.read_text() + "\n[trian]\nlr = 1.0\n")
    assert main(base) == 2
    assert "unknown table(s) trian; a forecast config has adapter, windows, model, train" in capsys.readouterr().err
    assert not (tmp_path / "c" / "manifest.json").exists()
    swapped = tmp_path / "swapped"
    shutil.copytree(cache_dir, swapped)
    shutil.copy(swapped / "real_val.pt", swapped / "real_train.pt")
    out = tmp_path / "m.pt"
    assert main(["train-forecast-residual", "--cache", str(swapped), "--out", str(out), "--iterations", "1"]) == 2
    err = capsys.readouterr().err
    assert "real_train.pt" in err and "of sequence(s) 0002; the manifest's split real_train has" in err
    assert not out.exists()
