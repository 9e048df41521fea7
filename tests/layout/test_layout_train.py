"""MonoLayout training: config, on-disk dataset, augmentation, losses, a seeded run, resuming."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from bevcore.errors import BevappsError, InputFormatError
from layout.model_config import MonoLayoutConfig
from layout.network.blocks import PatchDiscriminator
from layout.network.monolayout import MonoLayout
from layout.train import (
    DataSection,
    LayoutDataset,
    LayoutTrainConfig,
    LayoutTrainer,
    TrainSection,
    dataset_split_ids,
    discriminator_loss,
    generator_adversarial_loss,
    layout_loss,
    load_train_config,
    read_layout_file,
    soft_jaccard_loss,
)

REPO = Path(__file__).resolve().parents[2]
MODEL_128 = MonoLayoutConfig(kinds=("road", "vehicle"), input_height_px=128, input_width_px=128)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory, write_layout_dataset) -> Path:
    return write_layout_dataset(tmp_path_factory.mktemp("synthetic"), 12, image_size_px=128, seed=0, n_val=4)


def small_config(root: Path, out: Path, **train) -> LayoutTrainConfig:
    values = dict(epochs=2, batch_size=4, lr=1e-3, out_dir=str(out), progress=False, seed=0)
    values.update(train)
    return load_train_config(None, {"model": {"kinds": ["road"], "input_height_px": 128, "input_width_px": 128},
                                    "data": {"root": str(root)}, "train": values})


# -- configuration -------------------------------------------------------------------------------------


def test_shipped_config_holds_the_defaults():
    assert load_train_config(REPO / "configs" / "layout.toml") == LayoutTrainConfig()
    t = TrainSection()
    assert (t.lr, t.batch_size, t.road_weight, t.vehicle_weight, t.adversarial_weight) == (1e-5, 16, 5.0, 15.0, 0.01)


#: The packaged model's recipe: stage 1, then the later stages under configs/recipes/.
_STAGE_CONFIGS = [REPO / "configs" / "layout_synth.toml",
                  *(REPO / "configs" / "recipes").glob("layout_synth_stage*.toml")]


@pytest.mark.parametrize("path", sorted(_STAGE_CONFIGS), ids=lambda p: p.name)
def test_packaged_model_stage_configs_load(path):
    cfg = load_train_config(path)  # the recipe of layout/weights/MODEL_CARD.md
    assert cfg.model.kinds == ("road", "vehicle") and cfg.train.out_dir.startswith("out/layout_s")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[train]\nepoch = 3\n", "unknown key(s) ['epoch'] in [train]"),
        ("[optim]\nlr = 1\n", "unknown section(s) ['optim']"),
        ("[train]\nbatch_size = 'big'\n", "[train] batch_size must be an integer, got 'big'"),
        ("[train]\nbatch_size = 1\n", "train.batch_size must be >= 2"),
        ("[model]\ninput_height_px = 200\n", "multiple of 128"),
        ("[model]\nkinds = ['lanes']\n", "unknown layout kind"),
        ("[train\n", "invalid TOML"),
    ],
    ids=["unknown-key", "unknown-section", "wrong-type", "bad-value", "bad-size", "bad-kind", "syntax"],
)
def test_bad_config_files_name_the_file(tmp_path, text, message):
    path = tmp_path / "layout.toml"
    path.write_text(text)
    with pytest.raises(InputFormatError) as err:
        load_train_config(path)
    assert message in str(err.value) and err.value.path == str(path)


def test_overrides_and_kinds_strings():
    cfg = load_train_config(None, {"model": {"kinds": "road+vehicle"}, "train": {"epochs": 3, "lr": None}})
    assert cfg.model.kinds == ("road", "vehicle") and cfg.train.epochs == 3 and cfg.train.lr == 1e-5


# -- layouts and the dataset ------------------------------------------------------------------------------


def test_read_layout_file_png_and_npz(tmp_path):
    a = np.zeros((8, 8), np.uint8)
    a[:2, :4] = 255  # two far rows, left half
    a[7, 7] = 127  # below the threshold
    Image.fromarray(a).save(tmp_path / "l.png")
    occ = read_layout_file(tmp_path / "l.png")
    assert occ.dtype == bool and occ[:2, :4].all() and occ.sum() == 8
    small = read_layout_file(tmp_path / "l.png", size=4)  # PIL nearest samples the cell centres
    np.testing.assert_array_equal(small, occ[1::2, 1::2])
    assert small.sum() == 2
    np.savez(tmp_path / "v.npz", vehicle=occ[None].astype(np.float32) * 0.9, road=np.zeros((8, 8)))
    np.testing.assert_array_equal(read_layout_file(tmp_path / "v.npz", key="vehicle"), occ)
    with pytest.raises(InputFormatError, match="no layout array"):
        read_layout_file(tmp_path / "v.npz", key="visible")
    Image.fromarray(np.zeros((4, 6), np.uint8)).save(tmp_path / "r.png")
    with pytest.raises(InputFormatError, match="must be square"):
        read_layout_file(tmp_path / "r.png")
    (tmp_path / "bad.png").write_bytes(b"nope")
    with pytest.raises(InputFormatError, match="cannot read layout"):
        read_layout_file(tmp_path / "bad.png")


def test_splits(synthetic, tmp_path):
    data = DataSection(root=str(synthetic))
    assert dataset_split_ids(data, "train") == [f"{i:06d}" for i in range(8)]
    assert dataset_split_ids(data, "val") == [f"{i:06d}" for i in range(8, 12)]
    assert len(dataset_split_ids(data, "all")) == 12
    unlisted = dataclasses.replace(data, train_list="none.txt", val_list="none.txt", val_fraction=0.25)
    assert dataset_split_ids(unlisted, "val") == [f"{i:06d}" for i in range(9, 12)]
    with pytest.raises(InputFormatError, match="image folder not found"):
        dataset_split_ids(DataSection(root=str(tmp_path)), "train")


def test_image_cache_returns_the_decoded_images(synthetic):
    ids = ["000000", "000001", "000002"]
    plain = LayoutDataset(DataSection(root=str(synthetic)), ids, MODEL_128)
    cached = LayoutDataset(DataSection(root=str(synthetic)), ids, MODEL_128, cache_images=True)
    assert cached.cached_images == 0
    for _ in range(2):  # decoded and stored, then read back from the cache block
        for i in (2, 0):
            assert torch.equal(cached[i]["image"], plain[i]["image"])
    assert cached.cached_images == 2 and plain.cached_images == 0


def test_items_and_missing_layouts(synthetic, tmp_path):
    ds = LayoutDataset(DataSection(root=str(synthetic)), ["000000", "000001"], MODEL_128)
    item = ds[1]
    assert item["id"] == "000001"
    assert item["image"].shape == (3, 128, 128) and item["image"].dtype == torch.float32
    assert item["road"].shape == item["vehicle"].shape == (32, 32) and item["road"].dtype == torch.int64
    assert 0 < int(item["road"].sum()) < 32 * 32 and 0 < int(item["vehicle"].sum()) < 32 * 32
    with pytest.raises(InputFormatError, match="no vehicle layout for image '000003'") as err:
        LayoutDataset(DataSection(root=str(synthetic), vehicle_dir="road_only"), ["000003"], MODEL_128)
    assert err.value.path.endswith("000003.png")


def test_flip_moves_image_and_layouts_together(synthetic):
    data = DataSection(root=str(synthetic))
    plain = LayoutDataset(data, ["000002"], MODEL_128)[0]
    flip = TrainSection(flip_probability=1.0, jitter_probability=0.0)
    flipped = LayoutDataset(data, ["000002"], MODEL_128, augment=flip)[0]
    torch.testing.assert_close(flipped["image"], plain["image"].flip(-1), rtol=0, atol=0)
    for k in ("road", "vehicle"):
        assert torch.equal(flipped[k], plain[k].flip(-1))
        assert not torch.equal(flipped[k], plain[k])  # the synthetic layouts are not symmetric


def test_jitter_changes_only_the_image_and_is_seeded(synthetic):
    data = DataSection(root=str(synthetic))
    plain = LayoutDataset(data, ["000004"], MODEL_128)[0]
    jitter = TrainSection(flip_probability=0.0, jitter_probability=1.0)
    ds = LayoutDataset(data, ["000004"], MODEL_128, augment=jitter, seed=3)
    a, b = ds[0], ds[0]
    ds.set_epoch(1)
    c = ds[0]
    assert torch.equal(a["image"], b["image"]) and not torch.equal(a["image"], plain["image"])
    assert not torch.equal(a["image"], c["image"])
    assert torch.equal(a["road"], plain["road"]) and torch.equal(a["vehicle"], plain["vehicle"])
    assert 0.0 <= float(a["image"].min()) and float(a["image"].max()) <= 1.0


# -- losses --------------------------------------------------------------------------------------------------


def test_layout_loss_is_weighted_cross_entropy():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 2, 4, 4, generator=g)
    target = (torch.rand(2, 4, 4, generator=g) > 0.7).long()
    weight = torch.where(target == 1, 15.0, 1.0)
    nll = -torch.log_softmax(logits, 1).gather(1, target[:, None])[:, 0]
    expected = (weight * nll).sum() / weight.sum()
    torch.testing.assert_close(layout_loss(logits, target, 15.0), expected)


def test_soft_jaccard_loss_is_one_minus_soft_iou_per_frame():
    # frame 0: truth = 2 cells, the prediction puts p = 0.5 on them and on 2 other cells:
    #   inter 1, union 0.5*4 + 2 - 1 = 3, loss 1 - (1 + 1) / (3 + 1) = 0.5
    # frame 1: empty truth, p = 0 everywhere: loss 1 - (0 + 1) / (0 + 1) = 0
    target = torch.zeros(2, 4, 4, dtype=torch.long)
    target[0, 0, :2] = 1
    p = torch.zeros(2, 4, 4)
    p[0, 0, :4] = 0.5
    p = p.clamp(1e-9, 1 - 1e-9)
    logits = torch.stack([torch.zeros_like(p), torch.log(p / (1 - p))], dim=1)
    torch.testing.assert_close(soft_jaccard_loss(logits, target), torch.tensor(0.25), atol=1e-6, rtol=0)
    # a perfect, confident prediction scores near zero, its inverse near one
    perfect = torch.stack([-20 * (2 * target - 1).float(), 20 * (2 * target - 1).float()], dim=1)
    assert soft_jaccard_loss(perfect, target) < 1e-6
    assert soft_jaccard_loss(-perfect, target[:1]) > 0.6  # 1 - 1 / (14 + 2 + 1)


def test_adversarial_losses_use_logits_and_detach_the_fake():
    torch.manual_seed(0)
    disc = PatchDiscriminator()
    fake = torch.softmax(torch.randn(2, 2, 32, 32), 1).requires_grad_(True)
    real = F.one_hot((torch.rand(2, 32, 32) > 0.5).long(), 2).permute(0, 3, 1, 2).float()
    d_loss = discriminator_loss(disc, fake, real)
    d_loss.backward()
    assert fake.grad is None  # the fake is detached for D's step
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in disc.parameters())
    g_loss = generator_adversarial_loss(disc, fake)
    g_loss.backward()
    assert fake.grad is not None and fake.grad.abs().sum() > 0
    with torch.no_grad():
        assert disc(fake).shape == (2, 1, 2, 2)


# -- training ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_training_checkpoints_and_exact_resume(tmp_path, write_layout_dataset):
    """Two epochs in one go equal one epoch plus a resumed one; the adversarial term runs in epoch 2."""
    root = write_layout_dataset(tmp_path / "data", 6, image_size_px=128, seed=1, n_val=2)
    cfg = small_config(root, tmp_path / "a", batch_size=2, adversarial_start_epoch=1)
    history = LayoutTrainer(cfg, log=lambda _m: None).fit()
    assert [r.epoch for r in history] == [1, 2]
    assert history[0].loss_discriminator == 0.0 and history[1].loss_discriminator > 0.0
    assert history[1].loss_adversarial > 0.0
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["best.pt", "last.pt"]
    payload = torch.load(tmp_path / "a" / "last.pt", map_location="cpu", weights_only=True)
    assert payload["training"]["epoch"] == 2 and len(payload["training"]["history"]) == 2
    assert set(history[1].val["road"]) >= {"iou", "iou_pooled", "iou_official", "precision_official"}
    assert MonoLayout.load(tmp_path / "a" / "best.pt").kinds == ("road",)

    first = LayoutTrainer(dataclasses.replace(cfg, train=dataclasses.replace(
        cfg.train, epochs=1, out_dir=str(tmp_path / "b"))), log=lambda _m: None)
    first.fit()
    resumed = LayoutTrainer(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, out_dir=str(tmp_path / "b"))),
                            resume=tmp_path / "b" / "last.pt", log=lambda _m: None)
    assert resumed.start_epoch == 1
    resumed.fit()
    a = MonoLayout.load(tmp_path / "a" / "last.pt").state_dict()
    b = MonoLayout.load(tmp_path / "b" / "last.pt").state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    assert [r.loss for r in resumed.history] == pytest.approx([r.loss for r in history], rel=1e-5)


def test_time_limit_stops_inside_an_epoch_and_resumes_exactly(tmp_path, write_layout_dataset):
    """A run stopped by its time limit after one batch, then resumed, equals an uninterrupted
    run: same batches, same cosine learning-rate schedule, same weights."""
    root = write_layout_dataset(tmp_path / "data", 8, image_size_px=128, seed=2, n_val=2)
    cfg = small_config(root, tmp_path / "a", batch_size=2, lr_schedule="cosine", warmup_steps=2,
                       weight_decay=1e-4)
    LayoutTrainer(cfg, log=lambda _m: None).fit()
    logs: list[str] = []
    short = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, out_dir=str(tmp_path / "b"),
                                                               time_limit_min=1e-9))
    assert LayoutTrainer(short, log=logs.append).fit() == []
    assert any("time limit" in m and "after batch 1/3" in m for m in logs)
    payload = torch.load(tmp_path / "b" / "last.pt", map_location="cpu", weights_only=True)
    assert payload["training"]["epoch"] == 0 and payload["training"]["batches_done"] == 1
    assert not (tmp_path / "b" / "best.pt").exists()
    resumed = LayoutTrainer(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, out_dir=str(tmp_path / "b"))),
                            resume=tmp_path / "b" / "last.pt", log=lambda _m: None)
    assert (resumed.start_epoch, resumed.skip_batches) == (0, 1)
    resumed.fit()
    a = MonoLayout.load(tmp_path / "a" / "last.pt").state_dict()
    b = MonoLayout.load(tmp_path / "b" / "last.pt").state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)


def test_cosine_schedule_warms_up_then_decays(synthetic, tmp_path):
    trainer = LayoutTrainer(small_config(synthetic, tmp_path, epochs=4, lr_schedule="cosine", warmup_steps=2),
                            log=lambda _m: None)
    total = 4 * trainer.steps_per_epoch
    factors = [trainer._lr_factor(s) for s in range(total)]
    assert factors[:2] == [0.5, 1.0]
    assert all(a >= b for a, b in zip(factors[1:], factors[2:])) and factors[-1] < 0.1


def test_bf16_training_runs_channels_last(synthetic, tmp_path):
    cfg = small_config(synthetic, tmp_path, epochs=1, precision="bf16", cache_images=True)
    trainer = LayoutTrainer(cfg, log=lambda _m: None)
    assert trainer.model.encoder.trunk.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    history = trainer.fit()
    assert np.isfinite(history[0].loss) and trainer.train_set.cached_images == len(trainer.train_set)


def test_separate_validation_root(synthetic, tmp_path, write_layout_dataset):
    other = write_layout_dataset(tmp_path / "val", 3, image_size_px=128, seed=5)
    cfg = small_config(synthetic, tmp_path / "o", epochs=1)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, val_root=str(other)))
    trainer = LayoutTrainer(cfg, log=lambda _m: None)
    assert [it["id"] for it in trainer.val_set.items] == ["000000", "000001", "000002"]
    assert len(trainer.train_set) == 8  # the training root's own train.txt


def test_extra_training_roots_add_all_their_ids(synthetic, tmp_path, write_layout_dataset):
    other = write_layout_dataset(tmp_path / "more", 3, image_size_px=128, seed=6)
    cfg = load_train_config(None, {"model": {"kinds": ["road"], "input_height_px": 128, "input_width_px": 128},
                                   "data": {"root": str(synthetic), "extra_train_roots": [str(other)]},
                                   "train": {"batch_size": 4, "out_dir": str(tmp_path / "o"), "progress": False}})
    trainer = LayoutTrainer(cfg, log=lambda _m: None)
    items = trainer.train_set.items
    assert len(items) == 8 + 3 and len(trainer.val_set) == 4  # the root's own split, then every extra ID
    assert [Path(it["image"]).parent.parent for it in items[8:]] == [other] * 3
    assert trainer.steps_per_epoch == 2
    image = trainer.train_set[10]["image"]
    assert image.shape == (3, 128, 128)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("lr_schedule", "linear", "lr_schedule must be one of constant, cosine"),
    ("precision", "fp16", "precision must be one of fp32, bf16"),
    ("best_metric", "loss", "best_metric must be one of"),
    ("time_limit_min", -1.0, "time_limit_min must be a finite number >= 0"),
    ("warmup_steps", -1, "warmup_steps must be >= 0"),
    ("jaccard_weight", -0.5, "jaccard_weight must be a finite number >= 0"),
], ids=["schedule", "precision", "best-metric", "time-limit", "warmup", "jaccard"])
def test_bad_training_options(synthetic, tmp_path, key, value, message):
    with pytest.raises(BevappsError, match=message):
        small_config(synthetic, tmp_path, **{key: value})


def test_resume_refuses_other_checkpoints(synthetic, tmp_path):
    MonoLayout(MonoLayoutConfig(kinds=("road",), input_height_px=128, input_width_px=128)).save(tmp_path / "m.pt")
    with pytest.raises(InputFormatError, match="not a resumable"):
        LayoutTrainer(small_config(synthetic, tmp_path / "o"), resume=tmp_path / "m.pt", log=lambda _m: None)


def test_too_few_pairs_for_a_batch(synthetic, tmp_path):
    with pytest.raises(BevappsError, match="fewer than one batch"):
        LayoutTrainer(small_config(synthetic, tmp_path / "o", batch_size=16), log=lambda _m: None)


@pytest.mark.slow
def test_seeded_training_drives_loss_down_and_iou_up(tmp_path, write_layout_dataset):
    root = write_layout_dataset(tmp_path / "data", 16, image_size_px=128, seed=0, n_val=4)
    cfg = small_config(root, tmp_path / "out", epochs=5, adversarial_start_epoch=99)
    history = LayoutTrainer(cfg, log=lambda _m: None).fit()
    losses = [r.loss for r in history]
    ious = [r.val["road"]["iou_pooled"] for r in history]
    assert losses[-1] < 0.8 * losses[0], losses
    assert max(ious[1:]) > ious[0] + 0.1, ious
