"""Forecasting windows: counts on real KITTI, ego compensation, gaps, occlusion, bad input."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bevapps.forecasting.data import load_forecast_data_config, make_windows, scene_from_kitti
from bevapps.kitti import KittiTracking
from forecast.inputs.dataset import (
    ForecastSample,
    ForecastWindows,
    SceneSequence,
    WindowConfig,
    WindowSpec,
    build_sample,
    collate_samples,
    find_windows,
    window_for,
)
from bevcore.errors import BevappsError
from forecast.inputs.adapter import AdapterConfig
from layout import BevGrid, Layout
from layout.raster import rasterise_boxes
from tracking.types import Detections



REPO = Path(__file__).resolve().parents[2]


def count_windows_from_label_file(path: Path, classes=("Car", "Van"), length=40, stride=10) -> int:
    """Independent count: parse label_02 by hand; a track's frames whose ground point lies
    in x ∈ [−20, 20), z ∈ (0, 40] form runs of consecutive frames; a run of n frames gives
    (n − length) // stride + 1 windows when n ≥ length."""
    frames: dict[int, list[int]] = {}
    for line in path.read_text().splitlines():
        f = line.split()
        if len(f) < 17 or f[2] not in classes:
            continue
        x, z = float(f[13]), float(f[15])
        if -20 <= x < 20 and 0 < z <= 40:
            frames.setdefault(int(f[1]), []).append(int(f[0]))
    total = 0
    for fr in frames.values():
        fr = sorted(fr)
        run = 1
        for a, b in zip(fr, fr[1:] + [None]):
            if b == a + 1:
                run += 1
                continue
            if run >= length:
                total += (run - length) // stride + 1
            run = 1
    return total


@pytest.fixture(scope="module")
def sample_scene():
    return scene_from_kitti(KittiTracking(REPO / "bevapps" / "data" / "kitti_sample"), "0000")


def test_window_count_sample(sample_root, sample_scene):
    w = find_windows(sample_scene)
    expected = count_windows_from_label_file(sample_root / "label_02" / "0000.txt")
    assert len(w) == expected == 17
    assert all(len(x.frames) == 40 and x.history_frames == 10 for x in w)
    w1 = find_windows(sample_scene, WindowConfig(stride_frames=1))
    assert len(w1) == count_windows_from_label_file(sample_root / "label_02" / "0000.txt", stride=1)


def test_window_count_shared_0004(shared_root):
    scene = scene_from_kitti(KittiTracking(shared_root), "0004", poses=False)
    assert len(find_windows(scene)) == count_windows_from_label_file(shared_root / "label_02" / "0004.txt")


@pytest.mark.slow
def test_window_count_shared_all(shared_root):
    ds = KittiTracking(shared_root)
    total = 0
    for seq in [f"{i:04d}" for i in range(11)]:
        n = len(find_windows(scene_from_kitti(ds, seq, poses=False)))
        assert n == count_windows_from_label_file(shared_root / "label_02" / f"{seq}.txt"), seq
        total += n
    assert total == 205


def test_sample_contents(sample_scene):
    w = find_windows(sample_scene)[0]
    s = build_sample(sample_scene, w)
    assert s.inputs.shape == (10, 5, 128, 128) and s.future_heatmaps.shape == (30, 128, 128)
    assert s.future_context is None and s.ego_compensated and s.horizon_s == pytest.approx(3.0)
    # the observed target channel peaks at the target's centre (in the last observed frame's coordinates)
    for t in range(10):
        peak = np.unravel_index(s.inputs[t, 0].argmax(), (128, 128))
        assert tuple(BevGrid().metres_to_cells(s.history_xz_m[t])) == peak
    # the loss target peaks at the true future centre
    for t in np.flatnonzero(s.future_in_grid):
        assert tuple(BevGrid().metres_to_cells(s.future_xz_m[t])) == np.unravel_index(
            s.future_heatmaps[t].argmax(), (128, 128)
        )
    per_frame = build_sample(sample_scene, w, AdapterConfig(context="per-frame"))
    assert per_frame.future_context.shape == (30, 4, 128, 128)
    np.testing.assert_array_equal(per_frame.inputs, s.inputs)
    batch = collate_samples([s, build_sample(sample_scene, find_windows(sample_scene)[1])])
    assert tuple(batch["inputs"].shape) == (2, 10, 5, 128, 128) and "future_context" not in batch


def test_ego_compensation_keeps_a_parked_car_still(sample_scene):
    """Sequence 0000, track 3: a van parked on the roadside while the ego drives past it."""
    w = window_for(sample_scene, 3, 47)
    on = build_sample(sample_scene, w, AdapterConfig(ego_compensation=True))
    off = build_sample(sample_scene, w, AdapterConfig(ego_compensation=False))
    xz_on = np.concatenate([on.history_xz_m, on.future_xz_m])
    xz_off = np.concatenate([off.history_xz_m, off.future_xz_m])
    assert np.ptp(xz_off[:, 1]) > 10  # in each frame's own camera frame it comes 10+ m closer
    # in the last observed frame it stays put (within label noise and ORB-SLAM3 drift)
    assert np.ptp(xz_on, axis=0).max() < 1.0
    assert np.ptp(xz_on, axis=0).max() < 0.1 * np.ptp(xz_off, axis=0).max()
    # its heatmap peak in the observed channels does not move by more than a cell
    peaks = np.array([np.unravel_index(on.inputs[t, 0].argmax(), (128, 128)) for t in range(10)])
    assert np.ptp(peaks, axis=0).max() <= 1
    peaks_off = np.array([np.unravel_index(off.inputs[t, 0].argmax(), (128, 128)) for t in range(10)])
    assert np.ptp(peaks_off[:, 0]) > 5
    # the last observed frame is the same either way
    np.testing.assert_allclose(on.inputs[-1], off.inputs[-1], atol=1e-5)


def synthetic_scene(missing_frame=None, hidden_frame=None, n=45, poses=True):
    """A car driving straight ahead at 5 m/s (0.5 m per frame) on an empty road."""
    grid = BevGrid()
    layouts, dets = [], []
    for t in range(n):
        xz = np.array([[1.0, 5.1 + 0.5 * t]])
        r = rasterise_boxes(xz, np.array([[4.0, 2.0]]), np.array([-np.pi / 2]), grid)
        layouts.append(Layout(road=np.zeros(grid.shape, np.float32), vehicle=r.occupancy, grid=grid, frame=t))
        d = Detections(
            centre_xz_m=xz,
            size_lw_m=np.array([[4.0, 2.0]]),
            yaw_rad=np.array([-np.pi / 2]),
            score=np.ones(1),
            area_m2=np.full(1, 8.0),
            label_image=r.label_image,
            grid=grid,
            frame=t,
            track_id=np.array([1]),
        )
        if t == missing_frame:
            d = d[np.zeros(1, bool)]
        dets.append(d)
    scene = SceneSequence.from_layouts(
        "synth", layouts, dets, np.tile(np.eye(4), (n, 1, 1)) if poses else None
    )
    if hidden_frame is not None:
        label = scene.obs_label.copy()
        label[scene.obs_frame == hidden_frame] = 0
        scene = replace(scene, obs_label=label)
    return scene


def test_gap_is_bridged_and_flagged():
    scene = synthetic_scene(missing_frame=20)
    assert find_windows(scene, WindowConfig(stride_frames=1)) == []
    w = find_windows(scene, WindowConfig(stride_frames=1, max_gap_frames=1))
    assert len(w) == 6
    first = w[0]
    assert first.predicted.tolist() == [f == 20 for f in first.frames]
    np.testing.assert_allclose(first.centre_xz_m[20], [1.0, 15.1])  # halfway between frames 19 and 21
    s = build_sample(scene, first)
    assert s.predicted[20] and not s.predicted[:20].any()
    with pytest.raises(BevappsError, match="sequence synth frame 20: target id 1 is not present"):
        window_for(scene, 1, 0, WindowConfig())


def test_hidden_blob_uses_the_position_and_says_so():
    scene = synthetic_scene(hidden_frame=5)
    w = window_for(scene, 1, 0)
    assert w.blob_missing.tolist() == [f == 5 for f in range(40)]
    s = build_sample(scene, w)
    assert s.blob_missing[5]
    assert np.unravel_index(s.inputs[5, 0].argmax(), (128, 128)) == tuple(
        BevGrid().metres_to_cells([1.0, 7.6])
    )
    # with the blob unknown nothing is removed from the vehicles channel at that frame
    assert s.inputs[5, 4].sum() > 50 and s.inputs[4, 4].sum() == 0


def test_bad_windows():
    scene = synthetic_scene()
    with pytest.raises(BevappsError, match="target id 8 does not occur"):
        window_for(scene, 8, 0)
    with pytest.raises(BevappsError, match="frame 10 id 1: the window needs frames up to 49"):
        window_for(scene, 1, 10)
    w = window_for(scene, 1, 0)
    with pytest.raises(BevappsError, match="shorter than 10 observed"):
        replace(
            w,
            frames=w.frames[:10],
            centre_xz_m=w.centre_xz_m[:10],
            size_lw_m=w.size_lw_m[:10],
            yaw_rad=w.yaw_rad[:10],
            label=w.label[:10],
            predicted=w.predicted[:10],
            blob_missing=w.blob_missing[:10],
        )
    s = build_sample(scene, w)
    bad = s.future_heatmaps.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(BevappsError, match="sequence synth frame 0 id 1: future_heatmaps contains NaN"):
        replace(s, future_heatmaps=bad)
    no_poses = synthetic_scene(poses=False)
    with pytest.raises(
        BevappsError, match="sequence synth: ego_compensation is on but the sequence has no poses"
    ):
        build_sample(no_poses, window_for(no_poses, 1, 0))
    assert isinstance(
        build_sample(no_poses, window_for(no_poses, 1, 0), AdapterConfig(ego_compensation=False)),
        ForecastSample,
    )
    with pytest.raises(BevappsError, match="windows.stride_frames must be a positive integer"):
        WindowConfig(stride_frames=0)


def test_grid_mismatch_between_layouts_and_tracks():
    grid, other = BevGrid(), BevGrid(64, 40.0)
    with pytest.raises(BevappsError, match="sequence s frame 0: grid mismatch"):
        SceneSequence.from_layouts("s", [Layout.empty(grid)], [Detections.empty(other)])


def test_make_windows_and_config(sample_root, tmp_path):
    adapter, windows = load_forecast_data_config(REPO / "configs" / "forecast.toml")
    assert adapter == AdapterConfig() and windows == WindowConfig()
    ds = make_windows(KittiTracking(sample_root), ["0000", "0006"], adapter, windows)
    assert isinstance(ds, ForecastWindows) and len(ds) == 18
    assert ds[17].sequence == "0006"
    bad = tmp_path / "f.toml"
    bad.write_text('[adapter]\ngrid = "native"\nsigma = 2.0\n')
    with pytest.raises(BevappsError, match="adapter.sigma"):
        load_forecast_data_config(bad)


def test_windows_from_tracker_results(sample_root, tmp_path):
    """``bevapps track`` output (KITTI results files) works as a track source."""
    from bevapps.kitti import write_results

    ds = KittiTracking(sample_root)
    labels = ds.labels("0000")
    cars = labels[np.isin(labels.type, ["Car", "Van"])]
    write_results(tmp_path / "0000.txt", cars)
    scene = scene_from_kitti(ds, "0000", source="results", results_dir=tmp_path)
    assert len(find_windows(scene)) == 17
    with pytest.raises(BevappsError, match="results file not found"):
        scene_from_kitti(ds, "0006", source="results", results_dir=tmp_path)


def test_window_spec_is_cheap_metadata(sample_scene):
    w = find_windows(sample_scene)[0]
    assert isinstance(w, WindowSpec) and w.last_observed_frame == w.start_frame + 9


def test_road_layouts_are_read_when_the_root_has_them(sample_root, tmp_path):
    """A root with ``bev/road/NNNN_FFFFFF.png`` (what ``bevapps synth`` writes) fills the road channel."""
    import shutil

    from PIL import Image

    root = tmp_path / "root"
    shutil.copytree(sample_root, root)
    (root / "bev" / "road").mkdir(parents=True)
    strip = np.zeros((128, 128), np.uint8)
    strip[:, 56:72] = 255
    for f in range(154):
        Image.fromarray(strip).save(root / "bev" / "road" / f"0000_{f:06d}.png")
    ds = KittiTracking(root)
    scene = scene_from_kitti(ds, "0000")
    assert scene.road.shape == (154, 128, 128) and scene.road[:, 0, 60].min() == 1.0
    s = build_sample(scene, find_windows(scene)[0], AdapterConfig(ego_compensation=False))
    np.testing.assert_array_equal(s.inputs[:, 3], np.repeat(strip[None] / 255.0, 10, 0))
    assert not scene_from_kitti(ds, "0000", road=None).road.any()
    assert not scene_from_kitti(ds, "0006").road.any()  # no road files for 0006: zeros
    (root / "bev" / "road" / "0000_000077.png").unlink()
    with pytest.raises(BevappsError, match="0000_000077.png: road layout of frame 77 missing"):
        scene_from_kitti(ds, "0000")
