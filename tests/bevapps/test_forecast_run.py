"""``bevapps forecast`` and :mod:`bevapps.forecasting.run`: the JSONL format, the camera frame of
the positions (hand-checked against the ego poses), the straight-line constant-velocity
future, skipped short histories, batching, ``--rrd`` replays and bad arguments.

CPU only, seeded, no wall-clock assertions. The model runs on a few frames only."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from bevapps.cli import main
from bevapps.commands import forecast as forecast_cmd
from bevapps.forecasting.run import (
    FORECAST_METHODS,
    FORECAST_SOURCES,
    BaselineForecaster,
    ForecastRunConfig,
    forecast_raster,
    forecast_sequence,
    make_forecaster,
)
from bevapps.kitti import KittiTracking
from bevapps.sources import rasterise_sequence
from bevapps.tracking_run import RUN_PRESETS, track_sequence
from bevcore.constants import KITTI_CAMERA_HEIGHT_M
from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import rasterise_boxes

KEYS = {"frame", "track_id", "centre_xz_m", "future_xz_m", "modes"}
H = KITTI_CAMERA_HEIGHT_M  # camera height of the default tracker preset


def _read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def cv_run(sample_root, tmp_path_factory):
    """``bevapps forecast --method constant-velocity`` over the sample's 0000 (labels)."""
    out = tmp_path_factory.mktemp("fc_cv")
    rc = main(["forecast", "--kitti-root", str(sample_root), "--seq", "0000", "--source", "labels",
               "--method", "constant-velocity", "--out", str(out), "--quiet"])
    assert rc == 0
    return _read_jsonl(out / "0000.jsonl")


@pytest.fixture(scope="module")
def reported(sample_root):
    """(frame, track id) → centre of every detection the tracker reports (confirmed, matched)."""
    cfg = replace(RUN_PRESETS["default"], backfill=False)
    res = track_sequence(KittiTracking(sample_root), "0000", "labels", cfg).results
    return {(int(f), int(i)): (x, z) for f, i, (x, _, z) in zip(res.frame, res.track_id, res.location_xyz_m)}


def test_command_lists_match_the_library():
    assert forecast_cmd.FORECAST_METHODS == FORECAST_METHODS
    assert forecast_cmd.FORECAST_SOURCES == FORECAST_SOURCES


def test_jsonl_format_and_ids_match_the_tracker(cv_run, reported, sample_root, capsys):
    assert cv_run, "no forecasts on 0000"
    for r in cv_run:
        assert set(r) == KEYS
        assert isinstance(r["frame"], int) and isinstance(r["track_id"], int)
        assert len(r["centre_xz_m"]) == 2
        assert len(r["future_xz_m"]) == 30 and all(len(p) == 2 for p in r["future_xz_m"])
        assert np.isfinite(np.asarray(r["future_xz_m"], float)).all()
        assert r["modes"] == [{"p": 1.0, "future_xz_m": r["future_xz_m"]}]  # a baseline: one future
        key = (r["frame"], r["track_id"])
        assert key in reported, f"forecast for {key}, which the tracker did not report"
        x, z = reported[key]
        # the results file completes blobs cut by the grid's border with the track's own size
        # (tracking.history.refine_edge_centres); the online forecaster sees the prior's
        at_border = abs(x) > 20 - 3.2 or z > 40 - 3.2 or z < 3.2
        np.testing.assert_allclose(r["centre_xz_m"], (x, z), atol=2.1 if at_border else 1e-4)
    keys = [(r["frame"], r["track_id"]) for r in cv_run]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    # exactly the reported (frame, id) pairs whose track was first observed 9+ frames earlier
    full = track_sequence(KittiTracking(sample_root), "0000", "labels", RUN_PRESETS["default"]).results
    first = {}
    for f, i in zip(full.frame.tolist(), full.track_id.tolist()):
        first[i] = min(f, first.get(i, f))
    assert set(keys) == {(f, i) for f, i in reported if f - first[i] >= 9}
    out = capsys.readouterr().out  # the fixture's run printed before this test; nothing new here
    assert "Traceback" not in out


def test_positions_are_in_the_last_observed_camera_frame(cv_run, reported, sample_root):
    """Hand-check: constant velocity from the last two observations, the earlier one moved
    into the camera frame of the last one with the sample's ego poses."""
    poses = KittiTracking(sample_root).poses("0000")
    assert poses is not None
    checked = 0
    for r in cv_run:
        t, tid = r["frame"], r["track_id"]
        if (t - 1, tid) not in reported:
            continue
        c_t = np.array(reported[(t, tid)])
        x, z = reported[(t - 1, tid)]
        p = np.linalg.inv(poses[t]) @ poses[t - 1] @ np.array([x, H, z, 1.0])
        c_prev = p[[0, 2]]
        v = c_t - c_prev
        expected = c_t + np.arange(1, 31)[:, None] * v
        np.testing.assert_allclose(r["future_xz_m"], expected, atol=2e-3)
        naive = c_t + np.arange(1, 31)[:, None] * (c_t - np.array([x, z]))
        checked += 1
        if checked >= 5:
            break
    assert checked >= 5
    # the ego moves in 0000, so compensation matters: uncompensated would be elsewhere
    assert np.abs(np.asarray(r["future_xz_m"]) - naive).max() > 0.05


def _straight_scene(grid: BevGrid, frames: int = 40, late_from: int = 35):
    """Car A drives straight ahead one cell (0.3125 m) per frame from frame 0; car B appears
    at ``late_from`` and stands still."""
    res = grid.res_m
    occ = np.zeros((frames, *grid.shape), np.float32)
    for t in range(frames):
        centres = [[-4 * res, 8.0 + t * res]]
        if t >= late_from:
            centres.append([8.0, 25.0])
        k = len(centres)
        occ[t] = rasterise_boxes(np.array(centres), np.tile([[4.0, 1.8]], (k, 1)), np.full(k, -np.pi / 2),
                                 grid).occupancy
    return occ


def test_constant_velocity_on_a_straight_track_and_short_histories(tmp_path):
    grid = BevGrid()
    occ = _straight_scene(grid)
    out = tmp_path / "0000.jsonl"
    res = forecast_raster(occ, grid, BaselineForecaster("constant-velocity"), out_path=out)
    recs = _read_jsonl(out)
    assert recs == res.forecasts
    assert {r["track_id"] for r in recs} == {1}
    assert [r["frame"] for r in recs] == list(range(9, 40))  # first observed at 0: 10 frames at 9
    for r in recs:
        c = np.array(r["centre_xz_m"])
        expected = c + np.arange(1, 31)[:, None] * np.array([0.0, grid.res_m])
        np.testing.assert_allclose(r["future_xz_m"], expected, atol=1e-3)
    # A: reported from its confirmation (frame 2: min_hits 3) to 8 with < 10 frames; B: 37–39
    # (appeared at 35)
    assert res.skipped_short == 7 + 3
    assert res.skipped_targets == {1, 2}
    assert not res.ego_compensated  # no poses: nothing to compensate with


def test_every_k_and_too_short_sequences(tmp_path):
    grid = BevGrid()
    occ = _straight_scene(grid)
    res = forecast_raster(occ, grid, BaselineForecaster("kalman-cv"), run=ForecastRunConfig(every=5))
    assert [r["frame"] for r in res.forecasts] == [10, 15, 20, 25, 30, 35]
    short = forecast_raster(occ[:8], grid, BaselineForecaster("constant-velocity"), out_path=tmp_path / "s.jsonl")
    assert short.forecasts == [] and short.skipped_short > 0
    assert (tmp_path / "s.jsonl").read_text() == ""


def test_model_batches_all_targets_of_a_frame(sample_root):
    """The model on the first 30 frames of 0000, every 10th frame: one call per frame with
    every eligible target in it, 30 finite steps each."""
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    ds = KittiTracking(sample_root)
    fc = make_forecaster("model")
    grid = fc.grid
    raster = rasterise_sequence(ds, "0000", "labels", grid, RUN_PRESETS["default"].raster)
    poses = ds.poses("0000")
    sizes = []
    predict = fc.predict

    def counting(channels, past, steps):
        sizes.append(len(past))
        assert channels.shape == (len(past), 10, 5, grid.size, grid.size)
        return predict(channels, past, steps)

    fc.predict = counting
    res = forecast_raster(raster.vehicle[:30], grid, fc, poses=poses[:30], run=ForecastRunConfig(every=10))
    per_frame = {}
    for r in res.forecasts:
        per_frame[r["frame"]] = per_frame.get(r["frame"], 0) + 1
    assert res.model_calls == len(sizes) == len(per_frame) >= 1
    assert sizes == [per_frame[f] for f in sorted(per_frame)]
    assert set(per_frame) <= {10, 20}
    assert res.ego_compensated
    for r in res.forecasts:
        assert len(r["future_xz_m"]) == 30 and np.isfinite(np.asarray(r["future_xz_m"])).all()
        p = [m["p"] for m in r["modes"]]  # K = 6 futures, most likely first, the first is future_xz_m
        assert len(p) == 6 and p == sorted(p, reverse=True) and sum(p) == pytest.approx(1.0, abs=1e-3)
        assert r["modes"][0]["future_xz_m"] == r["future_xz_m"]
        ends = np.array([m["future_xz_m"][-1] for m in r["modes"]])
        assert len(np.unique(ends.round(2), axis=0)) == 6  # six distinct futures


def test_rrd_holds_the_forecasts(sample_root, tmp_path):
    pytest.importorskip("rerun")
    from bevapps.viz import read_component, to_view

    rrd = tmp_path / "fc.rrd"
    rc = main(["forecast", "--kitti-root", str(sample_root), "--seq", "0000", "--source", "labels",
               "--method", "constant-velocity", "--every", "10", "--out", str(tmp_path), "--rrd", str(rrd),
               "--quiet"])
    assert rc == 0 and rrd.is_file()
    recs = _read_jsonl(tmp_path / "0000.jsonl")
    tid = recs[0]["track_id"]
    mine = {r["frame"]: r for r in recs if r["track_id"] == tid}
    logged = read_component(rrd, f"world/forecast/{tid}", "Points2D:positions")
    assert set(mine) <= set(logged)
    for f, r in mine.items():
        np.testing.assert_allclose(logged[f], to_view(BevGrid(), np.asarray(r["future_xz_m"])), atol=1e-2)
    assert read_component(rrd, "world/tracks", "Points2D:positions")  # tracks are logged too


def test_a_replay_of_two_sequences_clears_forecasts_within_their_frames(tmp_path):
    """Track A is forecast up to the last frame of each sequence: its forecast goes at the
    second sequence's first frame, and nothing is logged past the second one's end (the
    replay has exactly 2 × 40 frames, whatever is alive at the end)."""
    pytest.importorskip("rerun")
    from bevapps.viz import Recorder, read_component, summarise_rrd

    grid = BevGrid()
    occ = _straight_scene(grid)
    rrd = tmp_path / "two.rrd"
    with Recorder.open(rrd, grid=grid) as rec:
        for offset in (0, 40):
            res = forecast_raster(occ, grid, BaselineForecaster("constant-velocity"), recorder=rec,
                                  frame_offset=offset)
            assert res.forecasts[-1]["frame"] == 39  # alive and forecast at the sequence's end
    assert summarise_rrd(rrd).frames == 80
    cleared = read_component(rrd, "world/forecast/1", "Clear:is_recursive")
    assert sorted(cleared) == [40]
    logged = read_component(rrd, "world/forecast/1", "Points2D:positions")
    assert min(logged) == 9 and 40 + 9 in logged and max(logged) == 79


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--every", "0"], "--every"),
        (["--method", "kalman-cv", "--checkpoint", "x.pt"], "--checkpoint"),
        (["--checkpoint", "/nonexistent/ckpt.pt"], "ckpt.pt"),
    ],
    ids=["every-zero", "checkpoint-with-baseline", "missing-checkpoint"],
)
def test_bad_arguments_name_the_argument(sample_root, tmp_path, capsys, extra, message):
    try:
        rc = main(["forecast", "--kitti-root", str(sample_root), "--seq", "0000", "--source", "labels",
                   "--out", str(tmp_path), "--quiet", *extra])
    except SystemExit as exc:  # a value argparse refuses (--every 0)
        rc = exc.code
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "0000.jsonl").exists()


def test_unknown_method_lists_the_valid_ones():
    with pytest.raises(BevappsError, match="constant-velocity"):
        make_forecaster("linear")


def test_without_poses_the_history_is_not_compensated(sample_root, tmp_path, capsys):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(sample_root, root, ignore=shutil.ignore_patterns("ego_pose_orbslam3"))
    with pytest.warns(UserWarning, match="length is taken from"):
        rc = main(["forecast", "--kitti-root", str(root), "--seq", "0006", "--source", "labels",
                   "--method", "constant-velocity", "--every", "10", "--out", str(tmp_path / "out"), "--quiet"])
    assert rc == 0
    assert "no ego poses" in capsys.readouterr().out
    recs = _read_jsonl(tmp_path / "out" / "0006.jsonl")
    assert recs and all(len(r["future_xz_m"]) == 30 for r in recs)


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    from bevapps.synth.config import RenderConfig, SynthConfig
    from bevapps.synth.writer import write_dataset

    root = tmp_path_factory.mktemp("synth") / "scene"
    write_dataset(root, 1, 12, seed=3, config=SynthConfig(render=RenderConfig(image_scale=0.25)), progress=False)
    return root


def test_monolayout_source_tracks_the_given_layouts(synth_root, tmp_path):
    """--source monolayout with layouts already predicted: the vehicle layout is tracked and forecast."""
    grid = BevGrid()
    vehicle = _straight_scene(grid, frames=12, late_from=99)
    road = np.zeros_like(vehicle)
    road[:, :, 40:88] = 1.0
    dataset = KittiTracking(synth_root)
    res = forecast_sequence(dataset, "0000", "monolayout", BaselineForecaster("constant-velocity"),
                            layouts=(road, vehicle), out_dir=tmp_path)
    assert res.num_frames == 12 and res.forecasts and {r["track_id"] for r in res.forecasts} == {1}
    with pytest.raises(BevappsError, match="needs a layout model"):
        forecast_sequence(dataset, "0000", "monolayout", BaselineForecaster("constant-velocity"))


def test_monolayout_source_runs_the_network_on_the_images(synth_root, tmp_path):
    import torch

    from layout.network.monolayout import monolayout_road_vehicle

    torch.manual_seed(0)
    model = monolayout_road_vehicle(512).optimise_for_inference()
    res = forecast_sequence(KittiTracking(synth_root), "0000", "monolayout", BaselineForecaster("constant-velocity"),
                            model=model, out_dir=tmp_path)
    assert res.num_frames == 12 and (tmp_path / "0000.jsonl").is_file()
    small = monolayout_road_vehicle(128)
    with pytest.raises(BevappsError, match="grid"):
        forecast_sequence(KittiTracking(synth_root), "0000", "monolayout", BaselineForecaster("constant-velocity"),
                          model=small)
