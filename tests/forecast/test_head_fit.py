"""The offset head's fit on recorded roll-outs (forecast.train.head_fit), on 32² grids."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from forecast.train.head_fit import fit_offset_head, head_deviations, record_head_inputs
from forecast.network.model import ConvLSTMENet
from forecast.train.cached import rollout_positions, selection_score
from bevcore.errors import BevappsError
from tests.forecast.test_train_cached import ADAPTER, MODEL, cache_of, track


def sample(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [track(start=(rng.uniform(-6, 6), rng.uniform(6, 12)), speed=rng.uniform(0.3, 0.6),
                  heading=rng.uniform(1.2, 1.9), accel=0.02, n=40) for _ in range(n)]


def test_recorded_states_reproduce_the_roll_out_and_the_fit_learns_an_acceleration():
    rng = np.random.default_rng(1)
    torch.manual_seed(0)
    model = ConvLSTMENet(MODEL).eval()
    torch.nn.init.normal_(model.offset_head.layers[2].weight, std=0.05)  # a non-zero head
    for p in model.decoder.parameters():
        p.requires_grad_(False)
    train, val = cache_of(sample(rng, 24), model), cache_of(sample(rng, 8), model)
    rec = record_head_inputs(model, val, ADAPTER)
    assert rec.states.shape[:2] == (8, 30) and rec.frame_index.tolist() == list(range(1, 31))
    with torch.no_grad():
        approx = rec.centres_xz_m + head_deviations(model.offset_head, rec.states, rec.head_input, rec.frame_index,
                                                    model.config.frame_rate_hz)
        exact = rollout_positions(model, val.prepared, val.history_xz_m, 30, ADAPTER)
    # the decoder's scores are zero: the read-out is the prior's centre (up to the soft-argmax's cells)
    assert float((approx - exact).norm(dim=-1).max()) < 0.02
    before = selection_score(model, {"val": val}, ADAPTER)[0]
    history = fit_offset_head(model, {"train": (record_head_inputs(model, train, ADAPTER), 1.0)}, {"val": rec},
                              epochs=40, lr=3e-3, batch_size=8, log=lambda _: None)
    assert [h["epoch"] for h in history] == list(range(41))
    best = min(h["score"] for h in history)
    assert best < 0.7 * history[0]["score"], history[-1]
    # the kept head is the best epoch's, and the exact roll-out agrees that it is better
    assert _approx(model, rec) == pytest.approx(best, rel=1e-4)
    assert selection_score(model, {"val": val}, ADAPTER)[0] < 0.8 * before


def _approx(model: ConvLSTMENet, rec) -> float:
    with torch.no_grad():
        dev = head_deviations(model.offset_head, rec.states, rec.head_input, rec.frame_index, 10.0)
    return float((rec.centres_xz_m + dev - rec.future_xz_m).norm(dim=-1).mean()) / rec.baseline_ade_m


def test_with_a_road_head_only_the_road_head_is_fitted():
    rng = np.random.default_rng(2)
    torch.manual_seed(0)
    model = ConvLSTMENet(dataclasses.replace(MODEL, offset_road_view=True)).eval()
    cache = cache_of(sample(rng, 6), model)
    cache.prepared[:, :, 3, :, 16:] = 1.0  # a road on the right: the road head applies
    first = {k: v.clone() for k, v in model.offset_head.layers.state_dict().items()}
    road = {k: v.clone() for k, v in model.offset_head.road_layers.state_dict().items()}
    rec = record_head_inputs(model, cache, ADAPTER)
    fit_offset_head(model, {"train": (rec, 1.0)}, {"val": rec}, epochs=5, lr=3e-3, batch_size=4, log=lambda _: None)
    for k, v in model.offset_head.layers.state_dict().items():
        torch.testing.assert_close(v, first[k])
    assert any(not torch.equal(v, road[k]) for k, v in model.offset_head.road_layers.state_dict().items())


def test_parts_all_fits_both_heads():
    rng = np.random.default_rng(2)
    torch.manual_seed(0)
    model = ConvLSTMENet(dataclasses.replace(MODEL, offset_road_view=True)).eval()
    cache = cache_of(sample(rng, 6), model)
    cache.prepared[:, :, 3, :, 16:] = 1.0
    first = {k: v.clone() for k, v in model.offset_head.layers.state_dict().items()}
    road = {k: v.clone() for k, v in model.offset_head.road_layers.state_dict().items()}
    rec = record_head_inputs(model, cache, ADAPTER)
    fit_offset_head(model, {"train": (rec, 1.0)}, {"val": rec}, epochs=5, lr=3e-3, batch_size=4, parts="all",
                    log=lambda _: None)
    assert any(not torch.equal(v, first[k]) for k, v in model.offset_head.layers.state_dict().items())
    assert any(not torch.equal(v, road[k]) for k, v in model.offset_head.road_layers.state_dict().items())
    with pytest.raises(BevappsError, match="parts must be"):
        fit_offset_head(model, {"train": (rec, 1.0)}, {"val": rec}, epochs=1, parts="decoder", log=lambda _: None)


def test_head_fit_refusals():
    model = ConvLSTMENet(dataclasses.replace(MODEL, offset_head=0))
    rng = np.random.default_rng(0)
    with pytest.raises(BevappsError, match="offset head"):
        record_head_inputs(model, cache_of(sample(rng, 2), model), ADAPTER)
    with pytest.raises(BevappsError, match="epochs >= 1"):
        fit_offset_head(ConvLSTMENet(MODEL), {}, {}, epochs=0)
