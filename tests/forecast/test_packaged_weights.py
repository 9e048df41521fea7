"""The shipped default forecaster: it loads (weights_only), is the documented model (the CTRV
prior with a trained residual read-out, selected on validation), stays small and forecasts a
plain straight drive close to that straight line."""

from __future__ import annotations

import numpy as np
import torch

from forecast.inputs.adapter import gaussian_heatmaps
from forecast.network.checkpoint import DEFAULT_WEIGHTS
from forecast.network.model import ConvLSTMENet
from layout.grid import BevGrid


def test_packaged_weights_load_and_forecast_a_straight_drive():
    assert DEFAULT_WEIGHTS.stat().st_size <= 10 * 2**20
    model = ConvLSTMENet.pretrained()
    c = model.config
    assert (c.frame, c.frame_velocity, c.head, c.input_pool, c.offset_head) == ("cv", "ctrv", "pooled", 4, 64)
    assert c.offset_road_view
    assert not model.training
    # the residual read-out and its road head are trained (not the zero they start at)
    assert float(model.offset_head.layers[2].weight.detach().abs().max()) > 1e-3
    assert float(model.offset_head.road_layers[2].weight.detach().abs().max()) > 1e-3
    # a car 12 m ahead driving straight away at 8 m/s, nothing else in the scene
    grid = BevGrid(c.grid_size, c.grid_range_m)
    k = np.arange(40.0)
    xz = np.stack([np.full(40, -1.5), 12.0 + 0.8 * k], -1)
    frames = np.zeros((10, 5, c.grid_size, c.grid_size), np.float32)
    frames[:, 0] = gaussian_heatmaps(xz[:10], grid, 1.0)
    with torch.inference_mode():
        out = model.forecast(torch.from_numpy(frames), 30, history_xz_m=torch.tensor(xz[:10], dtype=torch.float32))
    traj = out.trajectory_xz_m.numpy()
    assert traj.shape == (30, 2) and np.isfinite(traj).all()
    err = np.linalg.norm(traj - xz[10:], axis=-1)
    assert err[9] < 0.5 and err[-1] < 2.0, err  # the prior (CTRV) is exact here; the learned correction is small
    assert out.grid_heatmaps().shape == (30, c.grid_size, c.grid_size)


def test_packaged_weights_record_their_selection():
    """The checkpoint keeps the validation records of the run that selected it (run Q of the
    model card: the road head refitted on the online path's windows): the kept weights score
    best by the criterion, below the previous packaged model's 0.9859 on the same validation
    windows (the start of the head fit, its epoch 0, on the recorded states)."""
    from bevcore.checkpoints import load_weights_file

    payload = load_weights_file(DEFAULT_WEIGHTS)
    history = payload["history"]
    best = [r for r in history if r["best"]]
    assert best and best[-1]["score"] == min(r["score"] for r in history)
    fit = payload["head_fit"]
    assert fit[0]["epoch"] == 0 and abs(fit[0]["score"] - 0.9859) < 1e-4
    assert best[-1]["score"] < fit[0]["score"]
    assert set(best[-1]["val"]) == {"real", "synth", "synth_2"}
    cfg = payload["train_config"]
    assert set(cfg["val_sequences"]).isdisjoint(cfg["train_sequences"])
    assert not {"0000", "0005", "0006", "0009"} & {*cfg["train_sequences"], *cfg["val_sequences"]}  # the test split
