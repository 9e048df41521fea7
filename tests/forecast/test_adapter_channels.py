"""INFER's channels on a hand-made scene: one target, one other car, a road strip."""

import numpy as np
import pytest
import torch

from forecast.inputs.adapter import (
    CHANNELS,
    AdapterConfig,
    InferAdapter,
    gaussian_heatmaps,
    render_channels,
)
from forecast.inputs.feedback import minmax_normalise, rollout_input
from bevcore.errors import BevappsError
from layout import BevGrid, Layout
from layout.raster import rasterise_boxes
from tracking.types import Detections



GRID = BevGrid(128, 40.0)
# the target's centre is the centre of native cell (96, 64): x = 64.5·0.3125 − 20, z = 40 − 96.5·0.3125
TARGET_XZ = np.array([0.15625, 9.84375])
OTHER_XZ = np.array([-10.46875, 19.84375])  # centre of native cell (64, 30)


def scene():
    boxes = rasterise_boxes(
        np.stack([TARGET_XZ, OTHER_XZ]),
        np.array([[4.0, 2.0], [4.0, 2.0]]),
        np.array([-np.pi / 2, -np.pi / 2]),
        GRID,
    )
    road = np.zeros(GRID.shape, np.float32)
    road[:, 56:72] = 1.0  # a 5 m wide strip straight ahead, x ∈ [−2.5, 2.5)
    layout = Layout(road=road, vehicle=boxes.occupancy, grid=GRID, frame=3)
    dets = Detections(
        centre_xz_m=np.stack([TARGET_XZ, OTHER_XZ]),
        size_lw_m=np.array([[4.0, 2.0], [4.0, 2.0]]),
        yaw_rad=np.array([-np.pi / 2, -np.pi / 2]),
        score=np.ones(2),
        area_m2=np.full(2, 8.0),
        label_image=boxes.label_image,
        grid=GRID,
        frame=3,
        track_id=np.array([7, 9]),
    )
    return layout, dets


def test_channel_order_and_contents_native():
    layout, dets = scene()
    fc = InferAdapter(AdapterConfig(), GRID).frame_channels(layout, dets, [7], sequence="hand")
    ch = fc.channels[0]
    assert CHANNELS == ("target", "lane", "obstacles", "road", "vehicles")
    assert ch.shape == (5, 128, 128) and ch.dtype == np.float32
    # 0: heatmap peaking (value 1) at the target's blob centre
    assert np.unravel_index(ch[0].argmax(), ch[0].shape) == (96, 64)
    assert ch[0].max() == pytest.approx(1.0)
    # 1, 2: no source provides lanes or obstacles
    assert not ch[1].any() and not ch[2].any()
    # 3: the road strip, unchanged
    np.testing.assert_array_equal(ch[3], layout.road)
    # 4: the other car only — the target's own blob is removed
    target_cells = dets.label_image == 1
    other_cells = dets.label_image == 2
    assert target_cells.sum() > 50 and other_cells.sum() > 50
    assert not ch[4][target_cells].any()
    np.testing.assert_array_equal(ch[4][other_cells], 1.0)
    assert ch[4].sum() == other_cells.sum()
    # and the other car, as a target, sees the first car as "other"
    fc9 = InferAdapter(AdapterConfig(), GRID).frame_channels(layout, dets, [9])
    assert fc9.channels[0, 4].sum() == target_cells.sum()
    assert np.unravel_index(fc9.channels[0, 0].argmax(), GRID.shape) == (64, 30)


def test_mask_target_is_the_blob():
    layout, dets = scene()
    ch = InferAdapter(AdapterConfig(target="mask"), GRID).frame_channels(layout, dets, [7]).channels[0]
    np.testing.assert_array_equal(ch[0], (dets.label_image == 1).astype(np.float32))


def test_batched_over_targets_and_frames():
    layout, dets = scene()
    t = 3
    road = np.repeat(layout.road[None], t, 0)
    veh = np.repeat(layout.vehicle[None], t, 0)
    lab = np.repeat(dets.label_image[None], t, 0)
    labels = np.array([[1] * t, [2] * t])
    xz = np.stack([np.repeat(TARGET_XZ[None], t, 0), np.repeat(OTHER_XZ[None], t, 0)])
    out = render_channels(road, veh, lab, labels, xz, GRID, AdapterConfig())
    assert out.shape == (2, 3, 5, 128, 128)
    single = InferAdapter(AdapterConfig(), GRID).frame_channels(layout, dets, [7, 9]).channels
    for ti in range(t):
        np.testing.assert_array_equal(out[:, ti], single)


def test_infer_grid_placement():
    layout, dets = scene()
    ch = InferAdapter(AdapterConfig(grid="infer"), GRID).frame_channels(layout, dets, [7]).channels[0]
    assert ch.shape == (5, 256, 256)
    # target (0.15625, 9.84375) → INFER (256 − 19.6875, 128 + 0.3125) → cell (236, 128)
    assert np.unravel_index(ch[0].argmax(), ch[0].shape) == (236, 128)
    # road strip x ∈ [−2.5, 2.5) → INFER columns 123–132, only on rows 176–255 (our 40 m)
    assert ch[3][200, 123:133].min() == pytest.approx(1.0)
    assert ch[3][200, 120] == 0 and ch[3][200, 135] == 0
    assert ch[3][:176].max() == 0 and ch[3][:, :88].max() == 0 and ch[3][:, 168:].max() == 0
    # other car (−10.47, 19.84) → INFER cell (216, 107); the target's cell has no vehicle
    assert ch[4][216, 107] > 0.9
    assert ch[4][236, 128] == 0


def test_ego_compensation_moves_context_and_target():
    layout, dets = scene()
    T = np.eye(4)
    T[2, 3] = -2.5  # the reference frame is 2.5 m further ahead: everything is 8 rows closer
    fc = InferAdapter(AdapterConfig(), GRID).frame_channels(layout, dets, [7], ref_T_frame=T)
    ch = fc.channels[0]
    assert np.unravel_index(ch[0].argmax(), GRID.shape) == (104, 64)
    np.testing.assert_allclose(fc.centre_xz_m[0], TARGET_XZ - [0, 2.5])
    shifted = np.zeros_like(layout.vehicle)
    shifted[8:] = (layout.vehicle * (dets.label_image != 1))[:-8]
    np.testing.assert_allclose(ch[4], shifted, atol=1e-6)


def test_gaussian_heatmap_values():
    h = gaussian_heatmaps(TARGET_XZ, GRID, sigma_m=1.0)
    # one cell to the right is 0.3125 m away
    assert h[96, 65] == pytest.approx(np.exp(-(0.3125**2) / 2), rel=1e-6)
    with pytest.raises(BevappsError, match="non-finite"):
        gaussian_heatmaps(np.array([np.nan, 1.0]), GRID, 1.0)


@pytest.mark.parametrize("context", ["frozen", "per-frame"])
def test_rollout_input_frozen_vs_per_frame(context, rng):
    cfg = AdapterConfig(context=context)
    last = torch.from_numpy(rng.random((2, 5, 16, 16)).astype(np.float32))
    now = torch.from_numpy(rng.random((2, 4, 16, 16)).astype(np.float32))
    prev = torch.from_numpy(rng.normal(size=(2, 1, 16, 16)).astype(np.float32)) * 7 + 3
    x = rollout_input(prev, last, cfg, context_now=now)
    assert x.shape == (2, 5, 16, 16)
    expected_ctx = last[:, 1:] if context == "frozen" else now
    torch.testing.assert_close(x[:, 1:], expected_ctx)
    # channel 0 is the fed-back output, min–max normalised per sample
    for b in range(2):
        p = prev[b, 0]
        torch.testing.assert_close(x[b, 0], (p - p.min()) / (p.max() - p.min()))
    if context == "per-frame":
        with pytest.raises(BevappsError, match="per-frame"):
            rollout_input(prev, last, cfg)


def test_minmax_normalise_edge_cases():
    flat = torch.full((1, 1, 4, 4), 2.5)
    assert minmax_normalise(flat).abs().max() == 0
    bad = torch.zeros((1, 1, 4, 4))
    bad[0, 0, 1, 1] = float("nan")
    with pytest.raises(BevappsError, match="seq 0004 frame 12 id 3"):
        minmax_normalise(bad, where="seq 0004 frame 12 id 3")


def test_bad_input_messages():
    layout, dets = scene()
    adapter = InferAdapter(AdapterConfig(), GRID)
    with pytest.raises(BevappsError, match=r"sequence 0007 frame 3: target id 5 is not among"):
        adapter.frame_channels(layout, dets, [5], sequence="0007")
    # an occluded target with a predicted position is drawn there and flagged
    fc = adapter.frame_channels(layout, dets, [5], predicted_xz_m={5: np.array([0.15625, 20.15625])})
    assert fc.predicted.tolist() == [True]
    assert np.unravel_index(fc.channels[0, 0].argmax(), GRID.shape) == (63, 64)
    assert fc.channels[0, 4].sum() == (dets.label_image > 0).sum()  # nothing removed
    other = Layout.empty(BevGrid(64, 40.0), frame=3)
    with pytest.raises(BevappsError, match="grid mismatch"):
        adapter.frame_channels(other, dets, [7], sequence="0007")
    with pytest.raises(BevappsError, match="valid: heatmap, mask"):
        AdapterConfig(target="dots")
    with pytest.raises(BevappsError, match="valid: frozen, per-frame"):
        AdapterConfig(context="oracle")
