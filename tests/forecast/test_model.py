"""ConvLSTM, ENet blocks, the ConvLSTM-ENet forecaster and its checkpoints (tiny widths, 32² grids)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevcore.errors import BevappsError, InputFormatError
from forecast.network.convlstm import ConvLSTMCell
from forecast.network.enet import ENet, ENetConfig, parse_block
from forecast.inputs.adapter import AdapterConfig
from forecast.inputs.feedback import minmax_normalise
from forecast.network.config import ForecastModelConfig
from forecast.network.model import ConvLSTMENet
from forecast.network.moving_frame import heatmap_positions
from forecast.network.rollout import RolloutState
from layout.grid import BevGrid
from forecast.network.steps import frame_motion, heatmap, step, step_on_frame
from forecast.network.rollout import continue_rollout, output_offsets


TINY = {"grid_size": 32, "widths": (6, 8, 12), "input_pool": 1}


def tiny_model(seed: int = 0, live_head: bool = True, **kw) -> ConvLSTMENet:
    """A random tiny model. The "cv" frame starts its output layer at zero (the untrained
    model ignores its inputs); live_head gives that layer random weights, so that the tests
    of the machinery see the inputs reach the output."""
    torch.manual_seed(seed)
    m = ConvLSTMENet(ForecastModelConfig(**{**TINY, **kw})).eval()
    if live_head:
        torch.nn.init.normal_(m.decoder.head.weight, std=0.3)
    return m


def frames(b: int = 2, t: int = 4, n: int = 32, seed: int = 1) -> torch.Tensor:
    return torch.rand(b, t, 5, n, n, generator=torch.Generator().manual_seed(seed))


# -- ConvLSTM ------------------------------------------------------------------------------------------


def test_convlstm_step_by_step_equals_sequence_run():
    torch.manual_seed(0)
    cell = ConvLSTMCell(3, 4)
    xs = torch.randn(2, 6, 3, 8, 8)
    hs, (h_seq, c_seq) = cell.unroll(xs)
    state = None
    for t in range(6):
        h, state = cell(xs[:, t], state)
        torch.testing.assert_close(h, hs[:, t])
    torch.testing.assert_close(state[0], h_seq)
    torch.testing.assert_close(state[1], c_seq)
    # the state is carried: a second half from the first half's state equals the whole run
    _, mid = cell.unroll(xs[:, :3])
    hs2, _ = cell.unroll(xs[:, 3:], mid)
    torch.testing.assert_close(hs2, hs[:, 3:])
    # … and it matters: restarting from zeros gives something else
    hs_reset, _ = cell.unroll(xs[:, 3:])
    assert not torch.allclose(hs_reset, hs[:, 3:])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"in_channels": 0, "hidden_channels": 4}, "in_channels"),
    ({"in_channels": 3, "hidden_channels": 4, "kernel_size": 2}, "odd"),
], ids=["no-input", "even-kernel"])
def test_convlstm_bad_construction(kwargs, message):
    with pytest.raises(BevappsError, match=message):
        ConvLSTMCell(**kwargs)


# -- ENet ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "expected"), [
    ("regular", ("regular", 1)), ("dilated4", ("dilated", 4)), ("asymmetric5", ("asymmetric", 5)),
    ("dilated0", BevappsError), ("asymmetric4", BevappsError), ("upsampling", BevappsError),
], ids=["regular", "dilated", "asymmetric", "dilation-0", "even-asym", "unknown"])
def test_parse_block(name, expected):
    if expected is BevappsError:
        with pytest.raises(BevappsError, match="ENet block"):
            parse_block(name)
    else:
        assert parse_block(name) == expected


def test_enet_shapes_and_width_checks():
    net = ENet(ENetConfig(in_channels=5, out_channels=2, widths=(8, 8, 16))).eval()
    assert net(torch.rand(1, 5, 32, 32)).shape == (1, 2, 32, 32)
    with pytest.raises(BevappsError, match="multiples of 8"):
        net(torch.rand(1, 5, 36, 36))
    with pytest.raises(BevappsError, match="must exceed in_channels"):
        ENetConfig(widths=(4, 8, 16))
    with pytest.raises(BevappsError, match="non-decreasing"):
        ENetConfig(widths=(8, 16, 12))


# -- config ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"grid_size": 36}, "multiple of 8"),
    ({"grid_size": 40, "input_pool": 2}, "multiple of 8 × input_pool = 16"),
    ({"position": "mean"}, "valid: argmax, soft-argmax, local-soft-argmax"),
    ({"lstm_kernel": 4}, "odd"),
    ({"stage2_blocks": ("dilated2", "wide")}, "unknown ENet block 'wide'"),
], ids=["grid", "grid-pool", "position", "kernel", "block"])
def test_model_config_errors(kwargs, message):
    with pytest.raises(BevappsError, match=message):
        ForecastModelConfig(**{**TINY, **kwargs})


def test_config_dict_round_trip_and_unknown_key():
    c = ForecastModelConfig(**TINY)
    assert ForecastModelConfig.from_dict(c.to_dict()) == c
    with pytest.raises(InputFormatError, match="unknown key.*num_layers"):
        ForecastModelConfig.from_dict({**c.to_dict(), "num_layers": 3})


# -- forecasts ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("pool", [1, 2], ids=["full-res", "pooled"])
def test_output_shapes_unbatched_and_batched(pool):
    m = tiny_model(input_pool=pool)
    with torch.no_grad():
        m.precondition(frames(1, 4)[0])
        out = m.rollout(steps=6)
        assert out.heatmaps.shape == (6, 32, 32) and out.trajectory_xz_m.shape == (6, 2)
        assert out.steps == 6 and out.horizon_s == pytest.approx(0.6)
        torch.testing.assert_close(out.heatmaps.sum((-1, -2)), torch.ones(6))
        out = m.forecast(frames(3, 4), steps=5)
    assert out.heatmaps.shape == (3, 5, 32, 32) and out.trajectory_xz_m.shape == (3, 5, 2)
    xz = out.trajectory_xz_m.numpy()
    assert (xz[..., 0] >= -20).all() and (xz[..., 0] <= 20).all() and (xz[..., 1] >= 0).all()


def test_batched_equals_one_by_one():
    m = tiny_model()
    x = frames(3, 4)
    with torch.no_grad():
        batched = m.forecast(x, steps=4)
        single = m.forecast(x[1], steps=4)
    torch.testing.assert_close(batched.heatmaps[1], single.heatmaps, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("frame", ["grid", "cv"])
def test_rollout_feeds_back_its_own_prediction(frame):
    """A reference loop that builds every roll-out input from the model's own previous
    heatmap (min–max normalised), context frozen at the last observed frame, must give the
    same scores; ground truth that is offered but masked out must change nothing."""
    m = tiny_model(frame=frame)
    x = frames(2, 4)
    steps = 5
    with torch.no_grad():
        state = m.precondition(x)
        got, _ = continue_rollout(m, state, steps)
        logits, lstm = state.logits, state.lstm
        offsets = output_offsets(m, state, steps)
        ref = [logits]
        for k in range(1, steps):
            fb = minmax_normalise(heatmap(logits)[:, None])
            if frame == "grid":
                logits, lstm = step(m, torch.cat([fb, x[:, -1, 1:]], dim=1), lstm)
            else:  # the fed-back map is on its frame; the frozen context is moved onto it
                logits, lstm = step_on_frame(m, fb, x[:, -1, 1:], offsets[:, k - 1], lstm)
            ref.append(logits)
        torch.testing.assert_close(got, torch.stack(ref, 1))
        # offered ground truth, never used: identical
        truth = torch.rand(2, steps - 1, 32, 32)
        never = torch.zeros(2, steps - 1, dtype=torch.bool)
        masked, _ = continue_rollout(m, state, steps, teacher_heatmaps=truth, teacher_mask=never)
        torch.testing.assert_close(masked, got)
        # … and the forcing path is live: always forcing changes the roll-out
        forced, _ = continue_rollout(m, state, steps, teacher_heatmaps=truth, teacher_mask=~never)
    assert not torch.allclose(forced[:, 1:], got[:, 1:])
    torch.testing.assert_close(forced[:, 0], got[:, 0])  # the first prediction precedes any feedback


@pytest.mark.parametrize("frame", ["grid", "cv"])
def test_frozen_context_equals_per_frame_with_repeated_last_frame(frame):
    m = tiny_model(frame=frame)
    x = frames(2, 3)
    with torch.no_grad():
        frozen = m.forecast(x, steps=4)
        repeated = x[:, -1:, 1:].repeat(1, 3, 1, 1, 1)
        per_frame = m.forecast(x, steps=4, adapter=AdapterConfig(context="per-frame"), future_context=repeated)
        other = m.forecast(x, steps=4, adapter=AdapterConfig(context="per-frame"),
                           future_context=torch.rand(2, 3, 4, 32, 32))
    torch.testing.assert_close(per_frame.heatmaps, frozen.heatmaps)
    assert not torch.allclose(other.heatmaps[:, 1:], frozen.heatmaps[:, 1:])
    with pytest.raises(BevappsError, match="per-frame"):
        m.forecast(x, steps=4, adapter=AdapterConfig(context="per-frame"))


@pytest.mark.parametrize(("shape", "message"), [
    ((4, 5, 16, 16), r"\(T, 5, 32, 32\)"),
    ((4, 3, 32, 32), r"\(T, 5, 32, 32\)"),
    ((0, 5, 32, 32), "T >= 1"),
], ids=["grid", "channels", "empty"])
def test_precondition_rejects_bad_frames(shape, message):
    with pytest.raises(BevappsError, match=message):
        tiny_model().precondition(torch.rand(shape))


def test_rollout_needs_precondition_and_nan_is_an_error():
    m = tiny_model()
    with pytest.raises(BevappsError, match="precondition"):
        m.rollout(3)
    bad = frames(1, 2)
    bad[0, 1, 0, 3, 3] = float("nan")
    with pytest.raises(BevappsError, match="non-finite"):
        m.precondition(bad)


# -- positions -----------------------------------------------------------------------------------------------


def test_heatmap_positions_hand_worked():
    grid = BevGrid(32)  # 1.25 m cells
    h = torch.zeros(3, 32, 32)
    h[0, 8, 16] = 1.0  # cell centre x = 16.5 * 1.25 - 20 = 0.625, z = 40 - 8.5 * 1.25 = 29.375
    h[1, 8, 16] = h[1, 8, 18] = 0.5  # two cells 2.5 m apart: expectation in between
    h[2, 8, 16], h[2, 30, 2] = 0.6, 0.4  # a far second mode
    am = heatmap_positions(h, grid, "argmax").numpy()
    np.testing.assert_allclose(am[0], [0.625, 29.375])
    sa = heatmap_positions(h, grid, "soft-argmax").numpy()
    np.testing.assert_allclose(sa[1], [1.875, 29.375], atol=1e-5)
    far = grid.cells_to_metres(np.array([30, 2]))
    np.testing.assert_allclose(sa[2], 0.6 * np.array([0.625, 29.375]) + 0.4 * far, atol=1e-4)
    loc = heatmap_positions(h, grid, "local-soft-argmax", radius_cells=3).numpy()
    np.testing.assert_allclose(loc[2], [0.625, 29.375], atol=1e-5)  # the far mode is ignored
    np.testing.assert_allclose(loc[1], [1.875, 29.375], atol=1e-5)
    with pytest.raises(BevappsError, match="valid: argmax"):
        heatmap_positions(h, grid, "median")


# -- checkpoints ---------------------------------------------------------------------------------------------


def test_checkpoint_round_trip(tmp_path):
    m = tiny_model(seed=3)
    path = m.save(tmp_path / "f.pt", extra={"note": "hello"})
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temporary
    loaded = ConvLSTMENet.load(path)
    assert loaded.config == m.config
    x = frames(1, 3)
    with torch.no_grad():
        torch.testing.assert_close(loaded.forecast(x, 4).heatmaps, m.forecast(x, 4).heatmaps)
    assert torch.load(path, weights_only=True)["note"] == "hello"


def test_checkpoint_errors_name_what_differs(tmp_path):
    m = tiny_model()
    payload = m.checkpoint()
    # another architecture (wider): the mis-shaped keys are listed
    wider = ConvLSTMENet(ForecastModelConfig(**{**TINY, "widths": (6, 8, 16)})).checkpoint()
    wider["config"] = payload["config"]
    with pytest.raises(InputFormatError, match=r"mis-shaped.*encoder.down2.expand.0.weight: file \(16, 2, 1, 1\), "
                                               r"expected \(12, 2, 1, 1\)"):
        ConvLSTMENet.from_checkpoint(wider, "x.pt")
    # missing keys
    short = dict(payload, state_dict={k: v for k, v in payload["state_dict"].items() if not k.startswith("decoder.head")})
    with pytest.raises(InputFormatError, match="2 missing key.*decoder.head.weight, decoder.head.bias"):
        ConvLSTMENet.from_checkpoint(short, "x.pt")
    # extra keys of another architecture
    extra = dict(payload, state_dict={**payload["state_dict"], "refiner.weight": torch.zeros(1)})
    with pytest.raises(InputFormatError, match="refiner.weight"):
        ConvLSTMENet.from_checkpoint(extra, "x.pt")
    # another grid size than the data's
    with pytest.raises(InputFormatError, match="runs on BevGrid\\(size=32"):
        ConvLSTMENet.from_checkpoint(payload, "x.pt", grid=BevGrid(128))
    # not ours at all
    with pytest.raises(InputFormatError, match="format tag 'bevapps-monolayout"):
        ConvLSTMENet.from_checkpoint({"format": "bevapps-monolayout", "state_dict": {}}, "x.pt")
    # corrupted file
    bad = tmp_path / "bad.pt"
    bad.write_bytes(m.save(tmp_path / "ok.pt").read_bytes()[:200])
    with pytest.raises(InputFormatError, match="bad.pt"):
        ConvLSTMENet.load(bad)


def test_rollout_state_is_reusable():
    m = tiny_model()
    with torch.no_grad():
        state = m.precondition(frames(2, 3))
        assert isinstance(state, RolloutState) and state.batched
        a = m.rollout(4, state=state).heatmaps
        b = m.rollout(4, state=state).heatmaps
    torch.testing.assert_close(a, b)


# -- the constant-velocity frame --------------------------------------------------------------------------


def line_frames(n: int = 32, t: int = 4, start=(-3.0, 10.0), step=(0.5, 1.5), sigma_m: float = 1.5):
    """Observed frames of a target on a straight line (Gaussian target channel, empty context)
    and its positions over the next 30 frames."""
    from forecast.inputs.adapter import gaussian_heatmaps

    grid = BevGrid(n)
    xz = np.asarray(start) + np.arange(t + 30)[:, None] * np.asarray(step)
    x = torch.zeros(t, 5, n, n)
    x[:, 0] = torch.from_numpy(gaussian_heatmaps(xz[:t], grid, sigma_m))
    return x, xz[t:]


def test_shift_maps_hand_worked():
    from forecast.network.moving_frame import shift_maps

    grid = BevGrid(32)  # 1.25 m cells
    m = torch.zeros(1, 1, 32, 32)
    m[0, 0, 10, 20] = 1.0
    # offset (+1.25 m lateral, +2.5 m forward): the frame's cell q holds the map at q + offset,
    # so the one-hot cell appears one column to the left and two rows lower (nearer)
    out = shift_maps(m, torch.tensor([[1.25, 2.5]]), grid.range_m)
    assert out[0, 0, 12, 19] == pytest.approx(1.0) and float(out.sum()) == pytest.approx(1.0)
    # half a cell: bilinear, split between two cells
    half = shift_maps(m, torch.tensor([[0.625, 0.0]]), grid.range_m)
    assert half[0, 0, 10, 19] == pytest.approx(0.5) and half[0, 0, 10, 20] == pytest.approx(0.5)
    # off the grid: zeros
    assert float(shift_maps(m, torch.tensor([[50.0, 0.0]]), grid.range_m).abs().sum()) == 0.0


def test_untrained_cv_model_is_constant_velocity_even_off_the_grid():
    """Zero-initialised output + the prior: the untrained model forecasts exactly the
    constant-velocity extrapolation (velocity over the last frame_velocity_frames frames),
    and keeps doing so after the target leaves the input grid (z > 40 m here)."""
    m = tiny_model(live_head=False, frame="cv", frame_velocity_frames=2, position="local-soft-argmax")
    x, future = line_frames()
    with torch.no_grad():
        out = m.forecast(x, 30)
    assert not BevGrid(32).contains(future[-1])  # z = 10 + 33 · 1.5 = 59.5 m: off the 40 m grid
    # the Gaussians' centroid is slightly biased by the grid's truncation; within 2 cm
    np.testing.assert_allclose(out.trajectory_xz_m.numpy(), future, atol=0.02)
    # the heatmaps are on the moving frames; on the input grid they peak at the trajectory
    on_grid = out.grid_heatmaps()
    inside = BevGrid(32).contains(future)
    peaks = heatmap_positions(on_grid[torch.from_numpy(inside)], BevGrid(32), "argmax").numpy()
    assert np.abs(peaks - future[inside]).max() <= 1.25  # within a cell
    assert float(on_grid[torch.from_numpy(~inside)].sum(dim=(-1, -2)).max()) < 0.5  # mostly off the grid


def test_cv_step_needs_its_frame_offset():
    m = tiny_model(frame="cv")
    with pytest.raises(BevappsError, match="offset"):
        step(m, frames(1, 1)[:, 0])


def test_cv_frame_motion_uses_the_last_frames():
    m = tiny_model(frame="cv", frame_velocity_frames=2)
    x, _ = line_frames(step=(0.5, 1.5))
    anchor, velocity = frame_motion(m, x[None])
    np.testing.assert_allclose(anchor.numpy()[0], [-3.0 + 3 * 0.5, 10.0 + 3 * 1.5], atol=0.02)
    np.testing.assert_allclose(velocity.numpy()[0], [0.5, 1.5], atol=0.02)


def test_cv_frame_from_given_centres():
    """The tracker's centres, when given, define the frame (not the heatmaps' centroids)."""
    m = tiny_model(live_head=False, frame="cv", frame_velocity_frames=1)
    x, future = line_frames(start=(-3.0, 10.0), step=(0.5, 1.5))
    # claimed centres of a target standing still at (2, 20): the forecast stays there
    still = torch.tensor([[2.0, 20.0]]).repeat(4, 1)
    with torch.no_grad():
        out = m.forecast(x, 5, history_xz_m=still)
        moving = m.forecast(x, 5, history_xz_m=torch.tensor([[-3.0 + 0.5 * k, 10.0 + 1.5 * k] for k in range(4)]))
    np.testing.assert_allclose(out.trajectory_xz_m.numpy(), np.tile([2.0, 20.0], (5, 1)), atol=1e-4)
    np.testing.assert_allclose(moving.trajectory_xz_m.numpy(), future[:5], atol=1e-4)
    with pytest.raises(BevappsError, match="history_xz_m"):
        m.precondition(x, torch.zeros(3, 2))


# -- the CTRV frame, the pooled head, the fused inference copy ----------------------------------------


def circle_history(t: int = 10, r: float = 20.0, step: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """A target on a circle (8 m/s, 20 m radius at 10 Hz): t observed centres and 30 future ones."""
    ang = np.arange(-(t - 1), 31) * step / r
    pts = np.stack([r * np.cos(ang) - r + 3.0, r * np.sin(ang) + 10.0], -1)
    return pts[:t], pts[t:]


@pytest.mark.parametrize("velocity", ["least-squares", "ctrv"])
def test_untrained_model_equals_its_prior_baseline(velocity):
    from forecast.baselines import constant_turn_rate, least_squares_velocity

    base = {"least-squares": least_squares_velocity, "ctrv": constant_turn_rate}[velocity]
    m = tiny_model(live_head=False, frame="cv", frame_velocity=velocity, input_pool=2, head="pooled")
    past, future = circle_history()
    x = torch.zeros(1, 10, 5, 32, 32)
    with torch.no_grad():
        out = m.forecast(x, 30, history_xz_m=torch.tensor(past[None], dtype=torch.float32))
    np.testing.assert_allclose(out.trajectory_xz_m.numpy()[0], base(past, 30), atol=1e-3)
    if velocity == "ctrv":  # and CTRV continues the circle
        np.testing.assert_allclose(out.trajectory_xz_m.numpy()[0], future, atol=1e-3)


def test_pooled_head_maps_live_on_the_pooled_grid_and_grid_heatmaps_on_the_input_grid():
    m = tiny_model(frame="cv", input_pool=2, head="pooled")
    assert m.head_grid == BevGrid(16)
    with torch.no_grad():
        out = m.forecast(frames(2, 4), 5)
    assert out.heatmaps.shape == (2, 5, 16, 16)
    full = out.grid_heatmaps()
    assert full.shape == (2, 5, 32, 32)
    # the part of each map that stays on the input grid keeps its probability mass
    assert float(full.sum(dim=(-1, -2)).max()) <= 1.0 + 1e-4
    with pytest.raises(BevappsError, match="needs model.frame = 'cv'"):
        ForecastModelConfig(**{**TINY, "frame": "grid", "head": "pooled"})


def test_fused_copy_forecasts_the_same_and_cannot_be_saved(tmp_path):
    m = tiny_model(frame="cv", input_pool=2, head="pooled", frame_velocity="ctrv")
    for mod in m.modules():  # non-trivial batch-norm statistics, so the folding is exercised
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
    past, _ = circle_history(4)
    hist = torch.tensor(past[None], dtype=torch.float32).repeat(2, 1, 1)
    f = m.fused()
    assert sum(isinstance(x, torch.nn.BatchNorm2d) for x in f.modules()) < sum(
        isinstance(x, torch.nn.BatchNorm2d) for x in m.modules())
    with torch.no_grad():
        a, b = m.forecast(frames(2, 4), 8, history_xz_m=hist), f.forecast(frames(2, 4), 8, history_xz_m=hist)
    np.testing.assert_allclose(a.trajectory_xz_m.numpy(), b.trajectory_xz_m.numpy(), atol=1e-4)
    with pytest.raises(BevappsError, match="cannot be saved"):
        f.save(tmp_path / "fused.pt")


@pytest.mark.parametrize("head", ["pooled", "grid"])
def test_fused_copy_skips_a_decoder_whose_output_layer_is_zero(head):
    m = tiny_model(frame="cv", input_pool=2, head=head, frame_velocity="ctrv")
    past, _ = circle_history(4)
    hist = torch.tensor(past[None], dtype=torch.float32).repeat(2, 1, 1)
    assert type(m.fused().decoder).__name__ == "ENetDecoder"  # scores that are not zero: kept
    with torch.no_grad():
        m.decoder.head.weight.zero_()
        m.decoder.head.bias.zero_()
        f = m.fused()
        a, b = m.forecast(frames(2, 4), 8, history_xz_m=hist), f.forecast(frames(2, 4), 8, history_xz_m=hist)
    assert type(f.decoder).__name__ == "ZeroScoresDecoder"
    assert type(m.decoder).__name__ == "ENetDecoder"  # the original is left as it was
    np.testing.assert_allclose(a.trajectory_xz_m.numpy(), b.trajectory_xz_m.numpy(), atol=1e-5)
    np.testing.assert_allclose(a.heatmaps.numpy(), b.heatmaps.numpy(), atol=1e-6)


def test_non_finite_scores_during_the_rollout_are_an_error():
    m = tiny_model(frame="cv", input_pool=2, head="pooled")
    with torch.no_grad():
        m.decoder.head.bias.fill_(float("nan"))
        with pytest.raises(BevappsError, match="non-finite"):
            m.forecast(frames(1, 3), 4)
