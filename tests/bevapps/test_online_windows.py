"""Training windows from the online path (:mod:`bevapps.forecasting.windows`, ``cache-forecast --online``):
the windows are those ``eval-forecast --online`` scores, with the tracker's history and the labelled
future; the conditioning keeps the moving targets with their fitted history; the command writes
and trains from an online cache. CPU only, tiny data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bevapps.cli import main
from bevapps.forecasting.online_eval import OnlineEvalConfig, evaluate_online
from bevapps.forecasting.forecasters import make_forecaster
from bevapps.kitti import KittiTracking
from bevapps.forecasting.windows import conditioned_windows, online_split_cache, online_window_cache
from bevcore.errors import BevappsError
from forecast.network.conditioning import HistoryConditioning
from forecast.train.cached import WindowCache, load_cache
from tests.bevapps.test_forecast_online_eval import made_root  # noqa: F401  (a fixture)
from tests.bevapps.test_forecast_residual_cli import tiny_config, tiny_root


WIDE = OnlineEvalConfig(observed_only=True)  # the training rule


@pytest.fixture(scope="module")
def model_forecaster():
    return make_forecaster("model")


def test_the_windows_are_those_eval_forecast_online_scores(made_root, model_forecaster):  # noqa: F811
    ds = KittiTracking(made_root)
    scored = evaluate_online(ds, ["0000"], "labels", {"ctrv": make_forecaster("ctrv")})
    got = online_window_cache(ds, ["0000"], "labels", model_forecaster)
    assert got.keys == scored.keys and len(got.cache) == scored.num_windows == 42
    assert got.forecasts == got.tied > len(got.keys)  # every target tied; the window rules drop some
    np.testing.assert_allclose(got.cache.future_xz_m.numpy(), scored.gt_future_xz_m, atol=1e-5)
    # the history is the tracker's (its last centre the one the forecast reports), not the label's
    np.testing.assert_allclose(got.cache.history_xz_m[:, -1].numpy(), scored.centres_xz_m["ctrv"], atol=1e-4)
    assert not np.allclose(got.cache.history_xz_m.numpy(), scored.gt_history_xz_m, atol=1e-3)
    assert tuple(got.cache.prepared.shape[1:]) == (10, 5, 32, 32) and got.cache.prepared.dtype == torch.float16
    # the target's own channel is drawn in every observed frame
    assert bool((got.cache.prepared[:, :, 0].flatten(2).amax(-1) > 0).all())
    # nothing here leaves the grid: the training rule (on the grid over the observed frames) gives the same
    assert online_window_cache(ds, ["0000"], "labels", model_forecaster, config=WIDE).keys == got.keys


def test_the_training_rule_keeps_the_cars_that_leave_the_grid(sample_root, model_forecaster):
    """On the sample's 0000 (the ego drives past parked cars) the training windows are the scored
    ones and those whose vehicle leaves the grid of the forecast frame within the 3 s."""
    ds = KittiTracking(sample_root)
    scored = online_window_cache(ds, ["0000"], "labels", model_forecaster)
    wide = online_window_cache(ds, ["0000"], "labels", model_forecaster, config=WIDE)
    assert set(scored.keys) < set(wide.keys) and len(wide.keys) > 1.2 * len(scored.keys)
    grid = model_forecaster.grid
    left = [i for i, k in enumerate(wide.keys) if k not in set(scored.keys)]
    assert all(not grid.contains(wide.cache.future_xz_m[i].numpy().astype(float)).all() for i in left)


def test_conditioning_keeps_the_moving_targets_with_their_fitted_history():
    t = np.arange(10, dtype=np.float64)
    moving = np.stack([np.full(10, 1.0), 5.0 + 1.0 * t + 0.02 * t**2], 1)  # 10 m/s, accelerating: order 2 exact
    standing = np.array([[3.0, 20.0]] * 10) + np.random.default_rng(0).normal(0, 0.03, (10, 2))
    cache = WindowCache(torch.zeros((2, 10, 5, 4, 4), dtype=torch.float16),
                        torch.from_numpy(np.stack([standing, moving])).float(), torch.zeros((2, 30, 2)), ["a", "b"])
    out = conditioned_windows(cache, HistoryConditioning(), 10.0)
    assert len(out) == 1 and out.sequence == ["b"]
    np.testing.assert_allclose(out.history_xz_m[0].numpy(), moving, atol=1e-4)
    assert len(conditioned_windows(cache, HistoryConditioning(stationary_mps=0.0), 10.0)) == 2


def test_refusals(made_root, model_forecaster):  # noqa: F811
    ds = KittiTracking(made_root)
    with pytest.raises(BevappsError, match="unknown source 'lidar'"):
        online_window_cache(ds, ["0000"], "lidar", model_forecaster)
    with pytest.raises(BevappsError, match="needs the model forecaster"):
        online_window_cache(ds, ["0000"], "labels", make_forecaster("ctrv"))
    with pytest.raises(BevappsError, match="has no files of the source"):
        online_split_cache(ds, ["0000"], ("detections",), model_forecaster)


def test_cache_forecast_online_and_training_from_it(tmp_path, capsys):
    kitti = tiny_root(tmp_path / "kitti", ["0000", "0001", "0002", "0003"])
    synth = [tiny_root(tmp_path / f"synth{i}", ["0000"], synth=True) for i in (1, 2, 3)]
    out = tmp_path / "cache"
    assert main(["cache-forecast", "--online", "labels", "--kitti-root", str(kitti), "--config",
                 str(tiny_config(tmp_path / "tiny.toml")), "--test-seq", "0003", "--synth-train", str(synth[0]),
                 "--synth-train", str(synth[1]), "--synth-val", str(synth[2]),
                 "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["online"] == {"sources": ["labels"], "every": 1}
    assert set(manifest["splits"]) == {"real_train", "real_val", "real_test", "synth_train", "synth_train_2",
                                       "synth_val"}
    train = load_cache(out / "real_train.pt")
    assert len(train) == 2 * len(load_cache(out / "synth_train.pt")) > 0  # two copies of the same frames
    run = tmp_path / "run" / "m.pt"
    assert main(["train-forecast-residual", "--cache", str(out), "--out", str(run), "--iterations", "1",
                 "--val-every-iterations", "1", "--batch-size", "4", "--offset-head", "8", "--freeze-scores",
                 "--road-view", "--head-fit-epochs", "1", "--head-fit-parts", "all"]) == 0
    log = capsys.readouterr().out
    assert "synth_2" in log and "head fit: epoch 1" in log
    assert torch.load(run, weights_only=True)["history"][0]["iteration"] == 0
