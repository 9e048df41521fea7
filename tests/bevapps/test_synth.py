"""Synthetic scenes: configuration, kinematics, render geometry, dataset files, determinism, realism."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from bevapps.cli import main
from bevapps.kitti import KittiTracking, read_calibration
from bevapps.sources import rasterise_sequence
from bevapps.synth.config import OutputConfig, RenderConfig, SynthConfig, WorldConfig, load_synth_config
from bevapps.synth.render import PinholeCamera, box_corners_cam, calibration_text
from bevapps.synth.stats import dataset_statistics
from bevapps.synth.world import DT_S, simulate_scene
from bevapps.synth.writer import write_dataset
from bevcore.errors import BevappsError, InputFormatError
from layout.raster import box_corners_xz_m

REPO = Path(__file__).resolve().parents[2]

# small and quick: images 0.3 × KITTI (373 × 112 px), a coarse ground raster, a short warm-up
SMALL = SynthConfig(
    world=WorldConfig(warmup_s=8.0),
    render=RenderConfig(image_scale=0.3, ground_res_m=0.15),
    output=OutputConfig(val_scenes=1),
)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "ds"
    write_dataset(out, 2, 12, seed=7, config=SMALL, progress=False)
    return out


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# -- configuration ----------------------------------------------------------------------------------


def test_calibration_constants_match_vendored_sample(sample_root, tmp_path):
    vendored = read_calibration(sample_root / "calib" / "0000.txt")
    for scale in (1.0, 0.5):
        path = tmp_path / f"calib_{scale}.txt"
        path.write_text(calibration_text(scale))
        ours = read_calibration(path)
        for key in ("P0", "P1", "P2", "P3"):
            expect = getattr(vendored, key).copy()
            expect[:2] *= scale
            np.testing.assert_allclose(getattr(ours, key), expect, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(ours.R0_rect, vendored.R0_rect)
        np.testing.assert_array_equal(ours.Tr_velo_to_cam, vendored.Tr_velo_to_cam)
    cam = PinholeCamera.kitti()
    assert (cam.width_px, cam.height_px) == (1242, 375)
    np.testing.assert_array_equal(cam.P, vendored.P2)


def test_config_file_is_the_defaults_and_unknown_keys_fail(tmp_path):
    assert load_synth_config(REPO / "configs" / "synth.toml") == SynthConfig()
    bad = tmp_path / "bad.toml"
    bad.write_text("[world]\nlane_widht_m = [3.0, 3.5]\n")
    with pytest.raises(InputFormatError, match="lane_widht_m.*valid keys"):
        load_synth_config(bad)
    bad.write_text("[render]\nimage_scale = 7.0\n")
    with pytest.raises(InputFormatError, match="image_scale must lie in"):
        load_synth_config(bad)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"lane_width_m": (3.5, 3.0)}, "lane_width_m must be a .low, high. pair"),
        ({"forward_lanes_choices": ()}, "forward_lanes_choices"),
        ({"turn_probability": 1.5}, "turn_probability must be a probability"),
        ({"camera_height_m": 0.0}, "camera_height_m must be a positive number"),
    ],
    ids=["reversed-range", "no-lane-choices", "probability", "camera-height"],
)
def test_world_config_errors(kwargs, message):
    with pytest.raises(BevappsError, match=message):
        WorldConfig(**kwargs)


def test_write_dataset_argument_errors(tmp_path):
    with pytest.raises(BevappsError, match="num_frames must be an integer >= 1"):
        write_dataset(tmp_path / "x", 1, 0)
    with pytest.raises(BevappsError, match="seed must be a non-negative integer"):
        write_dataset(tmp_path / "x", 1, 1, seed=-1)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(BevappsError, match="not empty and holds no synth.json"):
        write_dataset(tmp_path / "other", 1, 1, config=SMALL, progress=False)
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


# -- world ------------------------------------------------------------------------------------------


def test_kinematics_no_collisions_and_consistent_motion():
    cfg = WorldConfig(warmup_s=10.0)
    turned = oncoming = parked = 0
    for seed in (0, 1, 2):
        tr = simulate_scene(np.random.default_rng(seed), cfg, 150)
        assert tr.world_T_cam.shape == (150, 4, 4)
        # the ego moves at plausible speeds, with a pose per frame (rotation about y only)
        assert (tr.ego_speed_mps >= 0).all() and (tr.ego_speed_mps < 20).all()
        np.testing.assert_allclose(tr.world_T_cam[:, 1, :3], np.tile([0, 1, 0], (150, 1)), atol=1e-12)
        first: dict[int, tuple[float, float]] = {}
        prev: dict[int, tuple[np.ndarray, float]] = {}
        for t in range(tr.num_frames):
            ids, xz, v = tr.track_id[t], tr.centre_xz_m[t], tr.speed_mps[t]
            assert len(np.unique(ids)) == len(ids)
            corners = box_corners_xz_m(xz, tr.size_hwl_m[t][:, [2, 1]], tr.rotation_y_rad[t]).astype(np.float32)
            close_i, close_j = np.nonzero(np.triu(np.hypot(*(xz[:, None] - xz[None]).T) < 12.0, 1))
            for i, j in zip(close_i, close_j):
                area, _ = cv2.intersectConvexConvex(corners[i], corners[j])
                assert area < 0.05, f"seed {seed} frame {t}: tracks {ids[i]} and {ids[j]} overlap by {area:.2f} m²"
            for k, tid in enumerate(ids):
                if tid in prev:  # displacement per frame = speed × dt, accelerations bounded
                    p0, v0 = prev[tid]
                    assert np.hypot(*(xz[k] - p0)) <= v[k] * DT_S + 0.05
                    assert abs(v[k] - v0) <= 8.0 * DT_S + 1e-9
                first.setdefault(int(tid), (float(tr.rotation_y_rad[t][k]), float(v[k])))
            prev = {int(tid): (xz[k], float(v[k])) for k, tid in enumerate(ids)}
        ego_ry = math.atan2(-tr.world_T_cam[0, 2, 2], tr.world_T_cam[0, 0, 2])
        last = {int(tid): float(r) for tid, r in zip(tr.track_id[-1], tr.rotation_y_rad[-1])}
        for tid, (ry0, _) in first.items():
            if tid in last and abs((last[tid] - ry0 + np.pi) % (2 * np.pi) - np.pi) > 1.0:
                turned += 1
            if abs((ry0 - ego_ry + np.pi) % (2 * np.pi) - np.pi) > 2.8:
                oncoming += 1
        parked += int((np.concatenate(tr.speed_mps) == 0).any())
    assert turned > 0 and oncoming > 0 and parked > 0, (turned, oncoming, parked)


def test_same_seed_same_world_other_seed_differs():
    cfg = WorldConfig(warmup_s=5.0)
    a = simulate_scene(np.random.default_rng(3), cfg, 20)
    b = simulate_scene(np.random.default_rng(3), cfg, 20)
    c = simulate_scene(np.random.default_rng(4), cfg, 20)
    np.testing.assert_array_equal(a.world_T_cam, b.world_T_cam)
    for x, y in zip(a.centre_xz_m, b.centre_xz_m):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.network.centreline[-1], c.network.centreline[-1]) or len(a.centre_xz_m[0]) != len(
        c.centre_xz_m[0])


# -- the dataset on disk ----------------------------------------------------------------------------


def test_dataset_is_a_kitti_tracking_root(small_dataset):
    ds = KittiTracking(small_dataset)
    assert ds.sequences() == ["0000", "0001"]
    for seq in ds.sequences():
        assert ds.num_frames(seq) == 12
        assert len(ds.image_paths(seq)) == 12
        img = cv2.imread(str(ds.image_paths(seq)[0]))
        assert img.shape == (round(375 * 0.3), round(1242 * 0.3), 3)
        poses = ds.poses(seq)
        assert poses.shape == (12, 4, 4)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
        labels = ds.labels(seq)
        assert len(labels) > 0 and set(labels.type) <= {"Car", "Van", "Truck"}
        assert (labels.track_id >= 0).all()
        for tid in np.unique(labels.track_id):  # one type and one size per track
            sel = labels.track_id == tid
            assert len(set(labels.type[sel])) == 1
            assert np.ptp(labels.size_hwl_m[sel], axis=0).max() == 0
        np.testing.assert_allclose(labels.location_xyz_m[:, 1], 1.65)
        b = labels.bbox_xyxy_px
        assert (b[:, 0] >= 0).all() and (b[:, 2] <= img.shape[1] - 1).all() and (b[:, 0] < b[:, 2]).all()
        # alpha follows KITTI's rotation_y = alpha + atan2(x, z)
        x, z = labels.location_xyz_m[:, 0], labels.location_xyz_m[:, 2]
        d = (labels.rotation_y_rad - labels.alpha_rad - np.arctan2(x, z) + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(d, 0, atol=1e-5)


def test_bev_ground_truth_agrees_with_labels_and_train_layout_reads_it(small_dataset):
    from layout.train import DataSection, dataset_split_ids, read_layout_file

    ds = KittiTracking(small_dataset)
    bev = small_dataset / "bev"
    data = DataSection(root=str(bev))
    assert dataset_split_ids(data, "val") == [f"0001_{f:06d}" for f in range(12)]
    assert dataset_split_ids(data, "train") == [f"0000_{f:06d}" for f in range(12)]
    road_cells = lane_cells = 0
    for seq in ds.sequences():
        raster = rasterise_sequence(ds, seq, "labels")
        for f in range(12):
            id_ = f"{seq}_{f:06d}"
            vehicle = read_layout_file(bev / "vehicle" / f"{id_}.png")
            np.testing.assert_array_equal(vehicle, raster.vehicle[f] > 0.5)
            road = read_layout_file(bev / "road" / f"{id_}.png")
            visible = read_layout_file(bev / "visible" / f"{id_}.png")
            assert road.shape == visible.shape == (128, 128)
            road_cells += int(road.sum())
            # lane markings lie on the road (dilated by half a cell: a few border cells may not),
            # the kerbed sidewalks (obstacles) never do
            lane = read_layout_file(bev / "lane" / f"{id_}.png")
            obstacles = read_layout_file(bev / "obstacles" / f"{id_}.png")
            lane_cells += int(lane.sum())
            assert (lane & road).sum() >= 0.7 * lane.sum()
            assert not (obstacles & road).any()
            # the camera sees the ground from about 6 m on (not the last rows, at z < 5 m), 10 m ahead
            # unless a vehicle stands there, and never the cells under a vehicle
            assert not visible[-16:].any() and (visible[96, 64] or vehicle[90:100, 60:68].any())
            assert not (visible & vehicle).any()
            assert (bev / "images" / f"{id_}.png").read_bytes() == (
                small_dataset / "image_02" / seq / f"{f:06d}.png").read_bytes()
    assert road_cells > 0.1 * 24 * 128 * 128
    assert 0 < lane_cells < 0.5 * road_cells


def test_rendered_boxes_match_calibration_projection(small_dataset):
    """Unoccluded, untruncated vehicles: drawn pixels span the projection of the label's 3-D corners."""
    from bevapps.synth.writer import frame_labels, generate_scene

    calib = KittiTracking(small_dataset).calibration("0000")
    checked = 0
    traj, renderer = generate_scene(7, 0, 12, SMALL)
    for f in range(0, 12, 3):
        r = renderer.render(f)
        labels = frame_labels(renderer, r, f)
        file_labels = KittiTracking(small_dataset).labels("0000").at_frame(f)
        np.testing.assert_allclose(labels.bbox_xyxy_px, file_labels.bbox_xyxy_px, atol=1e-5)
        corners = box_corners_cam(labels.location_xyz_m, labels.size_hwl_m, labels.rotation_y_rad)
        uv = calib.project_to_image(corners, camera=2)  # (K, 8, 2)
        loc, _ = renderer.frame_objects_cam(f)
        for k in range(len(labels)):
            if labels.occluded[k] != 0 or labels.truncated[k] != 0 or labels.location_xyz_m[k, 2] < 2:
                continue
            idx = int(np.flatnonzero(np.all(np.isclose(loc, labels.location_xyz_m[k]), axis=1))[0])
            # skip vehicles whose 2-D box overlaps that of a nearer vehicle (they may be partly hidden)
            dist = np.hypot(loc[:, 0], loc[:, 2])
            bb = r.bbox_xyxy_px
            nearer = np.isfinite(bb).all(axis=1) & (dist < dist[idx])
            overlap = ((bb[:, 0] <= bb[idx, 2] + 1) & (bb[:, 2] >= bb[idx, 0] - 1) & (bb[:, 1] <= bb[idx, 3] + 1)
                       & (bb[:, 3] >= bb[idx, 1] - 1))
            if (nearer & overlap).any():
                continue
            ys, xs = np.nonzero(r.ids == idx + 1)
            lo, hi = uv[k].min(axis=0), uv[k].max(axis=0)
            np.testing.assert_allclose(labels.bbox_xyxy_px[k], [*lo, *hi], atol=1e-6)
            np.testing.assert_allclose([xs.min(), ys.min()], lo, atol=1.5)
            np.testing.assert_allclose([xs.max(), ys.max()], hi, atol=1.5)
            checked += 1
    assert checked >= 1


def test_ground_lookup_inverts_the_calibration_projection():
    """Image pixel → ground raster table agrees with P2's projection of ground points."""
    from bevapps.synth.writer import generate_scene

    _, renderer = generate_scene(0, 0, 2, SMALL)
    cfg, cam = renderer.cfg, renderer.camera
    xz = np.array([[0.0, 8.0], [-3.0, 15.0], [4.0, 30.0], [1.5, 55.0]])
    uv = cam.project(np.stack([xz[:, 0], np.full(4, 1.65), xz[:, 1]], 1))
    col = renderer.map_x[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    row = renderer.map_y[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    # back to metres; one image pixel spans up to z² / (f h) metres of ground
    x = (col + 0.5) * cfg.ground_res_m - cfg.ground_half_width_m
    z = cfg.ground_far_m - (row + 0.5) * cfg.ground_res_m
    tol = xz[:, 1] ** 2 / (cam.P[1, 1] * 1.65) + cfg.ground_res_m
    assert (np.abs(x - xz[:, 0]) <= tol).all() and (np.abs(z - xz[:, 1]) <= tol).all(), (x, z)
    assert not renderer.ground_row[: int(cam.P[1, 2])].any()  # sky above the horizon row c_y


def test_occlusion_levels_follow_the_id_buffer():
    from bevapps.synth.writer import frame_labels, generate_scene

    traj, renderer = generate_scene(1, 0, 6, SMALL)
    seen = set()
    for f in range(6):
        r = renderer.render(f, colour=False)
        assert r.rgb is None
        labels = frame_labels(renderer, r, f)
        seen |= set(labels.occluded.tolist())
        counts = np.bincount(r.ids.ravel(), minlength=len(r.visible_px) + 1)[1:]
        np.testing.assert_array_equal(counts, r.visible_px)
    assert seen <= {0, 1, 2} and 0 in seen


def test_same_seed_gives_identical_bytes(tmp_path):
    cfg = dataclasses.replace(SMALL, render=dataclasses.replace(SMALL.render, image_scale=0.2))
    write_dataset(tmp_path / "a", 2, 4, seed=11, config=cfg, progress=False)
    write_dataset(tmp_path / "b", 2, 4, seed=11, config=cfg, progress=False)
    write_dataset(tmp_path / "c", 2, 4, seed=12, config=cfg, progress=False)
    a, b, c = (_tree_digest(tmp_path / x) for x in "abc")
    assert len(a) > 30 and a == b
    assert a.keys() == c.keys() and a != c
    write_dataset(tmp_path / "c", 1, 4, seed=11, config=cfg, progress=False)  # replaces the earlier run
    assert KittiTracking(tmp_path / "c").sequences() == ["0000"]
    assert _tree_digest(tmp_path / "c")["label_02/0000.txt"] == a["label_02/0000.txt"]


def test_cli_synth_then_rasterise(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["synth", "--scenes", "1", "--frames", "3", "--seed", "2", "--out", str(out), "--image-scale",
               "0.2", "--no-progress", "--val-scenes", "0"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "wrote 1 scene(s)" in text and "frames/s" in text
    assert main(["rasterise", "--kitti-root", str(out), "--source", "labels", "--out", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "0000.npz").is_file()
    # the tracker and its evaluation run on the synthetic root unchanged
    assert main(["track", "--kitti-root", str(out), "--source", "labels", "--out", str(tmp_path / "t"), "--quiet"]) == 0
    assert main(["eval-track", "--kitti-root", str(out), "--results", str(tmp_path / "t")]) == 0
    with pytest.raises(SystemExit) as exit_:
        main(["synth", "--scenes", "1", "--frames", "0", "--out", str(tmp_path / "bad")])
    assert exit_.value.code == 2
    assert "--frames: must be at least 1" in capsys.readouterr().err


# -- realism against the shared real KITTI sequences ------------------------------------------------


def test_statistics_on_the_vendored_sample(sample_root):
    """The figures of the shared data's README for sequence 0000: 243 Car boxes in 154 frames, all in the ROI."""
    stats = dataset_statistics(KittiTracking(sample_root), ["0000"])
    assert (stats.frames, stats.boxes, stats.tracks) == (154, 243, 9)
    assert stats.cars_per_frame == pytest.approx(243 / 154) and stats.roi_share == 1.0
    assert 0 < stats.ego_speed_mean_mps < 20 and 0 <= stats.moving_track_share <= 1


# Bands: synthetic / real within these factors (or absolute differences for shares).
REALISM_BANDS = {
    "cars_per_frame": (0.5, 2.0),
    "track_length_median_frames": (0.5, 2.0),
    "moving_speed_median_mps": (0.6, 1.4),
    "ego_speed_mean_mps": (0.6, 1.5),
}
SHARE_BANDS = {"roi_share": 0.15, "moving_track_share": 0.25}


@pytest.mark.slow
def test_traffic_statistics_match_real_kitti(shared_root, tmp_path):
    real = dataset_statistics(KittiTracking(shared_root))
    cfg = SynthConfig(render=RenderConfig(image_scale=0.25, ground_res_m=0.25),
                      output=OutputConfig(images=False, bev=False))
    write_dataset(tmp_path / "s", 8, 150, seed=0, config=cfg, progress=False)
    synth = dataset_statistics(KittiTracking(tmp_path / "s"))
    report = f"real: {real.format()}\nsynthetic: {synth.format()}"
    for name, (lo, hi) in REALISM_BANDS.items():
        ratio = getattr(synth, name) / getattr(real, name)
        assert lo <= ratio <= hi, f"{name}: synthetic/real = {ratio:.2f}, band [{lo}, {hi}]\n{report}"
    for name, tol in SHARE_BANDS.items():
        diff = getattr(synth, name) - getattr(real, name)
        assert abs(diff) <= tol, f"{name}: synthetic − real = {diff:+.2f}, band ±{tol}\n{report}"


def test_cli_synth_logs_a_replay(tmp_path, capsys):
    from bevapps.viz import read_component, summarise_rrd

    out, rrd = tmp_path / "syn", tmp_path / "syn.rrd"
    assert main(["synth", "--scenes", "1", "--frames", "8", "--seed", "2", "--out", str(out), "--image-scale", "0.25",
                 "--no-progress", "--rrd", str(rrd)]) == 0
    summary = summarise_rrd(rrd)
    assert summary.frames == 8
    assert {"/world/camera/image", "/world/bev/vehicles", "/metrics/synth/vehicles"} <= set(summary.entities)
    counts = read_component(rrd, "metrics/synth/vehicles", "Scalars:scalars")
    labels = KittiTracking(out).labels("0000")
    assert [float(np.sum(counts[t])) for t in range(8)] == [float((labels.frame == t).sum()) for t in range(8)]


def test_forecast_adapter_reads_the_lane_and_obstacle_layouts(small_dataset):
    from bevapps.forecasting.data import scene_from_kitti
    from layout.train import read_layout_file

    scene = scene_from_kitti(KittiTracking(small_dataset), "0000")
    for kind in ("road", "lane", "obstacles"):
        layer = getattr(scene, kind)
        assert layer is not None and layer.shape == (12, 128, 128)
        np.testing.assert_array_equal(layer[3] > 0.5, read_layout_file(small_dataset / "bev" / kind / "0000_000003.png"))
