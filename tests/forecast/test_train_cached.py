"""The offset head (the residual read-out) and the cached-window trainer (32² grids)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from forecast.baselines import constant_turn_rate
from forecast.inputs.adapter import AdapterConfig, gaussian_heatmaps
from forecast.network.config import ForecastModelConfig
from forecast.network.model import ConvLSTMENet
from forecast.network.moving_frame import fit_frame_motion
from forecast.network.offset_head import OffsetHead, kinematic_features
from forecast.train.cached import (
    CachedTrainConfig,
    WindowCache,
    load_cache,
    mirror_cache_batch,
    rollout_positions,
    save_cache,
    selection_score,
    train_cached,
)
from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError, InputFormatError
from layout.grid import BevGrid
from forecast.network.steps import channel_centres, prepare
from forecast.network.rollout import precondition_prepared

GRID = BevGrid(32)  # 1.25 m cells
ADAPTER = AdapterConfig(sigma_m=1.5, ego_compensation=False)
MODEL = ForecastModelConfig(grid_size=32, widths=(6, 8, 12), stage1_blocks=(), stage2_blocks=(), decoder_blocks=(0, 0),
                            input_pool=1, frame="cv", frame_velocity="ctrv", head="pooled", prior_sigma_m=2.0,
                            offset_head=16, offset_scale_m=0.05)


def track(start=(-3.0, 10.0), speed=0.6, heading=math.radians(70), accel=0.0, yaw=0.0, n=20) -> np.ndarray:
    """(n, 2) centres: speed m/frame, heading from +x, accel m/frame² along the path, yaw rad/frame."""
    k = np.arange(n)
    th = heading + yaw * k
    v = speed + accel * k
    return np.asarray(start) + np.cumsum(np.stack([v * np.cos(th), v * np.sin(th)], -1), 0) - \
        np.array([v[0] * np.cos(th[0]), v[0] * np.sin(th[0])])


def frames_of(xz: np.ndarray, history: int = 10) -> np.ndarray:
    f = np.zeros((history, 5, 32, 32), np.float32)
    f[:, 0] = gaussian_heatmaps(xz[:history], GRID, ADAPTER.sigma_m)
    return f


def cache_of(tracks: list[np.ndarray], model: ConvLSTMENet, history: int = 10) -> WindowCache:
    x = torch.from_numpy(np.stack([frames_of(t, history) for t in tracks]))
    b, t = x.shape[:2]
    prepared = prepare(model, x.flatten(0, 1)).unflatten(0, (b, t)).to(torch.float16)
    xz = torch.tensor(np.stack(tracks), dtype=torch.float32)
    return WindowCache(prepared, xz[:, :history], xz[:, history:], ["synthetic"] * len(tracks))


def test_untrained_offset_head_is_exactly_its_prior():
    torch.manual_seed(0)
    model = ConvLSTMENet(MODEL).eval()
    plain = ConvLSTMENet(dataclasses.replace(MODEL, offset_head=0)).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("offset_head.")})
    xz = track(yaw=0.04)
    hist = torch.tensor(xz[:10], dtype=torch.float32)
    with torch.inference_mode():
        a = model.forecast(torch.from_numpy(frames_of(xz)), 10, adapter=ADAPTER, history_xz_m=hist)
        b = plain.forecast(torch.from_numpy(frames_of(xz)), 10, adapter=ADAPTER, history_xz_m=hist)
    np.testing.assert_allclose(a.trajectory_xz_m.numpy(), b.trajectory_xz_m.numpy(), atol=1e-4)
    ctrv = constant_turn_rate(xz[None, :10], 10)[0]
    np.testing.assert_allclose(a.trajectory_xz_m.numpy(), ctrv, atol=0.02)


def test_precondition_prepared_is_precondition_on_prepared_frames():
    torch.manual_seed(1)
    model = ConvLSTMENet(MODEL).eval()
    torch.nn.init.normal_(model.offset_head.layers[2].weight, std=0.5)  # a non-zero head
    xz = track(accel=0.02)
    frames = torch.from_numpy(frames_of(xz))[None]
    hist = torch.tensor(xz[None, :10], dtype=torch.float32)
    with torch.inference_mode():
        full = model.forecast(frames, 10, adapter=ADAPTER, history_xz_m=hist).trajectory_xz_m
        cached = rollout_positions(model, prepare(model, frames[0])[None], hist, 10, ADAPTER)
    np.testing.assert_allclose(full.numpy(), cached.numpy(), atol=1e-5)
    assert float((full - torch.tensor(constant_turn_rate(xz[None, :10], 10))).abs().max()) > 1e-3  # it moved
    with pytest.raises(BevappsError, match="history_xz_m"):
        precondition_prepared(model, prepare(model, frames[0])[None], None)


def test_kinematic_features_are_the_same_in_every_direction_and_the_head_turns_with_it():
    xz = track(accel=0.01, yaw=0.02)
    c, s = math.cos(1.1), math.sin(1.1)
    rot = xz @ np.array([[c, s], [-s, c]])  # the same track, turned by 1.1 rad
    feats = []
    for t in (xz, rot):
        hist = torch.tensor(t[None, :10], dtype=torch.float32)
        _, motion = fit_frame_motion(hist, MODEL)
        feats.append(kinematic_features(hist, motion, KITTI_FRAME_RATE_HZ))
    np.testing.assert_allclose(feats[0].kinematics.numpy(), feats[1].kinematics.numpy(), atol=1e-4)
    assert float(feats[1].heading_rad - feats[0].heading_rad) == pytest.approx(1.1, abs=1e-4)
    head = OffsetHead(4, 4, 8, 1.0)
    torch.nn.init.normal_(head.layers[2].weight)
    hb, hs = torch.randn(1, 4, 2, 2), torch.randn(1, 4, 4, 4)
    inc = [head(hb, hs, f, 3)[0].detach().numpy() for f in feats]
    np.testing.assert_allclose(inc[1], np.array([[c, s], [-s, c]]).T @ inc[0], atol=1e-4)  # turned by 1.1 rad too
    with pytest.raises(BevappsError, match="10 observed centres"):
        kinematic_features(torch.zeros(1, 5, 2), torch.zeros(1, 3), KITTI_FRAME_RATE_HZ)


def test_mirror_cache_batch_flips_columns_and_x_where_asked():
    model = ConvLSTMENet(MODEL)
    cache = cache_of([track(), track(start=(4.0, 8.0))], model)
    p, h, f = mirror_cache_batch(cache.prepared.float(), cache.history_xz_m, cache.future_xz_m,
                                 torch.tensor([True, False]))
    torch.testing.assert_close(p[0], cache.prepared[0].float().flip(-1))
    torch.testing.assert_close(p[1], cache.prepared[1].float())
    torch.testing.assert_close(h[0], cache.history_xz_m[0] * torch.tensor([-1.0, 1.0]))
    torch.testing.assert_close(f[1], cache.future_xz_m[1])
    # the mirrored target channel's centroid is the mirrored centre
    centroid = channel_centres(model, p[0, :, 0])
    torch.testing.assert_close(centroid, h[0], atol=0.05, rtol=0)


def test_cache_round_trip_and_refusals(tmp_path):
    model = ConvLSTMENet(MODEL)
    cache = cache_of([track(), track(accel=0.02)], model)
    path = save_cache(cache, tmp_path / "c.pt")
    back = load_cache(path)
    assert back.sequence == cache.sequence and len(back) == 2
    torch.testing.assert_close(back.prepared, cache.prepared)
    model.save(tmp_path / "m.pt")
    with pytest.raises(InputFormatError, match="not a forecast window cache"):
        load_cache(tmp_path / "m.pt")
    with pytest.raises(BevappsError, match="agree in W"):
        WindowCache(cache.prepared, cache.history_xz_m[:1], cache.future_xz_m, ["a", "b"])


def test_train_cached_learns_an_acceleration_and_keeps_the_best(tmp_path):
    """Accelerating cars: CTRV (constant speed) falls behind; the offset head learns the
    speed-up from the observed centres, the decoder staying fixed."""
    rng = np.random.default_rng(0)

    def sample(n):
        return [track(start=(rng.uniform(-6, 6), rng.uniform(6, 12)), speed=rng.uniform(0.3, 0.6),
                      heading=rng.uniform(1.2, 1.9), accel=0.02) for _ in range(n)]

    torch.manual_seed(0)
    model = ConvLSTMENet(MODEL)
    for p in model.decoder.parameters():
        p.requires_grad_(False)
    train = cache_of(sample(16), model)
    val = {"val": cache_of(sample(6), model)}
    before, per = selection_score(model, val, ADAPTER)
    assert before == pytest.approx(1.0, abs=0.02)  # the prior is CTRV, the strongest baseline here
    config = CachedTrainConfig(iterations=60, time_limit_min=0.0, batch_size=8, lr=3e-3, val_every_iterations=30,
                               mirror_probability=0.5, real_weight=1.0)
    out = tmp_path / "best.pt"
    history = train_cached(model, {"train": (train, 1.0)}, val, ADAPTER, config, out, log=lambda _: None)
    assert [r["iteration"] for r in history] == [0, 30, 60]
    best = min(r["score"] for r in history)
    assert best < 0.7 * before, history  # CTRV's error shrinks by more than 30 %
    loaded = ConvLSTMENet.load(out)
    assert selection_score(loaded, val, ADAPTER)[0] == pytest.approx(best, rel=1e-4)  # the best one is kept


def test_cached_train_config_errors():
    with pytest.raises(BevappsError, match="batch_size"):
        CachedTrainConfig(batch_size=0)
    with pytest.raises(BevappsError, match="lr"):
        CachedTrainConfig(lr=0.0)
    with pytest.raises(BevappsError, match="offset_head needs"):
        ForecastModelConfig(offset_head=8, frame="grid")
