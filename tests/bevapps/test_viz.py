"""Rerun logging (bevapps.viz) and `bevapps replay`: .rrd files written, read back with
rerun.chunk.RrdReader (rerun-sdk 0.41), atomic writes, the lazy import, --serve on 127.0.0.1."""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bevapps.bench import bench_logging
from bevapps.cli import main
from bevapps.viz import (
    NullRecorder,
    Recorder,
    add_viz_args,
    plan_serve,
    read_component,
    rerun_binary,
    summarise_rrd,
    track_colours,
)
from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import rasterise_boxes
from tracking.types import Detections

GRID = BevGrid()
ZEROS = np.zeros(GRID.shape, np.float32)
FRAMES = 12
EXPECTED_ENTITIES = {
    "/world/camera/image",
    "/world/bev",
    "/world/bev/road",
    "/world/bev/vehicles",
    "/world/bev/detections",
    "/world/tracks",
    "/world/tracks/trails",
    "/world/forecast/7",
    "/world/forecast/7/modes",
    "/world/truth/7",
    "/metrics/live_tracks",
    "/log",
}


def _view_coords(grid: BevGrid, xz: np.ndarray) -> np.ndarray:
    """Expected (col, row) of (x, z) metres, from the grid's definition (docs/conventions.md)."""
    xz = np.asarray(xz, np.float64)
    col = (xz[:, 0] + grid.range_m / 2) / grid.res_m
    row = (grid.range_m - xz[:, 1]) / grid.res_m
    return np.stack([col, row], axis=1)


def _frame(rng: np.random.Generator, f: int, k: int = 3) -> tuple[np.ndarray, np.ndarray, Detections]:
    centre = np.stack([rng.uniform(-8, 8, k), rng.uniform(8, 35, k)], axis=1)
    size = np.tile([4.0, 1.8], (k, 1))
    yaw = rng.uniform(-np.pi, np.pi, k)
    r = rasterise_boxes(centre, size, yaw, grid=GRID)
    road = np.zeros(GRID.shape, np.float32)
    road[:, 40:90] = 0.8
    dets = Detections(centre_xz_m=centre, size_lw_m=size, yaw_rad=yaw, score=np.full(k, 0.9),
                      area_m2=np.full(k, 7.2), label_image=r.label_image.astype(np.int32), grid=GRID, frame=f,
                      track_id=np.array([7, 3, 12][:k], np.int64))
    return road, r.occupancy.astype(np.float32), dets


def _write_run(path: Path, frames: int = FRAMES, seed: int = 0) -> list[Detections]:
    rng = np.random.default_rng(seed)
    logged = []
    with Recorder.open(rrd=path, app_id="bevapps_test", grid=GRID) as rec:
        assert rec.enabled and isinstance(rec, Recorder)
        for f in range(frames):
            t = 0.1 * f
            road, vehicle, dets = _frame(rng, f)
            rec.log_image(f, t, rng.integers(0, 255, (24, 40, 3), dtype=np.uint8))
            rec.log_layout(f, t, road, vehicle, GRID)
            rec.log_detections(f, t, dets)
            rec.log_tracks(f, t, dets, {7: dets.centre_xz_m[:1].repeat(3, 0) + [[0, 0], [0, 1], [0, 2]],
                                        3: dets.centre_xz_m[1:2]})  # 1-point trail: skipped
            traj = dets.centre_xz_m[0] + np.stack([np.zeros(30), np.linspace(0.5, 15, 30)], axis=1)
            modes = (traj[None] + np.array([0.0, 1.0, -1.0])[:, None, None], np.array([0.6, 0.3, 0.1]))
            rec.log_forecast(f, t, 7, traj, modes=modes, truth_xz_m=traj + 0.3)
            rec.log_scalar("live_tracks", f, t, len(dets))
            rec.log_text(f"frame {f}", "INFO")
            logged.append(dets)
    return logged


@pytest.fixture(scope="module")
def run_rrd(tmp_path_factory) -> tuple[Path, list[Detections]]:
    path = tmp_path_factory.mktemp("viz") / "run.rrd"
    return path, _write_run(path)


def test_rrd_holds_entities_timelines_and_frames(run_rrd):
    path, _ = run_rrd
    s = summarise_rrd(path)
    assert set(s.entities) == EXPECTED_ENTITIES
    assert set(s.timelines) == {"frame", "time"}
    assert s.frames == FRAMES
    assert s.timelines["frame"] == (0, FRAMES - 1)
    assert s.timelines["time"] == pytest.approx((0.0, 0.1 * (FRAMES - 1)))
    assert s.blueprint and s.application_id == "bevapps_test"
    assert s.entities["/world/bev"].static
    # the road is the same on every frame: logged once, the viewer keeps showing it
    assert s.entities["/world/bev/road"].frames == {0}
    for ent in EXPECTED_ENTITIES - {"/world/bev", "/world/bev/road"}:
        assert s.entities[ent].frames == set(range(FRAMES)), ent
    tracks = s.entities["/world/tracks"].components
    assert {"LineStrips2D:strips", "LineStrips2D:labels", "Points2D:positions"} <= tracks
    assert s.bytes_per_frame < 50_000


def test_track_centres_labels_and_colours_read_back(run_rrd):
    path, logged = run_rrd
    centres = read_component(path, "world/tracks", "Points2D:positions")
    labels = read_component(path, "world/tracks", "LineStrips2D:labels")
    colours = read_component(path, "world/tracks", "Points2D:colors")
    assert sorted(centres) == list(range(FRAMES))
    for f, dets in enumerate(logged):
        np.testing.assert_allclose(centres[f], _view_coords(GRID, dets.centre_xz_m), atol=1e-4)
        assert labels[f] == ["7", "3", "12"]
        assert np.array_equal(colours[f], colours[0])  # stable colour per id
    assert len(set(colours[0].tolist())) == 3
    strips = read_component(path, "world/tracks", "LineStrips2D:strips")[0]
    assert strips.shape == (3, 5, 2)  # closed outlines
    expected = _view_coords(GRID, logged[0].centre_xz_m)
    np.testing.assert_allclose(strips[:, :4].mean(axis=1), expected, atol=1e-3)
    trails = read_component(path, "world/tracks/trails", "LineStrips2D:strips")[FRAMES - 1]
    assert trails.shape == (1, 3, 2)  # the 1-point trail of id 3 is skipped


def test_layout_and_forecast_values(run_rrd):
    path, _ = run_rrd
    road = read_component(path, "world/bev/road", "SegmentationImage:buffer")[0]
    img = road.astype(np.uint8).reshape(GRID.shape)
    assert set(np.unique(img).tolist()) == {0, 1} and img[:, 40:90].all() and not img[:, :40].any()
    veh = read_component(path, "world/bev/vehicles", "SegmentationImage:buffer")[3]
    assert set(np.unique(veh).tolist()) == {0, 2}
    fc = read_component(path, "world/forecast/7", "Points2D:positions")
    assert fc[0].shape == (30, 2)
    ctx = read_component(path, "world/bev", "AnnotationContext:context")
    assert list(ctx) == [-1]


def test_empty_frame_clears_boxes(tmp_path):
    path = tmp_path / "empty.rrd"
    with Recorder.open(rrd=path, app_id="t") as rec:
        rng = np.random.default_rng(1)
        _, _, dets = _frame(rng, 0)
        rec.log_detections(0, 0.0, dets)
        rec.log_detections(1, 0.1, Detections.empty(GRID, frame=1))
        rec.log_tracks(1, 0.1, Detections.empty(GRID, frame=1), {})
    strips = read_component(path, "world/bev/detections", "LineStrips2D:strips")
    assert len(strips[0]) == 3 and len(strips[1]) == 0
    assert len(read_component(path, "world/tracks", "Points2D:positions")[1]) == 0


def test_null_recorder_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rec = Recorder.open(app_id="t")
    assert isinstance(rec, NullRecorder) and not rec.enabled
    with rec:
        rec.log_layout(0, 0.0, np.zeros(GRID.shape, np.float32), np.zeros(GRID.shape, np.float32), GRID)
        rec.log_scalar("x", 0, 0.0, 1.0)
        rec.log_text("hi")
    assert list(tmp_path.iterdir()) == []


def test_import_without_options_does_not_import_rerun():
    code = (
        "import argparse, sys\n"
        "import bevapps.viz as viz\n"
        "assert 'rerun' not in sys.modules\n"
        "p = argparse.ArgumentParser(); viz.add_viz_args(p)\n"
        "rec = viz.Recorder.from_args(p.parse_args([]), 'bevapps_test')\n"
        "assert isinstance(rec, viz.NullRecorder)\n"
        "import numpy as np\n"
        "with rec: rec.log_scalar('a', 0, 0.0, 1.0); rec.log_text('x')\n"
        "bad = [m for m in sys.modules if m == 'rerun' or m.startswith(('rerun.', 'rerun_bindings'))]\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_error_inside_block_leaves_no_file(tmp_path):
    path = tmp_path / "fail.rrd"
    with pytest.raises(RuntimeError):
        with Recorder.open(rrd=path, app_id="t") as rec:
            rec.log_scalar("x", 0, 0.0, 1.0)
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_error_keeps_previous_file_intact(tmp_path):
    path = tmp_path / "run.rrd"
    _write_run(path, frames=3)
    before = path.read_bytes()
    with pytest.raises(ValueError):
        with Recorder.open(rrd=path, app_id="t") as rec:
            for f in range(5):
                rec.log_scalar("x", f, 0.1 * f, f)
            raise ValueError("boom")
    assert path.read_bytes() == before and summarise_rrd(path).frames == 3
    assert [p.name for p in tmp_path.iterdir()] == ["run.rrd"]


@pytest.mark.parametrize("exc", [KeyboardInterrupt, SystemExit, ValueError], ids=["ctrl-c", "sigterm", "error"])
def test_an_interrupt_keeps_the_earlier_replay_and_no_partial(tmp_path, exc):
    path = tmp_path / "run.rrd"
    with Recorder.open(rrd=path, app_id="t") as rec:
        for f in range(3):
            rec.log_scalar("x", f, 0.1 * f, f)
    before = path.read_bytes()
    with pytest.raises(exc):
        with Recorder.open(rrd=path, app_id="t") as rec:
            assert (tmp_path / ".run.rrd.lock").is_file()  # a second run on run.rrd is refused meanwhile
            for f in range(5):
                rec.log_scalar("x", f, 0.1 * f, f)
            raise exc
    assert path.read_bytes() == before and summarise_rrd(path).frames == 3
    assert [p.name for p in tmp_path.iterdir()] == ["run.rrd"]


@pytest.mark.parametrize(
    "name, match",
    [("blocker/run.rrd", "cannot write"), ("run.txt", "ending in .rrd"), ("folder.rrd", "is a folder")],
    ids=["parent-is-a-file", "wrong-suffix", "is-a-folder"],
)
def test_unwritable_rrd_fails_before_logging(tmp_path, name, match):
    (tmp_path / "blocker").write_text("x")
    (tmp_path / "folder.rrd").mkdir()
    with pytest.raises(BevappsError, match=match):
        Recorder.open(rrd=tmp_path / name, app_id="t")


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda r: r.log_layout(0, 0.0, np.zeros((64, 64), np.float32), ZEROS, GRID), "road"),
        (lambda r: r.log_text("x", "LOUD"), "log level"),
        (lambda r: r.log_scalar("a b", 0, 0.0, 1.0), "scalar name"),
        (lambda r: r.log_forecast(0, 0.0, 1, np.zeros((5, 3))), "trajectory_xz_m"),
        (lambda r: r.log_image(0, 0.0, np.zeros((4, 4, 3), np.float32)), "uint8"),
        (lambda r: r.log_scalar("a", -1, 0.0, 1.0), "frame"),
    ],
    ids=["layout-shape", "text-level", "scalar-name", "forecast-shape", "image-dtype", "negative-frame"],
)
def test_bad_arguments_raise_clear_errors(tmp_path, call, match):
    with Recorder.open(rrd=tmp_path / "x.rrd", app_id="t") as rec:
        with pytest.raises(BevappsError, match=match):
            call(rec)


def test_viz_args_and_serve_plan_are_localhost():
    p = argparse.ArgumentParser()
    add_viz_args(p)
    a = p.parse_args(["--rrd", "x.rrd", "--spawn", "--serve"])
    assert a.rrd == Path("x.rrd") and a.spawn and a.serve
    plan = plan_serve(web_port=19090, grpc_port=19876)
    assert plan.bind_ip == "127.0.0.1"
    assert plan.grpc_url == "rerun+http://127.0.0.1:19876/proxy"
    assert plan.viewer_url == "http://127.0.0.1:19090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A19876%2Fproxy"
    cmd = plan.web_command("rerun")
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and cmd[-1] == plan.grpc_url
    cmd = plan.web_command("rerun", "/x/run.rrd")
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and cmd[cmd.index("--port") + 1] == "19876"
    with pytest.raises(BevappsError, match="differ"):
        plan_serve(web_port=5000, grpc_port=5000)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> set[str]:
    """Local addresses listening on TCP ``port`` (Linux /proc/net/tcp{,6})."""
    found = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(name):
            continue
        for line in Path(name).read_text().splitlines()[1:]:
            parts = line.split()
            local, state = parts[1], parts[3]
            addr, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:
                found.add(addr)
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux") or rerun_binary() is None,
                    reason="needs Linux /proc/net/tcp and the rerun binary")
def test_serve_binds_localhost_only(tmp_path):
    web, grpc = _free_port(), _free_port()
    rec = Recorder.open(rrd=tmp_path / "s.rrd", serve=True, app_id="t", web_port=web, grpc_port=grpc,
                        keep_serving=False)
    try:
        rec.log_scalar("x", 0, 0.0, 1.0)
        assert rec.serve_plan is not None and rec.serve_plan.grpc_port == grpc
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (_listening(grpc) and _listening(web)):
            time.sleep(0.2)
        assert _listening(grpc) == {"0100007F"}  # 127.0.0.1, nothing else
        assert _listening(web) == {"0100007F"}
    finally:
        rec.close()
    assert summarise_rrd(tmp_path / "s.rrd").frames == 1
    time.sleep(0.2)
    assert not _listening(web)


def test_replay_headless_prints_summary(run_rrd, monkeypatch, capsys):
    path, _ = run_rrd
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "--serve" in out and f"rerun {path}" in out
    assert f"{FRAMES} frames" in out and "frame  0 .. 11" in out
    for ent in ("/world/tracks ", "/world/bev/road", "/metrics/live_tracks"):
        assert ent in out


def test_replay_errors_name_the_file(tmp_path, capsys):
    bad = tmp_path / "junk.rrd"
    bad.write_bytes(b"not an rrd")
    assert main(["replay", str(bad), "--summary"]) == 2
    assert str(bad) in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.rrd")]) == 2
    assert "missing.rrd" in capsys.readouterr().err


def test_bench_logging_figures():
    r = bench_logging(frames=10)
    assert r["frames"] == 10 and r["frames_per_s"] > 0 and 0 < r["bytes_per_frame"] < 50_000
    assert {"seconds", "ms_per_frame", "file_bytes", "cpu_seconds", "frames_per_cpu_s"} <= set(r)


def test_track_colours_stable_and_distinct():
    a = track_colours(np.arange(1, 11))
    assert a.dtype == np.uint8 and a.shape == (10, 3)
    assert np.array_equal(track_colours(np.array([5, 1])), a[[4, 0]])
    assert len({tuple(c) for c in a.tolist()}) == 10


def test_spawn_without_display_falls_back(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert isinstance(Recorder.open(spawn=True, app_id="t"), NullRecorder)
    assert "no display" in capsys.readouterr().err
    with Recorder.open(rrd=tmp_path / "s.rrd", spawn=True, app_id="t") as rec:  # the file is still written
        assert isinstance(rec, Recorder) and not rec.spawned
        rec.log_scalar("x", 0, 0.0, 1.0)
    assert summarise_rrd(tmp_path / "s.rrd").frames == 1


def test_spawn_viewer_that_fails_to_start_is_not_fatal(tmp_path, monkeypatch):
    from bevapps.viz import viewer

    monkeypatch.setattr(viewer, "can_spawn", lambda: True)
    monkeypatch.setattr(viewer, "spawn_viewer", lambda: None)
    assert isinstance(Recorder.open(spawn=True, app_id="t"), NullRecorder)


def test_probability_layout_and_raw_camera_image(tmp_path):
    path = tmp_path / "p.rrd"
    road = np.full(GRID.shape, 0.25, np.float32)
    with Recorder.open(rrd=path, app_id="t") as rec:
        rec.log_layout(0, 0.0, road, ZEROS, GRID, as_probability=True)
        rec.log_image(0, 0.0, np.zeros((8, 10), np.uint8), jpeg_quality=None)
        rec.log_image(1, 0.1, np.zeros((8, 10, 3), np.uint8))
    buf = read_component(path, "world/bev/road", "Image:buffer")[0]
    assert np.all(buf == 64)  # 0.25 * 255, as uint8
    assert read_component(path, "world/camera/image", "EncodedImage:media_type")[1] == ["image/jpeg"]
    assert read_component(path, "world/camera/image", "Image:buffer")[0].size == 8 * 10
