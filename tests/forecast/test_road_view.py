"""The road view of the offset head (forecast.inputs.road_view): hand-worked samples on small grids, its
symmetries, and the model with it (a widened head starts as the head it came from)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from forecast.inputs.adapter import AdapterConfig, gaussian_heatmaps
from forecast.network.config import ForecastModelConfig
from forecast.network.model import ConvLSTMENet
from forecast.inputs.road_view import ROAD_VIEW_ACROSS_M, ROAD_VIEW_AHEAD_M, road_view, road_view_points, road_view_size
from forecast.train.cached import residual_start_model, rollout_positions
from bevcore.errors import BevappsError
from layout.grid import BevGrid
from forecast.network.steps import prepare

RANGE_M = 80.0  # 32 cells of 2.5 m: the whole pattern (35 m ahead, ±20 m) fits around the grid's centre
GRID = BevGrid(32, RANGE_M)


def centres() -> np.ndarray:
    return GRID.cell_centres_m()  # (32, 32, 2) (x, z)


def test_straight_road_along_the_heading_gives_features_symmetric_across_it():
    xz = centres()
    road = (np.abs(xz[..., 0]) < 6.0).astype(np.float32)  # a 10 m road (4 cells) along z, centred on x = 0
    lane = (np.abs(xz[..., 0]) < 1.3).astype(np.float32)  # its centre line (2 cells)
    maps = torch.from_numpy(np.stack([lane, np.zeros_like(road), road, np.zeros_like(road)]))[None]
    view = road_view(maps, torch.tensor([[0.0, 10.0]]), torch.tensor([math.pi / 2]), RANGE_M)[0]
    assert view.shape == (5, len(ROAD_VIEW_AHEAD_M), len(ROAD_VIEW_ACROSS_M))
    torch.testing.assert_close(view, view.flip(-1))  # across → −across
    mid = ROAD_VIEW_ACROSS_M.index(0.0)
    assert torch.all(view[2, :, mid] == 1.0) and torch.all(view[2, :, 0] == 0.0)  # on the road, 20 m beside it
    assert torch.all(view[0, :, mid] > 0.4)  # the centre line under the target's path
    assert torch.all(view[4] == 1.0)  # every point on the grid


def test_a_road_bending_right_shows_on_the_right():
    xz = centres()
    road = ((np.abs(xz[..., 0]) < 4.0) & (xz[..., 1] < 20.0)) | ((np.abs(xz[..., 1] - 20.0) < 4.0) & (xz[..., 0] > -4.0))
    maps = torch.zeros(1, 4, 32, 32)
    maps[0, 2] = torch.from_numpy(road.astype(np.float32))
    view = road_view(maps, torch.tensor([[0.0, 5.0]]), torch.tensor([math.pi / 2]), RANGE_M)[0, 2]
    right = view[:, [i for i, a in enumerate(ROAD_VIEW_ACROSS_M) if a > 0]].sum()
    left = view[:, [i for i, a in enumerate(ROAD_VIEW_ACROSS_M) if a < 0]].sum()
    assert float(right) > float(left) + 3.0  # across is positive to the right of the heading (x for heading +z)


def test_a_quarter_turn_of_the_heading_turns_the_pattern():
    pos = torch.tensor([[1.0, 30.0]])
    p0 = road_view_points(pos, torch.tensor([0.3]))[0]
    p1 = road_view_points(pos, torch.tensor([0.3 + math.pi / 2]))[0]
    d0, d1 = p0 - pos[0], p1 - pos[0]
    torch.testing.assert_close(d1, torch.stack([-d0[..., 1], d0[..., 0]], -1))  # rotated by +90°
    # the first ahead point is the start; 5 m ahead is along the heading; +5 m across is to its right
    ahead, across = ROAD_VIEW_AHEAD_M.index(5.0), ROAD_VIEW_ACROSS_M.index(5.0)
    mid = ROAD_VIEW_ACROSS_M.index(0.0)
    torch.testing.assert_close(d0[ahead, mid], torch.tensor([5 * math.cos(0.3), 5 * math.sin(0.3)]))
    torch.testing.assert_close(d0[0, across], torch.tensor([5 * math.sin(0.3), -5 * math.cos(0.3)]))


def test_maps_turned_with_the_heading_give_the_same_view():
    """A map turned a quarter turn about the grid's centre, seen from the turned heading at the
    centre, reads the same samples (every point falls on cell corners in both)."""
    rng = np.random.default_rng(0)
    maps = torch.from_numpy(rng.random((1, 4, 32, 32)).astype(np.float32))
    centre = torch.tensor([[0.0, RANGE_M / 2]])
    a = road_view(maps, centre, torch.tensor([math.pi / 2]), RANGE_M)
    # rows run from far to near: rot90 (counter-clockwise in the array) turns the ground by +90° (x → z)
    b = road_view(torch.rot90(maps, 1, (-2, -1)), centre, torch.tensor([math.pi]), RANGE_M)
    torch.testing.assert_close(a, b)


def test_hand_worked_samples_and_points_off_the_grid():
    maps = torch.zeros(1, 4, 32, 32)
    maps[0, 1, 20, 16] = 1.0  # obstacles: one cell, centre (x 1.25, z 28.75) m on 2.5 m cells
    xz = GRID.cells_to_metres(np.array([20, 16]))
    # heading +x from 5 m left of that cell centre: the point 5 m ahead, 0 across is the cell centre
    view = road_view(maps, torch.tensor([[xz[0] - 5.0, xz[1]]], dtype=torch.float32), torch.tensor([0.0]), RANGE_M)[0]
    ahead, mid = ROAD_VIEW_AHEAD_M.index(5.0), ROAD_VIEW_ACROSS_M.index(0.0)
    assert float(view[1, ahead, mid]) == pytest.approx(1.0)
    assert float(view[1].sum()) == pytest.approx(1.0)  # no other point touches it (points 5 m = 2 cells apart)
    off = road_view(maps + 1.0, torch.tensor([[0.0, RANGE_M - 1.0]]), torch.tensor([math.pi / 2]), RANGE_M)[0]
    assert torch.all(off[4, 1:] == 0.0) and torch.all(off[:4, 1:] == 0.0)  # beyond the far edge: zeros, flagged
    assert road_view_size() == off.numel()
    with pytest.raises(BevappsError, match=r"\(B, C, n, n\)"):
        road_view(maps[0], torch.zeros(1, 2), torch.zeros(1), RANGE_M)
    with pytest.raises(BevappsError, match="positions"):
        road_view_points(torch.zeros(2, 3), torch.zeros(2))


MODEL = ForecastModelConfig(grid_size=32, widths=(6, 8, 12), stage1_blocks=(), stage2_blocks=(), decoder_blocks=(0, 0),
                            input_pool=1, frame="cv", frame_velocity="ctrv", head="pooled", prior_sigma_m=2.0,
                            offset_head=16, offset_scale_m=0.05)


def windows(n: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 10, 5, 32, 32) frames with a road on the right and (n, 10, 2) centres driving ahead."""
    k = np.arange(10.0)
    hist = np.stack([np.stack([np.full(10, -2.0 + i), 5.0 + 0.8 * k], -1) for i in range(n)]).astype(np.float32)
    frames = np.zeros((n, 10, 5, 32, 32), np.float32)
    grid = BevGrid(32)
    for i in range(n):
        frames[i, :, 0] = gaussian_heatmaps(hist[i], grid, 1.5)
    frames[:, :, 3, :, 18:] = 1.0  # road on the right half
    return torch.from_numpy(frames), torch.from_numpy(hist)


def test_a_road_head_added_to_a_trained_head_starts_as_it_and_reads_the_road_only_with_a_layout(tmp_path):
    torch.manual_seed(0)
    plain = ConvLSTMENet(MODEL).eval()
    torch.nn.init.normal_(plain.offset_head.layers[2].weight, std=0.5)  # a trained-looking head
    plain.save(tmp_path / "plain.pt")
    wide = residual_start_model(dataclasses.replace(MODEL, offset_road_view=True), init=tmp_path / "plain.pt").eval()
    assert wide.offset_head.road_layers[0].in_features == plain.offset_head.layers[0].in_features + road_view_size()
    frames, hist = windows()
    prepared = prepare(plain, frames.flatten(0, 1)).unflatten(0, frames.shape[:2])
    no_layout = prepared.clone()
    no_layout[:, :, 1:4] = 0  # no lane, obstacles or road: real KITTI here
    adapter = AdapterConfig(sigma_m=1.5, ego_compensation=False)
    with torch.no_grad():
        a = rollout_positions(plain, prepared, hist, 8, adapter)
        torch.testing.assert_close(rollout_positions(wide, prepared, hist, 8, adapter), a)  # its output layer is zero
        torch.nn.init.normal_(wide.offset_head.road_layers[2].weight, std=0.5)
        c = rollout_positions(wide, prepared, hist, 8, adapter)
        torch.testing.assert_close(rollout_positions(wide, no_layout, hist, 8, adapter),
                                   rollout_positions(plain, no_layout, hist, 8, adapter))  # the gate is shut
    assert float((c - a).abs().max()) > 1e-3  # with a layout the road head moves the forecast
    wide.save(tmp_path / "wide.pt")
    again = ConvLSTMENet.load(tmp_path / "wide.pt")  # weights_only load
    assert again.config.offset_road_view
    with torch.no_grad():
        torch.testing.assert_close(rollout_positions(again.eval(), prepared, hist, 8, adapter), c)


def test_road_view_config_errors():
    with pytest.raises(BevappsError, match="offset_road_view"):
        ForecastModelConfig(offset_road_view=True)  # no offset head
    with pytest.raises(BevappsError, match="offset_road_view"):
        dataclasses.replace(MODEL, offset_road_view=1)


def test_a_checkpoint_from_before_the_road_head_loads_as_it_was(tmp_path):
    torch.manual_seed(0)
    model = ConvLSTMENet(MODEL)
    model.save(tmp_path / "new.pt")
    payload = torch.load(tmp_path / "new.pt", weights_only=True)
    del payload["config"]["offset_road_view"]  # written before the option existed
    torch.save(payload, tmp_path / "old.pt")
    old = ConvLSTMENet.load(tmp_path / "old.pt")
    assert not old.config.offset_road_view and old.offset_head.road_layers is None
    assert old.state_dict().keys() == model.state_dict().keys()
