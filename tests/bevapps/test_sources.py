import numpy as np
import pytest

from bevapps.cli import main
from bevapps.io import load_sequence_raster, save_sequence_raster
from bevapps.kitti import KittiTracking
from bevapps.sources import RasterConfig, rasterise_sequence, score_to_occupancy
from layout import BevappsError, BevGrid


def test_score_map_monotone_and_occupied():
    cfg = RasterConfig()
    s = np.array([-1.0, 0.0, 3.24, 8.0, 16.0, np.nan])
    v = score_to_occupancy(s, cfg)
    assert (np.diff(v[:5]) > 0).all() and (v > 0.5).all() and v[-1] == 1.0
    assert v[2] == pytest.approx(0.75)


def test_rasterise_sample_labels(sample_root):
    ds = KittiTracking(sample_root)
    r = rasterise_sequence(ds, "0000", "labels")
    assert r.vehicle.shape == (154, 128, 128) and r.label_image.dtype == np.int32
    labels = ds.labels("0000")
    cars = labels[np.isin(labels.type, ["Car", "Van", "Truck"])]
    assert len(r.objects) == len(cars)
    # every label value points at an object of the same frame
    t, _, _ = np.nonzero(r.label_image)
    assert np.array_equal(r.objects.frame[r.label_image[r.label_image > 0] - 1], t)
    # occupancy and labels agree
    assert np.array_equal(r.vehicle > 0, r.label_image > 0)


def test_rasterise_detections_threshold(sample_root):
    ds = KittiTracking(sample_root)
    all_ = rasterise_sequence(ds, "0006", "detections")
    strong = rasterise_sequence(ds, "0006", "detections", config=RasterConfig(min_score=3.24))
    assert len(strong.objects) < len(all_.objects) and (strong.objects.score >= 3.24).all()
    vals = np.unique(strong.vehicle[strong.vehicle > 0])
    assert vals.min() >= 0.75 - 1e-6


def test_raster_npz_round_trip(sample_root, tmp_path):
    r = rasterise_sequence(KittiTracking(sample_root), "0000", "labels", BevGrid(64, 40.0))
    data = load_sequence_raster(save_sequence_raster(tmp_path / "0000.npz", r))
    assert data["grid"] == BevGrid(64, 40.0)
    assert np.array_equal(data["vehicle"], r.vehicle) and np.array_equal(data["label_image"], r.label_image)
    assert np.array_equal(data["object_track_id"], r.objects.track_id)


def test_bad_config():
    with pytest.raises(BevappsError, match="valid modes"):
        RasterConfig(mode="x")


def test_cli_rasterise(sample_root, tmp_path, capsys):
    assert main(["rasterise", "--kitti-root", str(sample_root), "--seq", "6", "--source", "detections",
                 "--min-score", "0", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and (tmp_path / "0006.npz").is_file()
    assert main(["rasterise", "--kitti-root", str(sample_root), "--seq", "0000", "--per-frame",
                 "--out", str(tmp_path / "pf")]) == 0
    assert len(list((tmp_path / "pf" / "0000").glob("*.npz"))) == 154


def test_cli_errors_are_clear(sample_root, tmp_path, capsys):
    assert main(["rasterise", "--kitti-root", str(sample_root), "--seq", "0042", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--seq 0042 not in" in err and "available: 0000, 0006" in err
    assert main(["rasterise", "--kitti-root", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "not a KITTI tracking root" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["rasterise", "--source", "lidar", "--out", str(tmp_path)])
    assert "invalid choice: 'lidar'" in capsys.readouterr().err


def test_rasterise_all_shared(shared_root, tmp_path):
    ds = KittiTracking(shared_root)
    for seq in ds.sequences():
        r = rasterise_sequence(ds, seq, "labels")
        assert r.num_frames == ds.num_frames(seq)
