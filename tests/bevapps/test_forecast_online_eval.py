"""``bevapps eval-forecast --online`` and :mod:`bevapps.forecasting.online_eval`: a hand-made scene
where the constant-velocity baselines are exact (ego motion, a parked and a driving car), ties
and windows on the bundled sample, the command's tables and JSON, and bad arguments.

CPU only, no wall-clock assertions. The model runs on the first 45 frames of 0000 only."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from bevapps.cli import main
from bevapps.forecasting.online_eval import (
    KINDS,
    ONLINE_BASELINES,
    OnlineEvalConfig,
    evaluate_online,
)
from bevapps.forecasting.online_report import format_online_report, model_ratios, online_json
from bevapps.forecasting.forecasters import make_forecaster
from bevapps.kitti import KittiTracking
from bevcore.errors import BevappsError
from forecast.evaluation.metrics import displacement_errors

CELL_M = 0.3125  # one cell of the default BevGrid
FRAMES = 60


def _baselines() -> dict:
    return {name: make_forecaster(name) for name in ONLINE_BASELINES}


def _label(frame: int, track_id: int, x: float, z: float) -> str:
    return (f"{frame} {track_id} Car 0 0 0.0 100 150 200 250 1.500000 1.800000 4.000000 "
            f"{x:.6f} 1.650000 {z:.6f} {-np.pi / 2:.6f}")


@pytest.fixture(scope="module")
def made_root(sample_root, tmp_path_factory) -> Path:
    """60 frames: the ego drives one cell per frame ahead; car 0 drives straight ahead at twice
    the ego's speed (one cell per frame in the camera frame), car 1 is parked. Everything moves
    by whole cells, so every frame rasterises alike and constant velocity is exact."""
    root = tmp_path_factory.mktemp("online") / "made"
    for sub in ("label_02", "calib", "ego_pose_orbslam3"):
        (root / sub).mkdir(parents=True)
    shutil.copy(sample_root / "calib" / "0000.txt", root / "calib" / "0000.txt")
    lines, poses = [], []
    for k in range(FRAMES):
        ego_z = k * CELL_M
        lines.append(_label(k, 0, -1.37, 5.07 + 2 * k * CELL_M - ego_z))  # camera frame of k
        lines.append(_label(k, 1, 3.11, 30.07 - ego_z))
        poses.append(" ".join(f"{v:.9f}" for v in [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, ego_z]))
    (root / "label_02" / "0000.txt").write_text("\n".join(lines) + "\n")
    (root / "ego_pose_orbslam3" / "0000.txt").write_text("\n".join(poses) + "\n")
    return root


@pytest.fixture(scope="module")
def made(made_root):
    return evaluate_online(KittiTracking(made_root), ["0000"], "labels", _baselines())


def test_constant_velocity_is_exact_on_the_made_scene(made):
    assert made.ego_compensated == {"0000": True}
    # windows at t = 9 … 29 for each car (t + 30 <= 59), nothing untied, nothing else dropped
    assert made.num_windows == 2 * 21 and made.dropped_off_grid == 0 and made.dropped_not_common == 0
    assert all(made.unmatched[m] == 0 for m in made.methods)
    gt_id = np.array([k[2] for k in made.keys])
    assert (made.kind[gt_id == 1] == "stationary").all() and (made.kind[gt_id == 0] == "straight").all()
    # the parked car stands still in the camera frame of t: ego compensation of the truth
    parked = made.gt_future_xz_m[gt_id == 1]
    np.testing.assert_allclose(parked, np.broadcast_to(parked[:, :1], parked.shape), atol=1e-6)
    driving = made.gt_future_xz_m[gt_id == 0]
    np.testing.assert_allclose(np.diff(driving[:, :, 1], axis=1), 2 * CELL_M, atol=1e-6)
    for m in made.methods:
        # the motion is exact: what remains is the rasterised blob's constant offset from the box
        # centre, the same at every future frame, under half a cell
        err = displacement_errors(made.predictions_xz_m[m], made.gt_future_xz_m)
        assert np.ptp(err, axis=1).max() < 1e-3 and err.max() < CELL_M / 2, (m, err.max())
        for rows in made.metrics(made.subsets()["stationary"]).values():
            assert rows[-1].windows == 21 and rows[-1].ade_m < CELL_M / 2 and rows[-1].miss_rate == 0


def test_ties_windows_and_kinds_on_the_sample(sample_root):
    res = evaluate_online(KittiTracking(sample_root), ["0000"], "labels", _baselines())
    assert res.num_windows > 50
    assert len(set(res.keys)) == res.num_windows and res.keys == sorted(res.keys)
    # every method scored on the same windows, from the same tracks (the tracker is deterministic)
    for m in res.methods:
        assert res.predictions_xz_m[m].shape == (res.num_windows, 30, 2)
        np.testing.assert_array_equal(res.track_ids[m], res.track_ids["ctrv"])
    subsets = res.subsets()
    assert sorted(np.concatenate([subsets[k] for k in KINDS]).tolist()) == list(range(res.num_windows))
    labels = KittiTracking(sample_root).labels("0000")
    for (seq, t, gid), last in zip(res.keys, res.gt_history_xz_m[:, -1]):  # the truth at t: the label of t
        hit = labels[(labels.frame == t) & (labels.track_id == gid)]
        np.testing.assert_allclose(last, hit.centre_xz_m[0], atol=1e-9)
    dropped = res.dropped_missing + res.dropped_off_grid + res.dropped_not_common
    assert dropped > 0 and all(res.forecasts[m] >= res.num_windows + res.unmatched[m] for m in res.methods)
    text = format_online_report(res, model="ctrv")
    assert all(f"[{k}: {len(subsets[k])} windows]" in text for k in ("all", *KINDS))
    ratios = model_ratios(res.metrics(), model="ctrv")
    assert ratios["best"] in ("cv-least-squares", "constant-velocity") and "cv-least-squares" in ratios["vs"]
    assert json.loads(online_json(res, model="ctrv"))["all"]["meta"]["windows"] == res.num_windows


def test_the_command_writes_the_tables(sample_root, tmp_path, capsys):
    """The packaged model and the baselines on the first 45 frames of the sample's 0000."""
    root = tmp_path / "cut"
    for sub in ("label_02", "calib", "ego_pose_orbslam3"):
        (root / sub).mkdir(parents=True)
    shutil.copy(sample_root / "calib" / "0000.txt", root / "calib" / "0000.txt")
    labels = (sample_root / "label_02" / "0000.txt").read_text().splitlines()
    (root / "label_02" / "0000.txt").write_text("\n".join(ln for ln in labels if int(ln.split()[0]) < 45) + "\n")
    poses = (sample_root / "ego_pose_orbslam3" / "0000.txt").read_text().splitlines()[:45]
    (root / "ego_pose_orbslam3" / "0000.txt").write_text("\n".join(poses) + "\n")
    out = tmp_path / "online.json"
    rc = main(["eval-forecast", "--online", "labels", "--kitti-root", str(root), "--seq", "0000",
               "--json", str(out), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "[all:" in text and "[stationary:" in text and "model / best baseline (" in text
    data = json.loads(out.read_text())
    assert set(data) == {"all", *KINDS}
    assert set(data["all"]["methods"]) == {"model", *ONLINE_BASELINES}
    n = data["all"]["meta"]["windows"]
    assert n > 0 and sum(data[k]["meta"]["windows"] for k in KINDS) == n
    assert [r["horizon_s"] for r in data["all"]["methods"]["model"]] == [1.0, 2.0, 3.0]
    assert data["all"]["meta"]["preset"] == "default" and data["all"]["ratios"]["best"] in ONLINE_BASELINES


def test_pool_sigma_sets_the_models_conditioning():
    import argparse

    from bevapps.commands.train_forecast import conditioning, describe

    assert conditioning(argparse.Namespace()).pool_sigma_mps == 0.2  # the packaged setting
    off = conditioning(argparse.Namespace(pool_sigma_mps=0.0))
    assert off.pool_sigma_mps == 0.0 and off.stationary_mps == 1.5 and "shared" not in describe(off)
    assert "standing motion shared (sigma 0.5 m/s)" in describe(conditioning(argparse.Namespace(pool_sigma_mps=0.5)))
    assert conditioning(argparse.Namespace(raw_history=True, pool_sigma_mps=None)).pool_sigma_mps == 0.0


@pytest.mark.parametrize("extra, message", [
    (["--online", "lidar"], "invalid choice: 'lidar'"),
    (["--online", "labels", "--config", "configs/forecast.toml"], "--config is not used with --online"),
    (["--online", "labels", "--all-sequences"], "--all-sequences and --seq exclude each other"),
    (["--preset", "paper"], "--preset is only used with --online"),
    (["--online", "labels", "--preset", "fast"], "invalid choice: 'fast'"),
    (["--online", "labels", "--pool-sigma-mps", "-1"], "--pool-sigma-mps: must be >= 0, got -1 (a speed in m/s)"),
])
def test_bad_arguments_give_one_line_and_status_2(sample_root, tmp_path, capsys, extra, message):
    try:
        rc = main(["eval-forecast", "--kitti-root", str(sample_root), "--seq", "0000", "--no-progress",
                   "--json", str(tmp_path / "out.json"), *extra])
    except SystemExit as exc:  # a value argparse refuses
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) <= 2  # argparse: usage line + the error
    assert not (tmp_path / "out.json").exists()


def test_library_arguments_are_checked(sample_root):
    dataset = KittiTracking(sample_root)
    with pytest.raises(BevappsError, match="unknown source 'lidar'"):
        evaluate_online(dataset, ["0000"], "lidar", _baselines())
    with pytest.raises(BevappsError, match="needs a layout model"):
        evaluate_online(dataset, ["0000"], "monolayout", _baselines())
    with pytest.raises(BevappsError, match="given twice"):
        evaluate_online(dataset, ["0", "0000"], "labels", _baselines())
    with pytest.raises(BevappsError, match="forecasters is empty"):
        evaluate_online(dataset, ["0000"], "labels", {})
    with pytest.raises(BevappsError, match="gate_m"):
        OnlineEvalConfig(gate_m=0.0)
