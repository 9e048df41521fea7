"""Tracking on real KITTI: golden metric tables (bundled sample, and all shared sequences),
the noise model's levels, the configuration file and the track / eval-track commands."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from bevapps.cli import main
from bevapps.evaluation import evaluate_sequences
from bevapps.kitti import KittiTracking, read_labels
from bevapps.sources import RasterConfig, rasterise_sequence
from bevapps.tracking_run import RUN_PRESETS, default_preset, load_track_config, track_sequence
from bevcore.errors import InputFormatError
from layout.grid import BevGrid
from layout.noise import NOISE_LEVELS, degrade_occupancy, noise_level, vehicle_iou
from tests.conftest import REPO

# (source, noise level, preset) → overall MOTA, IDF1, mean L2 (m) on the bundled sample
# (sequences 0000 and 0006, all frames); `bevapps eval-track` protocol.
GOLDEN_SAMPLE = [
    ("labels", "none", "paper", 0.9044, 0.9544, 0.0624),
    ("labels", "none", "default", 0.9947, 0.9973, 0.0530),
    ("labels", "iou50", "paper", 0.4708, 0.3537, 0.5182),
    ("labels", "iou50", "default", 0.8018, 0.8891, 0.5192),
    ("labels", "iou30", "paper", 0.1451, 0.2077, 0.8712),
    ("labels", "iou30", "default", 0.4779, 0.5038, 0.8361),
    ("detections", "none", "paper", 0.7788, 0.8405, 0.1197),
    ("detections", "none", "default", 0.9027, 0.9510, 0.1112),
]


@pytest.fixture(scope="module")
def sample(sample_root):
    return KittiTracking(sample_root)


def _overall(dataset, source, preset, noise="none", seqs=None):
    config = RUN_PRESETS[preset]
    level = None if noise == "none" else noise_level(noise)
    results = {s: track_sequence(dataset, s, source, config, noise=level).results for s in seqs or dataset.sequences()}
    return evaluate_sequences(dataset, results)["overall"]


@pytest.mark.parametrize("source, noise, preset, mota, idf1, l2", GOLDEN_SAMPLE)
def test_golden_sample_table(sample, source, noise, preset, mota, idf1, l2):
    m = _overall(sample, source, preset, noise)
    # noise-free rows are deterministic; noisy ones may move with numpy's random streams
    tol = 0.002 if noise == "none" else 0.03
    assert m["MOTA"] == pytest.approx(mota, abs=tol)
    assert m["IDF1"] == pytest.approx(idf1, abs=tol)
    assert m["mean_l2_m"] == pytest.approx(l2, abs=tol if noise == "none" else 0.05)


def test_noise_levels_reach_their_iou(sample):
    grid = BevGrid()
    r = [rasterise_sequence(sample, s, "labels", grid, RasterConfig()) for s in sample.sequences()]
    truth = np.concatenate([x.vehicle for x in r])
    for name, target in (("iou50", 0.5), ("iou30", 0.3)):
        rng = np.random.default_rng(0)
        noisy = np.concatenate([degrade_occupancy(x.vehicle, x.label_image, grid, NOISE_LEVELS[name], rng) for x in r])
        assert noisy.dtype == np.float32 and 0 <= noisy.min() and noisy.max() <= 1
        assert vehicle_iou(noisy, truth)[0] == pytest.approx(target, abs=0.06)
        again = degrade_occupancy(r[0].vehicle, r[0].label_image, grid, NOISE_LEVELS[name], np.random.default_rng(0))
        np.testing.assert_array_equal(again, noisy[: r[0].num_frames])  # seeded: reproducible


# (source, preset) → overall MOTA, IDF1, mean L2 (m) on the shared sequences 0000–0010 and on
# the four held out when the default preset's thresholds were chosen (0001, 0006, 0008, 0010,
# AB3DMOT's validation sequences); docs/tracking.md holds the full tables.
HELD_OUT = ["0001", "0006", "0008", "0010"]
GOLDEN_SHARED = [
    ("labels", "paper", (0.9546, 0.9671, 0.078), (0.9562, 0.9590, 0.081)),
    ("labels", "default", (0.9952, 0.9976, 0.065), (0.9975, 0.9987, 0.069)),
    ("detections", "paper", (0.8368, 0.8810, 0.142), (0.8263, 0.8688, 0.149)),
    ("detections", "default", (0.9113, 0.9504, 0.137), (0.9152, 0.9446, 0.144)),
]


@pytest.mark.slow
@pytest.mark.parametrize("source, preset, overall, held_out", GOLDEN_SHARED,
                         ids=[f"{s}-{p}" for s, p, *_ in GOLDEN_SHARED])
def test_golden_shared_table(shared_root, source, preset, overall, held_out):
    dataset = KittiTracking(shared_root)
    config = RUN_PRESETS[preset]
    results = {s: track_sequence(dataset, s, source, config).results for s in dataset.sequences()}
    for seqs, (mota, idf1, l2) in ((dataset.sequences(), overall), (HELD_OUT, held_out)):
        m = evaluate_sequences(dataset, {s: results[s] for s in seqs})["overall"]
        assert (m["MOTA"], m["IDF1"], m["mean_l2_m"]) == pytest.approx((mota, idf1, l2), abs=0.002)
    if preset == "default":  # the accuracy targets, all met
        m = evaluate_sequences(dataset, results)["overall"]
        h = evaluate_sequences(dataset, {s: results[s] for s in HELD_OUT})["overall"]
        if source == "labels":
            assert m["MOTA"] >= 0.99 and m["IDF1"] >= 0.99 and m["mean_l2_m"] <= 0.07
            assert h["MOTA"] >= 0.99 and h["IDF1"] >= 0.99 and h["mean_l2_m"] <= 0.07
        else:
            assert m["MOTA"] >= 0.91 and m["IDF1"] >= 0.94 and h["MOTA"] >= 0.91 and h["IDF1"] >= 0.94


def test_config_file_and_presets(tmp_path):
    shipped = load_track_config(REPO / "configs" / "tracking.toml")
    assert shipped == RUN_PRESETS["default"]  # the file documents the default preset's values
    assert load_track_config(preset="paper") == RUN_PRESETS["paper"]
    f = tmp_path / "t.toml"
    f.write_text('preset = "paper"\n[tracker]\nmax_age = 4\n[tracker.blobs]\nsplit = "size-prior"\n')
    cfg = load_track_config(f)
    assert cfg.tracker.max_age == 4 and cfg.tracker.blobs.split == "size-prior"
    assert cfg.tracker.association == "greedy-iou"
    for text, message in (
        ("[tracker]\nsigma_iuo = 0.3\n", "unknown key.*tracker.sigma_iuo"),
        ("[tracker.blobs]\nthreshold = 'high'\n", "must be a number"),
        ('preset = "fast"\n', "unknown preset"),
        ("[tracker]\nassociation = 'sort'\n", "unknown association"),
        ("[smoothing]\nenabled = true\nmeasurement_noise_m = 0\n", "must be positive"),
        ("[smoothing]\nenabeld = true\n", "unknown key.*smoothing.enabeld"),
    ):
        f.write_text(text)
        with pytest.raises(InputFormatError, match=message) as err:
            load_track_config(f)
        assert str(f) in str(err.value)


def test_network_layouts_start_from_the_monolayout_preset(tmp_path):
    assert default_preset("monolayout") == "monolayout"
    assert default_preset("labels") == default_preset("detections") == "default"
    net = load_track_config(fallback="monolayout")
    assert net == RUN_PRESETS["monolayout"]
    assert load_track_config(REPO / "configs" / "tracking_monolayout.toml") == net  # the file writes it out
    assert net.tracker.blobs.threshold == 0.8 and net.tracker.sigma_h == 0.9 and not net.tracker.reidentify
    # only those three differ from the default preset
    base = RUN_PRESETS["default"]
    assert dataclasses.replace(net.tracker, sigma_h=base.tracker.sigma_h, reidentify=base.tracker.reidentify,
                               blobs=dataclasses.replace(net.tracker.blobs, threshold=base.tracker.blobs.threshold)) \
        == base.tracker
    # a named preset, or the file's own, wins over the fallback
    assert load_track_config(preset="default", fallback="monolayout") == base
    f = tmp_path / "t.toml"
    f.write_text('preset = "paper"\n')
    assert load_track_config(f, fallback="monolayout") == RUN_PRESETS["paper"]


def test_track_and_eval_track_commands(tmp_path, sample_root, capsys):
    out = tmp_path / "tracks"
    assert main(["track", "--kitti-root", str(sample_root), "--seq", "0", "--source", "labels", "--out", str(out),
                 "--quiet"]) == 0
    assert "frames/s" in capsys.readouterr().out
    results = read_labels(out / "0000.txt")
    assert len(results) > 0 and set(results.type.tolist()) <= {"Car", "Van", "Truck"}
    assert (results.type == "Car").mean() > 0.6  # 0000 holds 9 cars and 3 vans
    np.testing.assert_allclose(results.location_xyz_m[:, 1], 1.65)
    np.testing.assert_allclose(results.size_hwl_m[:, 0], 1.5)
    assert (results.alpha_rad == -10).all() and (results.bbox_xyxy_px == -1).all()
    metrics_file = tmp_path / "m.json"
    assert main(["eval-track", "--kitti-root", str(sample_root), "--results", str(out), "--json", str(metrics_file)]) == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if "MOTA" in line).split()
    assert header[:9] == ["seq", "MOTA", "MOTP[m]", "IDF1", "HOTA", "DetA", "AssA", "LocA", "IDSW"]
    assert "0000" in text
    metrics = json.loads(metrics_file.read_text())
    assert metrics["0000"]["MOTA"] > 0.95
    assert 0.9 < metrics["0000"]["HOTA"] <= 1 and 0.9 < metrics["0000"]["LocA"] <= 1
    assert metrics["0000"]["HOTA"] == pytest.approx((metrics["0000"]["DetA"] * metrics["0000"]["AssA"]) ** 0.5,
                                                    abs=0.01)  # HOTA = mean of √(DetA_α · AssA_α): close to √ of means
    # a sequence without results is a clear error naming the folder
    assert main(["eval-track", "--kitti-root", str(sample_root), "--results", str(out), "--seq", "6"]) == 2
    assert "no results for sequence(s) 0006" in capsys.readouterr().err


def test_eval_track_scores_a_class_the_devkit_way(tmp_path, sample_root, capsys):
    """Predictions typed as another class are neither TP nor FP unless they match the
    scored class: retyping every prediction Van leaves the Car scores' true positives, and
    removes the false positives; --classes Van scores the vans; the confusion counts boxes."""
    out = tmp_path / "t"
    assert main(["track", "--kitti-root", str(sample_root), "--seq", "0", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval-track", "--kitti-root", str(sample_root), "--results", str(out), "--classes", "Car", "Van",
                 "--json", str(tmp_path / "m.json")]) == 0
    text = capsys.readouterr().out
    assert "class Car" in text and "class Van" in text and "label \\ type" in text
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["overall"] == m["classes"]["Car"]["overall"]
    confusion = m["class_confusion"]
    assert sum(confusion["Car"].values()) == sum(1 for line in open(
        sample_root / "label_02" / "0000.txt") if line.split()[2] == "Car")  # every car box once
    assert confusion["Car"]["Car"] > 200 and confusion["Van"]["Van"] > 0 and confusion["Truck"]["Truck"] == 0
    # every prediction retyped Van: on class Car the matches stay, the false positives go
    retyped = tmp_path / "v"
    retyped.mkdir()
    (retyped / "0000.txt").write_text("".join(
        " ".join(f[:2] + ["Van"] + f[3:]) + "\n" for f in (line.split() for line in open(out / "0000.txt"))))
    assert main(["eval-track", "--kitti-root", str(sample_root), "--results", str(retyped), "--json",
                 str(tmp_path / "v.json")]) == 0
    v = json.loads((tmp_path / "v.json").read_text())["overall"]
    car = m["classes"]["Car"]["overall"]
    assert v["FP"] == 0 and v["matches"] + v["IDSW"] >= car["matches"] + car["IDSW"] - 2
    with pytest.raises(SystemExit):
        main(["eval-track", "--kitti-root", str(sample_root), "--results", str(out), "--classes", "Bus"])
    assert "invalid choice: 'Bus'" in capsys.readouterr().err


def test_smoothing_of_written_tracks_follows_the_world_frame():
    """A parked car passed by a camera that drives 1 m per frame while it turns: noisy blobs
    (seeded) around its true footprint, whose camera-frame path curves. With the monolayout
    preset's smoothing and the poses, the written centres lie far closer to the truth than the
    blobs', and closer than smoothing in the camera frame (no poses); the rows stay the same."""
    from bevapps.tracking_run import tracks_to_kitti
    from layout.raster import rasterise_boxes
    from tracking.blobs import extract_blobs
    from tracking.tracker import BlobTracker

    rng = np.random.default_rng(5)
    grid, n = BevGrid(), 14
    poses = np.tile(np.eye(4), (n, 1, 1))
    heading = 0.04 * np.arange(n)  # frame0_T_cam: turning right by 0.04 rad per frame ...
    poses[:, 0, 0] = poses[:, 2, 2] = np.cos(heading)
    poses[:, 0, 2], poses[:, 2, 0] = np.sin(heading), -np.sin(heading)
    poses[1:, 0, 3] = np.cumsum(np.sin(heading[:-1]))  # ... and 1 m forward
    poses[1:, 2, 3] = np.cumsum(np.cos(heading[:-1]))
    parked = np.array([6.0, 1.65, 30.0])  # world (frame 0) position of the car, on the road
    truth = np.einsum("nji,nj->ni", poses[:, :3, :3], parked - poses[:, :3, 3])[:, [0, 2]]
    on = RUN_PRESETS["monolayout"]
    assert on.smoothing.enabled and not RUN_PRESETS["default"].smoothing.enabled
    off = dataclasses.replace(on, smoothing=dataclasses.replace(on.smoothing, enabled=False))
    tracker = BlobTracker(on.tracker, grid)
    for t in range(n):
        centre = truth[t:t + 1] + rng.normal(0, 0.35, (1, 2))
        occ = rasterise_boxes(centre, np.array([[4.2, 1.8]]), np.array([-heading[t]]), grid,
                              values=np.ones(1)).occupancy
        cur_T_prev = None if t == 0 else np.linalg.inv(poses[t]) @ poses[t - 1]
        tracker.update(extract_blobs(occ, grid, on.tracker.blobs, frame=t), cur_T_prev)
    raw, smoothed = tracks_to_kitti(tracker, off, poses), tracks_to_kitti(tracker, on, poses)
    np.testing.assert_array_equal(raw.frame, smoothed.frame)
    assert len(raw) == n
    err = lambda r: np.linalg.norm(r.centre_xz_m - truth[r.frame], axis=1).mean()  # noqa: E731
    assert err(smoothed) < 0.5 * err(raw)
    assert err(smoothed) < 0.6 * err(tracks_to_kitti(tracker, on, None))


def test_final_confirmation_drops_tracks_that_end_below_sigma_h():
    """Two high-score frames confirm a track; ten low-score ones then extend it (second
    pass) and pull its mean below sigma_h: the offline results leave it out, unless
    final_confirmation is off."""
    from bevapps.tracking_run import TrackRunConfig, tracks_to_kitti
    from layout.raster import rasterise_boxes
    from tracking.blobs import extract_blobs
    from tracking.tracker import BlobTracker, TrackerConfig

    grid = BevGrid()
    config = TrackerConfig(sigma_high=0.8, sigma_h=0.8, min_hits=2, max_age=2)
    tracker = BlobTracker(config, grid)
    for t, v in enumerate([0.95, 0.95] + [0.6] * 10):
        occ = rasterise_boxes(np.array([[0.0, 20.0]]), np.array([[4.2, 1.8]]), np.array([0.0]), grid,
                              values=np.array([v])).occupancy
        tracker.update(extract_blobs(occ, grid, config.blobs, frame=t))
    assert [t.track_id for t in tracker.confirmed_tracks()] == [1]
    assert len(tracks_to_kitti(tracker, TrackRunConfig(tracker=config, final_confirmation=False))) == 12
    assert len(tracks_to_kitti(tracker, TrackRunConfig(tracker=config, final_confirmation=True))) == 0


def test_bench_tracking_runs(sample_root, capsys, tmp_path):
    assert main(["bench", "tracking", "--kitti-root", str(sample_root), "--seq", "0", "--repeat", "1",
                 "--json", str(tmp_path / "b.json")]) == 0
    rows = json.loads((tmp_path / "b.json").read_text())
    assert [r["frames"] for r in rows] == [154] * 5
    assert all(r["frames_per_s"] > 0 for r in rows)
    assert "default preset / blobs only:" in capsys.readouterr().out


def test_track_rrd_replay_matches_the_results(tmp_path, sample_root, capsys):
    """The replay's track centres are the tracker's: every box logged at a frame is a line
    of the results file at that frame (the file also holds back-filled tentative frames),
    except that the file completes blobs cut by the grid's border with the track's own size
    (those lie at the border and move by less than half a vehicle)."""
    from bevapps.viz import read_component

    out, rrd = tmp_path / "t", tmp_path / "t.rrd"
    assert main(["track", "--kitti-root", str(sample_root), "--seq", "0", "--out", str(out), "--quiet",
                 "--rrd", str(rrd)]) == 0
    results = read_labels(out / "0000.txt")
    logged = read_component(rrd, "world/tracks", "Points2D:positions")
    assert len(logged) == 154
    grid = BevGrid()
    checked = refined = 0
    for frame, points in logged.items():
        if points is None or len(points) == 0:
            continue
        expected = grid.metres_to_continuous(results[results.frame == frame].centre_xz_m)[:, ::-1]  # (col, row)
        points = np.asarray(points)
        d = np.abs(points[:, None, :] - expected[None, :, :]).max(axis=2).min(axis=1)
        at_border = ((points < 10) | (points > grid.size - 10)).any(axis=1)  # within 3.1 m of it
        assert ((d < 1e-3) | (at_border & (d < 2.1 / grid.res_m))).all()
        checked += len(points)
        refined += int((d >= 1e-3).sum())
    assert checked > 300 and refined < 0.1 * checked


def test_track_source_monolayout_runs_the_network_on_image_02(tmp_path, sample_root, capsys):
    import shutil

    import torch
    from PIL import Image

    from layout.network.monolayout import monolayout_vehicle

    root = tmp_path / "kitti"
    for sub in ("calib", "label_02", "ego_pose_orbslam3"):
        (root / sub).mkdir(parents=True)
        for f in (sample_root / sub).glob("0000.txt"):
            shutil.copy(f, root / sub / f.name)
    images = root / "image_02" / "0000"
    images.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(6):
        Image.fromarray(rng.integers(0, 255, (64, 200, 3), dtype=np.uint8)).save(images / f"{i:06d}.png")
    (images / "000006.png").write_bytes(b"not a png")  # one unreadable frame: skipped, not fatal
    torch.manual_seed(0)
    model = monolayout_vehicle(128)
    with torch.no_grad():  # bias the vehicle decoder to "occupied" so that blobs exist
        last = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)][-1]
        last.bias[:] = torch.tensor([-5.0, 5.0])
    weights = model.save(tmp_path / "m.pt")
    out = tmp_path / "out"
    with pytest.warns(UserWarning, match="000006.png"):
        assert main(["track", "--kitti-root", str(root), "--source", "monolayout", "--weights", str(weights),
                     "--out", str(out), "--quiet", "--preset", "paper"]) == 0
    assert "0000: 7 frames" in capsys.readouterr().out
    assert (out / "0000.txt").is_file()
    assert main(["track", "--kitti-root", str(root), "--source", "labels", "--weights", str(weights),
                 "--out", str(out)]) == 2
    assert "only used with --source monolayout" in capsys.readouterr().err


def test_eval_track_rrd_holds_per_frame_events(tmp_path, sample_root, capsys):
    from bevapps.viz import read_component

    out, rrd = tmp_path / "t", tmp_path / "e.rrd"
    assert main(["track", "--kitti-root", str(sample_root), "--source", "detections", "--out", str(out),
                 "--quiet"]) == 0
    assert main(["eval-track", "--kitti-root", str(sample_root), "--results", str(out), "--rrd", str(rrd),
                 "--json", str(tmp_path / "m.json")]) == 0
    metrics = json.loads((tmp_path / "m.json").read_text())["overall"]
    fp = read_component(rrd, "metrics/eval/false_positives", "Scalars:scalars")
    misses = read_component(rrd, "metrics/eval/misses", "Scalars:scalars")
    assert len(fp) == 154 + 270
    assert sum(float(np.sum(v)) for v in fp.values()) == metrics["FP"]
    assert sum(float(np.sum(v)) for v in misses.values()) == metrics["FN"]


def test_refine_edge_centres_by_hand():
    """Track 1 is seen whole (5.0 m × 1.9 m along z) and then cut by the far edge and by a
    side edge; track 2 only cut. The cut centres move as a 5.0 m × 1.9 m vehicle's would."""
    from tracking.history import TrackHistory, refine_edge_centres

    n = 7
    shift, extent = np.zeros((n, 2)), np.zeros((n, 2))
    # frame 3: the far edge cuts it, 2.6 m visible; completion with a 4.2 m prior moved it +0.8 m
    shift[3], extent[3] = (0.0, 0.8), (0.0, 2.6)
    # frame 4: the left edge cuts it, 1.2 m visible, moved −0.3 m (hidden part towards −x)
    shift[4], extent[4] = (-0.3, 0.0), (-1.2, 0.0)
    # frame 5: cut, but 5.3 m visible: longer than the whole track, so no shift at all
    shift[5], extent[5] = (0.0, 0.0), (0.0, 5.3)
    # frame 3 of track 2 (never seen whole): unchanged
    shift[6], extent[6] = (0.0, 0.8), (0.0, 2.6)
    centre = np.array([[0.0, 30.0], [0.0, 31.0], [0.0, 32.0], [0.0, 38.0], [-18.0, 20.0], [0.0, 37.4], [5.0, 38.0]])
    size = np.array([[5.0, 1.9], [4.9, 1.9], [5.1, 1.9], [2.6, 1.9], [5.0, 1.2], [5.3, 1.9], [2.6, 1.8]])
    h = TrackHistory(frame=np.array([0, 1, 2, 3, 4, 5, 3]), track_id=np.array([1, 1, 1, 1, 1, 1, 2]),
                     centre_xz_m=centre, size_lw_m=size, yaw_rad=np.full(n, -np.pi / 2), score=np.ones(n),
                     confirmed_at=np.zeros(n, np.int64), class_id=np.zeros(n, np.int64), mean_score=np.ones(n),
                     edge_shift_m=shift, edge_extent_m=extent)
    out = refine_edge_centres(h)
    expected = centre.copy()
    expected[3, 1] = 38.0 - 0.8 + (5.0 - 2.6) / 2  # the visible part's centre + half the hidden length
    expected[4, 0] = -18.0 + 0.3 - (1.9 - 1.2) / 2  # the median whole width is 1.9 m
    np.testing.assert_allclose(out, expected, atol=1e-12)
    assert (h.centre_xz_m == centre).all()  # not modified in place


def test_offline_results_complete_a_cut_car_with_its_own_length():
    """A 5.2 m car drives into the far edge: seen whole first, then cut. Online, edge
    completion assumes 4.2 m; the offline results use the track's own length."""
    from layout.raster import rasterise_boxes
    from tracking.blobs import extract_blobs
    from tracking.tracker import BlobTracker
    from bevapps.tracking_run import tracks_to_kitti

    grid = BevGrid()
    config = RUN_PRESETS["default"]
    tracker = BlobTracker(config.tracker, grid)
    truth_z = 30.0 + 0.5 * np.arange(20)  # the car's front reaches z = 40 m at frame 15
    online = []
    for t, z in enumerate(truth_z):
        occ = rasterise_boxes(np.array([[2.0, z]]), np.array([[5.2, 1.8]]), np.array([-np.pi / 2]), grid,
                              values=np.ones(1)).occupancy
        tracked = tracker.update(extract_blobs(occ, grid, config.tracker.blobs, frame=t))
        online.append(tracked.centre_xz_m[0, 1] if len(tracked) else np.nan)
    results = tracks_to_kitti(tracker, config)
    offline = results.centre_xz_m[:, 1]
    cut = (truth_z + 2.6 > 40.0) & (truth_z <= 40.0)  # cut by the far edge, centre in the grid
    cut_frames = np.flatnonzero(cut)
    assert len(cut_frames) >= 4 and set(cut_frames) <= set(results.frame.tolist())
    off = offline[np.searchsorted(results.frame, cut_frames)]
    on = np.asarray(online)[cut_frames]
    assert np.abs(off - truth_z[cut]).max() < 0.25  # the track's own length
    assert np.abs(on - truth_z[cut]).mean() > 0.3  # the 4.2 m prior: half a metre short of 5.2 m, halved
