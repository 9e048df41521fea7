"""Inputs of the wrong kind or provenance, and absurd but finite values (hardening round 3, items
4 and 5): each command refuses in one line naming the file or key and what was expected, and
touches nothing (the sandbox and the checks of ``test_hardening.py``). Beside the table: the
Python API's checks (a tracker given a non-rigid ego motion, eval-track's types)."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from bevapps.evaluation import evaluate_sequences
from bevapps.kitti import KittiTracking
from bevcore.errors import BevappsError
from tests.bevapps.test_hardening import (  # noqa: F401  (assets, sb: fixtures)
    R,
    _eval_layout_data,
    _results,
    _run,
    assert_refuses,
    assets,
    sb,
)
from layout.grid import BevGrid
from tracking import BlobTracker, extract_blobs, preset


def _toml(sb: Path, text: str) -> None:
    (sb / "c.toml").write_text(text)


def _zero_p2(sb: Path) -> None:
    _results(sb)
    path = sb / "root/calib/0000.txt"
    lines = ["P2: " + " ".join(["0"] * 12) if ln.startswith("P2") else ln for ln in path.read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")


def _prediction(values: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, road=np.zeros((128, 128), np.float32), vehicle=values.astype(np.float32))
    return buf.getvalue()


def _twice_listed(sb: Path) -> None:
    _eval_layout_data(sb, _prediction(np.zeros((128, 128))))
    (sb / "ev/val.txt").write_text("0000_000000\n0000_000000\n")


def _finished_run(sb: Path) -> None:
    """A train-layout run of one epoch on a one-image dataset, finished: its last.pt."""
    _eval_layout_data(sb, None)
    _toml(sb, "[model]\ninput_width_px = 128\ninput_height_px = 128\nkinds = [\"vehicle\"]\n"
              "[train]\nepochs = 1\nbatch_size = 2\n[data]\nval_fraction = 0.2\n")
    from PIL import Image

    for kind in ("images", "vehicle", "road"):
        for i in range(1, 5):
            Image.fromarray(np.zeros((128, 128), np.uint8)).save(sb / "ev" / kind / f"0000_00000{i}.png")
    assert _run(["train-layout", "--config", str(sb / "c.toml"), "--data", str(sb / "ev"), "--out",
                 str(sb / "run"), "--num-workers", "0"]) == 0


DEEP = "x = " + "[" * 20_000 + "1" + "]" * 20_000 + "\n"

TRACK = ["track", *R, "--seq", "0", "--config", "{sb}/c.toml", "--out", "{sb}/out"]
SYNTH = ["synth", "--config", "{sb}/c.toml", "--out", "{sb}/ds", "--scenes", "1", "--frames", "5", "--no-images"]
TRAIN_FORECAST = ["train-forecast", "--config", "{sb}/c.toml", "--out", "{sb}/run/m.pt"]
TRAIN_LAYOUT = ["train-layout", "--config", "{sb}/c.toml", "--out", "{sb}/run"]


def _config(case_id: str, argv: list[str], toml: str, fragment: str, output: str) -> tuple:
    """A row whose command reads ``{sb}/c.toml`` holding ``toml`` and refuses it (exit 2)."""
    return case_id, argv, lambda sb: _toml(sb, toml), 2, fragment, output


# id, argv, setup(sb), exit status, fragment of the message, the output the case may touch
CASES = [
    # -- item 5: physical ranges of config keys and options
    _config("track-frame-rate-absurd", TRACK, "[tracker]\nframe_rate_hz = 1e308\n",
            "tracker.frame_rate_hz must be within ±1e+09", "out"),
    _config("track-frame-rate-out-of-range", TRACK, "[tracker]\nframe_rate_hz = 5000.0\n",
            "TrackerConfig.frame_rate_hz must be in [0.1, 1000] Hz, got 5000.0", "out"),
    _config("track-max-age-huge", TRACK, "[tracker]\nmax_age = 1000000000000000000\n",
            "tracker.max_age must be within", "out"),
    _config("track-max-age-out-of-range", TRACK, "[tracker]\nmax_age = 5000\n",
            "TrackerConfig.max_age must be in [0, 1000] frames", "out"),
    _config("track-config-nested-too-deep", TRACK, DEEP, "c.toml: invalid TOML: arrays or tables nested too deeply",
            "out"),
    _config("synth-camera-height-absurd", SYNTH, "[world]\ncamera_height_m = 50.0\n",
            "WorldConfig.camera_height_m must be in [0.2, 10] m, got 50.0", "ds"),
    _config("synth-warmup-endless", SYNTH, "[world]\nwarmup_s = 1e6\n", "WorldConfig.warmup_s must be in [0, 600] s",
            "ds"),
    ("synth-val-scenes-beyond-scenes", ["synth", "--out", "{sb}/ds", "--scenes", "1", "--val-scenes", "5",
                                        "--frames", "5", "--no-images"], None, 2,
     "--val-scenes 5 must be below --scenes 1", "ds"),
    _config("track-noise-absurd", TRACK, "[smoothing]\nmeasurement_noise_m = 1e300\n",
            "smoothing.measurement_noise_m must be within ±1e+09", "out"),
    _config("track-smoothing-out-of-range", TRACK, "[smoothing]\nprocess_noise = 1e5\n",
            "SmoothingConfig.process_noise must be in [1e-06, 10000] m²/s³", "out"),
    _config("track-raster-out-of-range", TRACK, "[raster]\nscore_scale = 5000.0\n",
            "RasterConfig.score_scale must be in [0.001, 1000]", "out"),
    _config("train-forecast-epochs-out-of-range", TRAIN_FORECAST, "[train]\nepochs = 1000000\n",
            "ForecastTrainConfig.epochs must be in [1, 100000] epochs", "run"),
    _config("train-forecast-model-out-of-range", TRAIN_FORECAST, "[model]\nframe_rate_hz = 1e5\n",
            "ForecastModelConfig.frame_rate_hz must be in [0.1, 1000] Hz", "run"),
    _config("train-forecast-windows-out-of-range", TRAIN_FORECAST, "[windows]\nfuture_frames = 100000\n",
            "WindowConfig.future_frames must be in [1, 1000] frames", "run"),
    _config("train-layout-hue-out-of-range", ["train-layout", "--config", "{sb}/c.toml", "--out", "{sb}/run"],
            "[train]\nhue = 2.0\n", "TrainSection.hue must be in [0, 0.5]", "run"),
    _config("train-layout-model-out-of-range", TRAIN_LAYOUT, "[model]\ninput_height_px = 8192\n",
            "ModelSection.input_height_px must be in [128, 4096] px, got 8192", "run"),
    _config("train-layout-data-out-of-range", TRAIN_LAYOUT, "[data]\nval_fraction = 1.5\n",
            "data.val_fraction must lie in (0, 1), got 1.5", "run"),
    _config("track-blobs-out-of-range", TRACK, "[tracker.blobs]\nvehicle_length_m = 500.0\n",
            "BlobConfig.vehicle_length_m must be in [0.5, 50] m, got 500.0", "out"),
    _config("track-footprint-classes-out-of-range", TRACK, "[tracker.blobs.class_thresholds]\n"
            "truck_max_width_m = 1000.0\n", "FootprintClasses.truck_max_width_m must be in [0.1, 100] m", "out"),
    _config("synth-render-out-of-range", SYNTH, "[render]\nground_far_m = 1e5\n",
            "RenderConfig.ground_far_m must be in [45, 2000] m, got 100000.0", "ds"),
    _config("synth-render-ground-raster-too-large", SYNTH, "[render]\nground_res_m = 0.01\n",
            "RenderConfig: the ground raster", "ds"),
    # -- item 4: files checked against what they claim to be
    ("eval-track-zero-p2", ["eval-track", *R, "--seq", "0", "--results", "{sb}/res"], _zero_p2, 2,
     "0000.txt: P2 is no camera projection: expected positive focal lengths", None),
    ("eval-layout-nan-prediction", ["eval-layout", "--data", "{sb}/ev", "--predictions", "{sb}/pred", "--split",
                                    "all", "--kind", "vehicle"],
     lambda sb: _eval_layout_data(sb, _prediction(np.full((128, 128), np.nan))), 2,
     "0000_000000.npz: layout array 'vehicle' holds 16384 non-finite cell(s)", None),
    ("eval-layout-not-probabilities", ["eval-layout", "--data", "{sb}/ev", "--predictions", "{sb}/pred", "--split",
                                       "all", "--kind", "vehicle"],
     lambda sb: _eval_layout_data(sb, _prediction(np.full((128, 128), 5.0))), 2,
     "values in [5, 5]; expected probabilities in [0, 1]", None),
    ("eval-layout-negative-grid", ["eval-layout", "--data", "{sb}/ev", "--predictions", "{sb}/pred", "--split",
                                   "all", "--kind", "vehicle"],
     lambda sb: _eval_layout_data(sb, _prediction(np.full((128, 128), -4.0))), 2,
     "expected probabilities in [0, 1]", None),
    ("eval-layout-id-listed-twice", ["eval-layout", "--data", "{sb}/ev", "--predictions", "{sb}/pred", "--split",
                                     "val", "--kind", "vehicle"], _twice_listed, 2,
     "val.txt:2: ID '0000_000000' is listed twice (first on line 1)", None),
    ("train-layout-resume-finished", ["train-layout", "--config", "{sb}/c.toml", "--data", "{sb}/ev", "--out",
                                      "{sb}/run", "--resume", "{sb}/run/last.pt", "--num-workers", "0"],
     _finished_run, 2, "the checkpoint is at epoch 1 (batch 0) of [train] epochs = 1: the run is finished", None),
]


@pytest.mark.parametrize("argv, setup, status, fragment, output", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_command_refuses_in_one_line_and_touches_nothing(sb, capsys, argv, setup, status, fragment, output):  # noqa: F811
    assert_refuses(sb, capsys, argv, setup, status, fragment, output)
    out_path = sb / output if output else None
    assert not (out_path is not None and out_path.exists() and any(out_path.rglob("*"))), "an output was written"


def test_the_noise_model_states_its_ranges():
    """Noise values of 1e308 raised OverflowError deep in the model; the config now refuses them."""
    from layout.noise import NoiseConfig

    with pytest.raises(BevappsError, match=r"NoiseConfig.shift_sigma_m must be in \[0, 40\] m, got 1e\+308"):
        NoiseConfig(shift_sigma_m=1e308)
    with pytest.raises(BevappsError, match="false_blobs_per_frame must be in"):
        NoiseConfig(false_blobs_per_frame=1e308)
    NoiseConfig(shift_sigma_m=0.5, false_blobs_per_frame=0.3)


def test_a_tracker_refuses_a_non_rigid_ego_motion():
    """BlobTracker.update checks the ego motion as the CLI checks the pose files."""
    grid = BevGrid()
    occupancy = np.zeros((grid.size, grid.size), np.float32)
    occupancy[60:66, 60:63] = 1.0
    tracker = BlobTracker(preset("default"))
    tracker.update(extract_blobs(occupancy, grid, frame=0))
    with pytest.raises(BevappsError, match="cur_T_prev must be a rigid transform"):
        tracker.update(extract_blobs(occupancy, grid, frame=1), np.diag([2.0, 1.0, 1.0, 1.0]))  # a scale
    sheared = np.eye(4)
    sheared[0, 2] = 0.5
    with pytest.raises(BevappsError, match="rigid"):
        tracker.update(extract_blobs(occupancy, grid, frame=1), sheared)
    moved = np.eye(4)
    moved[2, 3] = -1.0  # one metre ahead: rigid
    tracker.update(extract_blobs(occupancy, grid, frame=1), moved)


def test_eval_track_drops_predictions_typed_as_no_vehicle(sample_root):
    """Car results typed Pedestrian are no Car candidates (MOTA 1.0 before): every Car is a miss."""
    ds = KittiTracking(sample_root)
    labels = ds.labels("0000")
    cars = labels[labels.type == "Car"]
    assert evaluate_sequences(ds, {"0000": cars})["overall"]["MOTA"] > 0.99
    walkers = dataclasses.replace(cars, type=np.full(len(cars), "Pedestrian"))
    row = evaluate_sequences(ds, {"0000": walkers})["overall"]
    assert row["MOTA"] == 0.0 and row["FP"] == 0 and row["FN"] == row["GT"] > 0
