import math
import os
from pathlib import Path

import numpy as np
import pytest

from bevapps.kitti import (
    KittiObjects,
    KittiTracking,
    camera_poses_from_imu,
    format_results,
    oxts_to_imu_poses,
    read_calibration,
    read_detections_ab3dmot,
    read_labels,
    read_orbslam_poses,
    read_oxts,
    write_results,
)
from bevcore.errors import BevappsError, InputFormatError

from ..conftest import SHARED_STATS

GT_LINE = "0 0 Van 0 0 -1.793451 296.744956 161.752147 455.226042 292.372804 2.000000 1.823255 4.433886 -4.552284 1.858523 13.410495 -2.115488"
DONTCARE = "0 -1 DontCare -1 -1 -10.000000 219.310000 188.490000 245.500000 218.560000 -1000.000000 -1000.000000 -1000.000000 -10.000000 -1.000000 -1.000000 -1.000000"
DET_LINE = "0,2,298.3125,165.1800,458.2292,293.4391,8.2981,1.9605,1.8137,4.7549,-4.5720,1.8435,13.5308,-2.1125,-1.7867"


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_label_fields(tmp_path):
    objs = read_labels(write(tmp_path, "l.txt", DONTCARE + "\n" + GT_LINE + "\n\n"))
    assert len(objs) == 2
    van = objs[objs.type == "Van"]
    assert van.track_id.tolist() == [0] and van.frame.tolist() == [0]
    np.testing.assert_allclose(van.location_xyz_m[0], [-4.552284, 1.858523, 13.410495])
    np.testing.assert_allclose(van.size_hwl_m[0], [2.0, 1.823255, 4.433886])
    np.testing.assert_allclose(van.size_lw_m[0], [4.433886, 1.823255])
    np.testing.assert_allclose(van.centre_xz_m[0], [-4.552284, 13.410495])
    assert np.isnan(van.score).all() and not objs.has_score
    assert objs[objs.type == "DontCare"].track_id.tolist() == [-1]




def test_read_detections_fields(tmp_path):
    d = read_detections_ab3dmot(write(tmp_path, "d.txt", DET_LINE + "\n"))
    assert d.type.tolist() == ["Car"] and d.track_id.tolist() == [-1]
    np.testing.assert_allclose(d.score, [8.2981])
    np.testing.assert_allclose(d.location_xyz_m[0], [-4.5720, 1.8435, 13.5308])
    np.testing.assert_allclose(d.size_hwl_m[0], [1.9605, 1.8137, 4.7549])
    np.testing.assert_allclose([d.rotation_y_rad[0], d.alpha_rad[0]], [-2.1125, -1.7867])
    np.testing.assert_allclose(d.bbox_xyxy_px[0], [298.3125, 165.18, 458.2292, 293.4391])


def test_results_round_trip(tmp_path):
    objs = read_labels(write(tmp_path, "l.txt", GT_LINE + "\n" + GT_LINE.replace("0 0 Van", "3 7 Car") + "\n"))
    objs = KittiObjects(**{**objs.__dict__, "score": np.array([0.75, 12.5])})
    path = write_results(tmp_path / "out" / "0000.txt", objs)
    back = read_labels(path)
    assert back.has_score and len(back) == 2
    for name in ("frame", "track_id", "type", "occluded"):
        assert np.array_equal(getattr(back, name), getattr(objs, name)), name
    for name in ("alpha_rad", "bbox_xyxy_px", "size_hwl_m", "location_xyz_m", "rotation_y_rad", "score"):
        np.testing.assert_allclose(getattr(back, name), getattr(objs, name), atol=5e-7, err_msg=name)
    # 18 whitespace-separated fields, as the devkit's reader splits them
    assert {len(line.split()) for line in path.read_text().splitlines()} == {18}
    assert not list((tmp_path / "out").glob(".*tmp"))  # no temporary file left behind
    # written → read → written is identical text
    assert format_results(back) == path.read_text()


def test_write_is_atomic_on_failure(tmp_path, monkeypatch):
    objs = read_labels(write(tmp_path, "l.txt", GT_LINE + "\n"))
    target = write(tmp_path, "res.txt", "previous content\n")

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        write_results(target, objs)
    assert target.read_text() == "previous content\n"
    assert [p.name for p in tmp_path.iterdir()] == sorted(["l.txt", "res.txt"]) or len(list(tmp_path.glob(".*"))) == 0


BAD_LABELS = [
    (GT_LINE.rsplit(" ", 1)[0], "expected 17 or 18 fields, found 16", 1),
    (GT_LINE.replace("-4.552284", "abc"), r"field 14 \(x\) is not a number: 'abc'", 1),
    (GT_LINE.replace("-4.552284", "nan"), r"field 14 \(x\) must be finite", 1),
    (GT_LINE.replace("-4.552284", "inf"), r"must be finite", 1),
    (GT_LINE.replace("2.000000 1.823255", "-2.000000 1.823255"), "must be non-negative", 1),
    (GT_LINE.replace("Van", "Spaceship"), "unknown object type 'Spaceship'", 1),
    (GT_LINE.replace("0 0 Van", "0.5 0 Van"), r"field 1 \(frame\) must be an integer", 1),
    (GT_LINE + "\n" + GT_LINE + " 0.5", "mixed field counts", 2),
]


@pytest.mark.parametrize(("text", "match", "line"), BAD_LABELS, ids=[
    "field-count", "non-number", "nan", "inf", "negative-size", "unknown-type", "fractional-frame", "mixed"])
def test_bad_labels(tmp_path, text, match, line):
    path = write(tmp_path, "bad.txt", "\n" + text + "\n")  # a leading blank line: line numbers count it
    with pytest.raises(InputFormatError, match=match) as exc:
        read_labels(path)
    assert exc.value.path == str(path) and exc.value.line == line + 1
    assert f"bad.txt:{line + 1}:" in str(exc.value)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (DET_LINE.replace(",8.2981", ""), "expected 15 fields, found 14"),
        (DET_LINE.replace("0,2,", "0,9,", 1), "unknown AB3DMOT type code 9"),
        (DET_LINE.replace("1.9605", "x"), "not a number"),
        (DET_LINE.replace("1.9605", "-1.9605"), "non-negative"),
    ],
    ids=["field-count", "type-code", "non-number", "negative-size"],
)
def test_bad_detections(tmp_path, text, match):
    with pytest.raises(InputFormatError, match=match):
        read_detections_ab3dmot(write(tmp_path, "d.txt", text + "\n"))


def test_missing_file_names_it(tmp_path):
    with pytest.raises(InputFormatError, match="nope.txt: file not found"):
        read_labels(tmp_path / "nope.txt")


def test_calibration_both_spellings(sample_root, tmp_path):
    obj = read_calibration(sample_root / "calib" / "0000.txt")
    assert obj.P2[0, 0] == pytest.approx(721.5377)
    text = (sample_root / "calib" / "0000.txt").read_text()
    official = (
        text.replace("R0_rect:", "R_rect").replace("Tr_velo_to_cam:", "Tr_velo_cam").replace("Tr_imu_to_velo:", "Tr_imu_velo")
    )
    off = read_calibration(write(tmp_path, "c.txt", official))
    for name in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        assert np.array_equal(getattr(obj, name), getattr(off, name))
    # P2 projects a point straight ahead near the principal point
    P = obj.P2
    h = P @ np.array([0.0, 0.0, 10.0, 1.0])
    np.testing.assert_allclose(obj.project_to_image(np.array([0.0, 0.0, 10.0])), h[:2] / h[2])
    assert abs(h[0] / h[2] - 609.5593) < 5 and abs(h[1] / h[2] - 172.854) < 5


def test_calibration_missing_key_lists_found(sample_root, tmp_path):
    text = "\n".join(l for l in (sample_root / "calib" / "0000.txt").read_text().splitlines() if not l.startswith("P2"))
    with pytest.raises(InputFormatError, match=r"missing calibration keys P2; keys found: P0, P1, P3, R0_rect"):
        read_calibration(write(tmp_path, "c.txt", text))
    with pytest.raises(InputFormatError, match=r"c2.txt:1: P0 must have 12 values, found 3"):
        read_calibration(write(tmp_path, "c2.txt", "P0: 1 2 3\n"))


def test_orbslam_poses(sample_root):
    poses = read_orbslam_poses(sample_root / "ego_pose_orbslam3" / "0000.txt")
    assert poses.shape == (154, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4))
    assert poses[1, 2, 3] == pytest.approx(0.363955259)  # moving forward along +z
    np.testing.assert_allclose(poses[:, 3], np.tile([0, 0, 0, 1.0], (154, 1)))


def _oxts_line(lat, lon, alt, roll=0.0, pitch=0.0, yaw=0.0) -> str:
    values = [lat, lon, alt, roll, pitch, yaw] + [0.0] * 24
    return " ".join(f"{v:.12f}" for v in values)


def test_oxts_poses_hand_worked(tmp_path, sample_root):
    """A car heading east (yaw 0) at constant latitude 49° moving 1 m per frame, then turning.

    The devkit's Mercator x is scale · r · lon with scale = cos(lat0); at lat0 it moves by
    exactly 1 m per frame for dlon = 1 / (r · cos(lat0)) rad. Frame 3 turns left by 90°.
    """
    r, lat0 = 6378137.0, 49.0
    dlon = math.degrees(1.0 / (r * math.cos(math.radians(lat0))))
    lines = [_oxts_line(lat0, 8.0 + k * dlon, 110.0 + 0.5 * k) for k in range(3)]
    lines.append(_oxts_line(lat0, 8.0 + 2 * dlon, 111.0, yaw=math.pi / 2))
    oxts = read_oxts(write(tmp_path, "oxts.txt", "\n".join(lines) + "\n"))
    assert oxts.shape == (4, 30)
    poses = oxts_to_imu_poses(oxts)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(poses[1, :3, 3], [1.0, 0.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(poses[2, :3, 3], [2.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(poses[3, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # in the camera frame (x right, y down, z forward) the forward motion becomes +z
    calib = read_calibration(sample_root / "calib" / "0000.txt")
    cam = camera_poses_from_imu(poses, calib)
    np.testing.assert_allclose(cam[0], np.eye(4), atol=1e-9)
    t = cam[2, :3, 3]
    assert t[2] == pytest.approx(2.0, abs=0.05) and abs(t[0]) < 0.05 and t[1] == pytest.approx(-1.0, abs=0.05)
    # a left turn (yaw +90° about the IMU's up axis) is a rotation about the camera's −y axis
    assert cam[3, 0, 2] == pytest.approx(-1.0, abs=0.02)


def test_oxts_bad_field_count(tmp_path):
    with pytest.raises(InputFormatError, match="expected 30 fields, found 6"):
        read_oxts(write(tmp_path, "o.txt", "49 8 110 0 0 0\n"))


def test_dataset_shared_layout(sample_root):
    ds = KittiTracking(sample_root)
    assert ds.sequences() == ["0000", "0006"] and not ds.official_layout
    assert ds.num_frames("0") == 154 and ds.num_frames("0006") == 270
    assert ds.poses("0000").shape == (154, 4, 4)
    with pytest.raises(BevappsError, match="unknown source 'lidar'; valid sources: labels, detections"):
        ds.objects("0000", "lidar")
    with pytest.raises(InputFormatError, match="sequence 0042 not found; available: 0000, 0006"):
        ds.labels("0042")


def test_dataset_official_layout(sample_root, tmp_path):
    """training/{label_02,calib,oxts,image_02/NNNN}: length from images, poses from OXTS."""
    base = tmp_path / "training"
    for sub in ("label_02", "calib"):
        (base / sub).mkdir(parents=True)
        (base / sub / "0000.txt").write_text((sample_root / sub / "0000.txt").read_text())
    ds = KittiTracking(tmp_path)
    assert ds.official_layout and ds.sequences() == ["0000"]
    assert ds.poses("0000") is None
    with pytest.warns(UserWarning, match="last labelled frame"):
        assert ds.num_frames("0000") == 154
    (base / "oxts").mkdir()
    (base / "oxts" / "0000.txt").write_text("\n".join(_oxts_line(49.0, 8.0 + 1e-5 * k, 100.0) for k in range(160)) + "\n")
    assert ds.num_frames("0000") == 160 and ds.poses("0000").shape == (160, 4, 4)
    (base / "image_02" / "0000").mkdir(parents=True)
    for k in range(158):
        (base / "image_02" / "0000" / f"{k:06d}.png").touch()
    assert ds.num_frames("0000") == 158


def test_not_a_root(tmp_path):
    with pytest.raises(InputFormatError, match="not a KITTI tracking root"):
        KittiTracking(tmp_path)


def test_every_shared_sequence(shared_root):
    ds = KittiTracking(shared_root)
    assert ds.sequences() == sorted(SHARED_STATS)
    for seq, (frames, lines, car_boxes, dets) in SHARED_STATS.items():
        labels = ds.labels(seq)
        assert ds.num_frames(seq) == frames, seq
        assert len(labels) == lines, seq
        assert (labels.type == "Car").sum() == car_boxes, seq
        assert len(ds.detections_of(seq)) == dets, seq
        assert labels.frame.max() < frames
        assert ds.poses(seq).shape == (frames, 4, 4)
        ds.calibration(seq)
