"""One forecasting path: ground-truth tracks fed through the online forecaster of ``bevapps
forecast`` give exactly the forecasts that ``eval-forecast`` scores for the same windows.

A seeded synthetic scene (road, lane and obstacle layouts, ego poses, several vehicles) and the
packaged model: the windows of ``eval-forecast`` (the checkpoint's adapter and window rules,
``predict_windows``) against :class:`bevapps.forecasting.run.OnlineForecaster` observing the scene's
frames one by one and forecasting each window's target from its ground-truth history at the
window's last observed frame (the standing windows of one frame share its standing motion on
both paths). CPU, seeded, a few seconds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bevapps.commands.train_forecast import native_windows
from bevapps.forecasting.run import OnlineForecaster, TargetHistory, make_forecaster
from bevapps.kitti import KittiTracking
from bevcore.checkpoints import load_weights_file
from bevcore.tomlconfig import dataclass_from_dict

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory):
    from bevapps.synth.config import RenderConfig, SynthConfig
    from bevapps.synth.writer import write_dataset

    root = tmp_path_factory.mktemp("paths") / "scene"
    write_dataset(root, 1, 50, seed=1, config=SynthConfig(render=RenderConfig(image_scale=0.1)), progress=False)
    return root


def test_ground_truth_tracks_through_the_online_path_give_the_eval_forecast_forecasts(scene_root):
    from forecast.evaluation.evaluate import predict_windows
    from forecast.inputs.adapter import AdapterConfig
    from forecast.network.checkpoint import DEFAULT_WEIGHTS
    from forecast.network.model import ConvLSTMENet
    from forecast.inputs.windows import WindowConfig

    torch.manual_seed(0)
    dataset = KittiTracking(scene_root)
    # eval-forecast: the checkpoint's adapter and windows, the unfused model, predict_windows with the
    # packaged history conditioning
    payload = load_weights_file(DEFAULT_WEIGHTS)
    model = ConvLSTMENet.from_checkpoint(payload, DEFAULT_WEIGHTS).eval()
    adapter = dataclass_from_dict(AdapterConfig, dict(payload["adapter"]), DEFAULT_WEIGHTS, prefix="adapter.")
    windows = dataclass_from_dict(WindowConfig, {k: list(v) if isinstance(v, tuple) else v
                                                 for k, v in dict(payload["windows"]).items()},
                                  DEFAULT_WEIGHTS, prefix="windows.")
    data = native_windows(dataset, ["0000"], adapter, windows, model.config)
    assert len(data) >= 3  # several windows, of more than one vehicle
    assert len({w.track_id for w in data.windows}) >= 2
    # the online path: the forecaster of `bevapps forecast` (batch norms folded), frame by frame
    forecaster = make_forecaster("model")
    offline = predict_windows(model, data, adapter, batch_size=8, conditioning=forecaster.conditioning).model_xz_m
    scene = data.scenes["0000"]
    assert scene.lane is not None and scene.obstacles is not None and scene.road.any()

    online = OnlineForecaster(forecaster, forecaster.grid, poses=scene.frame0_T_cam, sequence="0000")
    assert online.ego_compensated
    h = windows.history_frames
    by_frame: dict[int, dict[int, int]] = {}  # last observed frame → track id → window index
    for i, w in enumerate(data.windows):
        by_frame.setdefault(int(w.frames[h - 1]), {})[w.track_id] = i
    got: dict[int, np.ndarray] = {}
    for t in range(scene.num_frames):
        online.observe(t, scene.vehicle[t], scene.label_image[t], scene.road[t], lane=scene.lane[t],
                       obstacles=scene.obstacles[t])
        targets = by_frame.get(t, {})
        histories = {tid: TargetHistory(data.windows[i].centre_xz_m[:h], data.windows[i].size_lw_m[:h],
                                        data.windows[i].yaw_rad[:h], data.windows[i].label[:h])
                     for tid, i in targets.items()}
        for r in online.forecast_targets(t, histories):
            got[targets[r["track_id"]]] = np.asarray(r["future_xz_m"])
    assert sorted(got) == list(range(len(data)))
    online_xz = np.stack([got[i] for i in range(len(data))])
    assert online_xz.shape == offline.shape
    # the same forecasts: 0.1 mm rounding of the JSONL records, float differences of the folded batch norms
    np.testing.assert_allclose(online_xz, offline, atol=2e-3)
    assert np.abs(np.diff(offline, axis=1)).max() > 0.05  # the vehicles move: nothing trivially equal
    # two standing windows share a frame here, so the shared standing motion acts on both paths
    alone = predict_windows(model, data, adapter, batch_size=8,
                            conditioning=dataclasses.replace(forecaster.conditioning, pool_sigma_mps=0.0)).model_xz_m
    assert np.abs(alone - offline).max() > 0.05


def test_the_online_forecaster_refuses_a_history_it_did_not_observe():
    from bevcore.errors import BevappsError

    forecaster = make_forecaster("constant-velocity")
    from layout.grid import BevGrid

    online = OnlineForecaster(forecaster, BevGrid())
    zeros = np.zeros((128, 128), np.float32)
    for t in range(5):
        online.observe(t, zeros, np.zeros((128, 128), np.int32))
    hist = TargetHistory(np.zeros((10, 2)), np.ones((10, 2)), np.zeros(10), np.zeros(10, np.int64))
    with pytest.raises(BevappsError, match=r"frame\(s\) \[-5, -4, -3, -2, -1\] of the history were not observed"):
        online.forecast_targets(4, {1: hist})
    for t in range(5, 12):
        online.observe(t, zeros, np.zeros((128, 128), np.int32))
    with pytest.raises(BevappsError, match="history of target 1 must have 10 frames"):
        online.forecast_targets(11, {1: TargetHistory(np.zeros((9, 2)), np.ones((9, 2)), np.zeros(9),
                                                      np.zeros(9, np.int64))})
    rec = online.forecast_targets(11, {1: hist})
    assert rec[0]["track_id"] == 1 and len(rec[0]["future_xz_m"]) == 30
