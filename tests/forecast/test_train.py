"""Training pieces, a tiny overfit run, resuming, and the train/eval commands (32² grids)."""

from __future__ import annotations

import dataclasses

import json

import numpy as np
import pytest
import torch

from forecast.inputs.dataset import ForecastSample, collate_samples
from forecast.inputs.adapter import AdapterConfig, gaussian_heatmaps
from forecast.network.config import ForecastModelConfig
from forecast.network.model import ConvLSTMENet
from forecast.train.heatmap import (
    ForecastTrainConfig,
    ForecastTrainer,
    evaluate_methods,
    heatmap_kl_loss,
    last_path,
    mirror_batch,
    predict_windows,
    soft_position_loss,
    teacher_forcing_probability,
)
from bevcore.errors import BevappsError
from layout.grid import BevGrid


GRID = BevGrid(32)  # 1.25 m cells
MODEL = ForecastModelConfig(grid_size=32, widths=(6, 8, 12), input_pool=1, position="local-soft-argmax")
ADAPTER = AdapterConfig(sigma_m=1.5, ego_compensation=False)


def straight_sample(history: int = 10, future: int = 10, start=(-4.0, 12.0), step=(0.3, 0.5),
                    accel=(0.0, 0.0)) -> ForecastSample:
    """A car driving a straight line (or, with ``accel`` metres per frame², a parabola);
    channels: its Gaussian heatmap, empty context."""
    k = np.arange(history + future)[:, None]
    xz = np.asarray(start) + k * np.asarray(step) + 0.5 * k**2 * np.asarray(accel)
    heat = gaussian_heatmaps(xz, GRID, ADAPTER.sigma_m)
    inputs = np.zeros((history, 5, 32, 32), np.float32)
    inputs[:, 0] = heat[:history]
    return ForecastSample(
        sequence="synthetic", track_id=1, frames=np.arange(history + future), inputs=inputs,
        future_heatmaps=heat[history:], history_xz_m=xz[:history], future_xz_m=xz[history:],
        future_in_grid=GRID.contains(xz[history:]), predicted=np.zeros(history + future, bool),
        blob_missing=np.zeros(history + future, bool), grid=GRID, ego_compensated=False)


def train_config(**kw) -> ForecastTrainConfig:
    base = {"train_sequences": ("synthetic",), "val_sequences": ("held-out",), "epochs": 1, "batch_size": 2,
            "lr": 3e-3, "teacher_forcing_decay_epochs": 0.0, "mirror_probability": 0.0, "time_limit_min": 0.0,
            "progress": False, "val_batch_size": 4, "threads": 1}
    return ForecastTrainConfig(**{**base, **kw})


# -- pieces ------------------------------------------------------------------------------------------------


def test_teacher_forcing_schedule():
    c = train_config(teacher_forcing_start=1.0, teacher_forcing_end=0.2, teacher_forcing_decay_epochs=2.0)
    assert [teacher_forcing_probability(c, e) for e in (0.0, 1.0, 2.0, 5.0)] == pytest.approx([1.0, 0.6, 0.2, 0.2])
    assert teacher_forcing_probability(train_config(teacher_forcing_decay_epochs=0.0), 0.0) == 0.0


def test_kl_loss_is_zero_for_the_target_itself_and_masks():
    q = torch.rand(2, 3, 8, 8) + 0.01
    logits = torch.log(q / q.sum((-1, -2), keepdim=True))
    valid = torch.ones(2, 3, dtype=torch.bool)
    assert float(heatmap_kl_loss(logits, q, valid)) == pytest.approx(0.0, abs=1e-5)
    assert float(heatmap_kl_loss(torch.zeros_like(q), q, valid)) > 0
    # invalid maps and maps without mass are skipped; nothing valid gives 0
    bad = torch.zeros_like(q)
    bad[0, 0] = q[0, 0]
    only = torch.zeros_like(valid)
    only[0, 0] = True
    assert float(heatmap_kl_loss(logits, bad, valid)) == pytest.approx(0.0, abs=1e-5)
    assert float(heatmap_kl_loss(torch.zeros_like(q), q, only)) == pytest.approx(
        float(heatmap_kl_loss(torch.zeros_like(q[:1, :1]), q[:1, :1], only[:1, :1])))
    assert float(heatmap_kl_loss(logits, q, torch.zeros_like(valid))) == 0.0


def test_soft_position_loss_is_the_distance_of_the_expectation():
    m = ConvLSTMENet(MODEL)
    logits = torch.full((1, 2, 32, 32), -1e4)
    logits[0, 0, 8, 16] = 0.0  # all mass on cell (8, 16): x = 0.625, z = 29.375 (1.25 m cells)
    logits[0, 1, 8, 16] = logits[0, 1, 8, 18] = 0.0  # half on (8, 18): expectation x = 1.875
    offsets = torch.tensor([[[10.0, 0.0], [0.0, 0.0]]])  # map 0's frame is 10 m to the right
    true = torch.tensor([[[10.625, 32.375], [1.875, 29.375]]])  # 3 m off, then exact
    both = torch.tensor([[True, True]])
    assert float(soft_position_loss(m, logits, offsets, true, both)) == pytest.approx(1.5, abs=1e-4)
    first = torch.tensor([[True, False]])
    assert float(soft_position_loss(m, logits, offsets, true, first)) == pytest.approx(3.0, abs=1e-4)
    assert float(soft_position_loss(m, logits, offsets, true, ~both)) == 0.0


def test_mirror_flips_maps_and_negates_x_only_where_asked():
    batch = collate_samples([straight_sample(), straight_sample(start=(3.0, 20.0))])
    flip = torch.tensor([True, False])
    m = mirror_batch(batch, flip)
    torch.testing.assert_close(m["inputs"][0], batch["inputs"][0].flip(-1))
    torch.testing.assert_close(m["inputs"][1], batch["inputs"][1])
    np.testing.assert_allclose(m["future_xz_m"][0, :, 0], -batch["future_xz_m"][0, :, 0])
    np.testing.assert_allclose(m["future_xz_m"][0, :, 1], batch["future_xz_m"][0, :, 1])
    # physically consistent: the mirrored heatmap is the heatmap of the mirrored centres
    want = gaussian_heatmaps(m["future_xz_m"][0].numpy(), GRID, ADAPTER.sigma_m)
    np.testing.assert_allclose(m["future_heatmaps"][0].numpy(), want, atol=1e-6)
    assert batch["future_xz_m"][0, 0, 0] < 0  # the input batch is untouched
    twice = mirror_batch(m, flip)
    torch.testing.assert_close(twice["inputs"], batch["inputs"])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"val_sequences": ("synthetic",)}, "share synthetic"),
    ({"batch_size": 0}, "batch_size"),
    ({"mirror_probability": 1.5}, "mirror_probability"),
    ({"train_sequences": ()}, "at least one"),
], ids=["overlap", "batch", "mirror", "no-train"])
def test_train_config_errors(kwargs, message):
    with pytest.raises(BevappsError, match=message):
        train_config(**kwargs)


# -- learning ---------------------------------------------------------------------------------------------


def test_tiny_overfit_on_one_straight_line():
    """On the fixed grid the network has to learn the motion itself.

    The argmax positions move in whole 1.25 m cells and the path to them differs between CPU
    kernels (AVX-512, AVX2, default: measured 12 steps give 0.68-2.2 m), so the run trains in
    blocks of 6 steps until it is below one cell, for at most 60 steps (every kernel set got
    there by step 18-42); an untrained or non-learning model stays near 10 m."""
    sample = straight_sample(history=5, future=5)
    model = dataclasses.replace(MODEL, frame="grid")
    config = train_config(lr=1e-2, position_loss_weight=0.0)  # the heatmap KL alone
    trainer = ForecastTrainer(model, config, ADAPTER, [sample], [sample], "unused.pt", log=lambda _: None)
    batch = collate_samples([sample, sample])
    before = predict_windows(trainer.model, [sample], ADAPTER)
    err_before = np.linalg.norm(before.model_xz_m - before.true_xz_m, axis=-1).mean()
    errors = []
    for _ in range(10):
        for _ in range(6):
            trainer.train_step(batch, p_teacher=0.0)  # fully autoregressive: roll-out error is what is learned
        after = predict_windows(trainer.model, [sample], ADAPTER)
        errors.append(float(np.linalg.norm(after.model_xz_m - after.true_xz_m, axis=-1).mean()))
        if errors[-1] < 1.0:
            break
    err_after = errors[-1]
    assert err_before > 3.0, err_before  # the untrained model is far off: the test can fail
    assert err_after < 1.0, (err_before, errors)  # < one 1.25 m cell on average over the roll-out
    assert err_after < 0.25 * err_before
    assert after.loss < before.loss
    # the baselines ran on the same windows: constant velocity is exact on a straight line
    np.testing.assert_allclose(after.cv_xz_m, after.true_xz_m, atol=1e-9)
    rows = evaluate_methods(after)
    assert list(rows) == ["convlstm-enet", "convlstm-enet best-of-6", "cv-least-squares", "constant-velocity",
                          "kalman-cv", "ctrv"]
    assert [r.horizon_s for r in rows["convlstm-enet"]] == [0.5]  # 5 future frames: no 1 s horizon, the whole 0.5 s


def test_cv_frame_starts_at_constant_velocity_and_learns_a_turn():
    """On the constant-velocity frame the untrained model is constant velocity (exact on a
    straight line); on a curving window it learns the deviation in a few seconds."""
    model = dataclasses.replace(MODEL, frame="cv", frame_velocity_frames=1)
    line = straight_sample(history=5, future=5)
    untrained = predict_windows(ConvLSTMENet(model), [line], ADAPTER)
    np.testing.assert_allclose(untrained.model_xz_m, untrained.cv_xz_m, atol=0.02)
    curve = straight_sample(history=5, future=5, accel=(0.12, 0.0))
    torch.manual_seed(0)
    trainer = ForecastTrainer(model, train_config(lr=1e-2), ADAPTER, [curve], [curve], "unused.pt",
                              log=lambda _: None)
    batch = collate_samples([curve, curve])
    before = predict_windows(trainer.model, [curve], ADAPTER)
    for _ in range(15):
        trainer.train_step(batch, p_teacher=0.0)
    after = predict_windows(trainer.model, [curve], ADAPTER)
    err = {name: np.linalg.norm(p.model_xz_m - p.true_xz_m, axis=-1).mean() for name, p in
           (("before", before), ("after", after))}
    cv_err = np.linalg.norm(after.cv_xz_m - after.true_xz_m, axis=-1).mean()
    assert err["before"] == pytest.approx(cv_err, abs=0.05)  # it starts as constant velocity ...
    assert err["after"] < 0.7 * cv_err, (err, cv_err)  # ... and learns the turn (0.84 → 0.48 m)


def test_resume_continues_exactly(tmp_path):
    samples = [straight_sample(future=4), straight_sample(future=4, start=(2.0, 20.0), step=(-0.2, 0.4))]
    cfg = train_config(epochs=2, mirror_probability=0.5, teacher_forcing_start=1.0, teacher_forcing_decay_epochs=1.0)
    quiet = {"log": lambda _: None}
    straight = ForecastTrainer(MODEL, cfg, ADAPTER, samples, samples[:1], tmp_path / "a.pt", **quiet)
    history = straight.fit()
    assert len(history) == 2 and (tmp_path / "a.pt").is_file() and last_path(tmp_path / "a.pt").is_file()

    first = ForecastTrainer(MODEL, train_config(**{**cfg.to_dict(), "epochs": 1}), ADAPTER, samples, samples[:1],
                            tmp_path / "b.pt", **quiet)
    first.fit()
    resumed = ForecastTrainer(MODEL, cfg, ADAPTER, samples, samples[:1], tmp_path / "b.pt",
                              resume=last_path(tmp_path / "b.pt"), **quiet)
    assert resumed.start_epoch == 1
    resumed.fit()
    for (k, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)
    assert [r.epoch for r in resumed.history] == [1, 2]
    best = ConvLSTMENet.load(tmp_path / "b.pt")  # the best checkpoint is a plain model checkpoint
    assert best.config == MODEL
    with pytest.raises(BevappsError, match="not a resumable"):
        ForecastTrainer(MODEL, cfg, ADAPTER, samples, samples, tmp_path / "c.pt", resume=tmp_path / "b.pt", **quiet)
    other = ForecastModelConfig(**{**MODEL.to_dict(), "widths": (6, 8, 16)})
    with pytest.raises(BevappsError, match="differs from the config's in widths"):
        ForecastTrainer(other, cfg, ADAPTER, samples, samples, tmp_path / "c.pt",
                        resume=last_path(tmp_path / "b.pt"), **quiet)


def test_window_grid_must_match_the_model():
    m = ConvLSTMENet(ForecastModelConfig(grid_size=64, widths=(6, 8, 12), input_pool=1))
    with pytest.raises(BevappsError, match="32² grid, the model on 64²"):
        predict_windows(m, [straight_sample()], ADAPTER)


# -- the commands --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_train_and_eval_forecast_commands(tmp_path, sample_root, capsys):
    from bevapps.cli import main

    config = tmp_path / "f.toml"
    config.write_text(
        "[adapter]\nego_compensation = false\nsigma_m = 1.5\n"
        "[windows]\nfuture_frames = 10\nstride_frames = 20\n"
        "[model]\ngrid_size = 32\nwidths = [6, 8, 12]\ninput_pool = 1\n"
        "[train]\nepochs = 1\nbatch_size = 2\nmax_train_windows = 2\ntime_limit_min = 0.0\nval_batch_size = 8\n"
        "threads = 1\n")
    out = tmp_path / "w" / "m.pt"
    rc = main(["train-forecast", "--kitti-root", str(sample_root), "--seq", "0000", "--val-seq", "0006",
               "--config", str(config), "--out", str(out), "--no-progress"])
    assert rc == 0 and out.is_file()
    assert "epoch 1: train loss" in out.with_suffix(".log").read_text()
    assert "[train]" in out.with_suffix(".toml").read_text()
    rc = main(["eval-forecast", "--kitti-root", str(sample_root), "--checkpoint", str(out), "--json",
               str(tmp_path / "m.json"), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "sequences 0006" in text and "constant-velocity" in text and "kalman-cv" in text
    data = json.loads((tmp_path / "m.json").read_text())
    assert [r["horizon_s"] for r in data["all"]["methods"]["convlstm-enet"]] == [1.0]
    # unknown config keys are errors naming them
    config.write_text("[train]\nepochz = 1\n")
    assert main(["train-forecast", "--kitti-root", str(sample_root), "--config", str(config),
                 "--out", str(out)]) == 2
    assert "train.epochz" in capsys.readouterr().err
