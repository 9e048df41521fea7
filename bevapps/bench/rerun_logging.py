"""Cost of Rerun logging (not a test): frames per second and bytes per frame of logging a typical
frame (:func:`bench_logging`, on a scene of cars driving forward built here), and the overhead of
an ``.rrd`` on the tracking pipeline (:func:`bench_logging_overhead`). Figures: docs/rerun.md.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bevapps.sequence_source import SequenceSource
from bevapps.viz import Recorder
from bevcore.constants import KITTI_FRAME_DT_S
from bevcore.errors import BevappsError
from layout.grid import BevGrid

__all__ = ["bench_logging", "bench_logging_overhead"]


def _moving_cars_scene(grid: BevGrid, vehicles: int, frames: int, seed: int) -> Iterator[tuple]:
    """A road band and ``vehicles`` cars driving forward: per frame (road, vehicle,
    Detections with track ids, trails)."""
    from layout.raster import rasterise_boxes
    from tracking.types import Detections

    rng = np.random.default_rng(seed)
    road = np.zeros(grid.shape, np.float32)
    centres = grid.cell_centres_m()
    road[np.abs(centres[..., 0]) < 6.0] = 0.9
    x0 = rng.uniform(-5, 5, vehicles)
    z0 = rng.uniform(5, 35, vehicles)
    speed = rng.uniform(-0.3, 0.3, vehicles)
    size = np.tile([4.0, 1.8], (vehicles, 1))
    yaw = np.full(vehicles, -np.pi / 2)
    history: dict[int, list[np.ndarray]] = {i + 1: [] for i in range(vehicles)}
    for f in range(frames):
        z = 2.5 + (z0 + speed * f - 2.5) % 35.0
        centre = np.stack([x0, z], axis=1)
        r = rasterise_boxes(centre, size, yaw, grid=grid)
        vehicle = r.occupancy.astype(np.float32)
        dets = Detections(centre_xz_m=centre, size_lw_m=size.copy(), yaw_rad=yaw.copy(),
                          score=np.full(vehicles, 0.9), area_m2=np.full(vehicles, 7.2),
                          label_image=r.label_image.astype(np.int32), grid=grid,
                          frame=f, track_id=np.arange(1, vehicles + 1, dtype=np.int64))
        for i in range(vehicles):
            history[i + 1] = (history[i + 1] + [centre[i]])[-20:]
        yield road, vehicle, dets, {k: np.array(v) for k, v in history.items()}


def bench_logging(frames: int = 300, grid: BevGrid | None = None, *, vehicles: int = 5, forecasts: int = 1,
                  seed: int = 0, path: str | Path | None = None) -> dict[str, float]:
    """Frames per second of logging a typical frame to an ``.rrd`` file.

    Each frame logs the layout (road + vehicles), ``vehicles`` detections and tracks with
    20-frame trails, ``forecasts`` 30-step forecasts (+ truth) and two scalars. The scene is
    built before the clock starts; the time includes closing (flush and rename).

    Args:
        frames: frames to log (>= 1), 0.1 s apart.
        grid: the BEV grid of the scene; default ``BevGrid()``.
        vehicles: cars in the scene.
        forecasts: forecasts logged per frame (at most one per car).
        seed: seed of the scene's random cars.
        path: where to write the ``.rrd``; default a temporary file, deleted afterwards.

    Returns:
        ``frames``, ``vehicles``, ``seconds`` (wall), ``log_seconds`` (before closing),
        ``frames_per_s``, ``ms_per_frame``, ``cpu_seconds`` (process CPU time, Rerun's writer
        threads included), ``frames_per_cpu_s``, ``file_bytes``, ``bytes_per_frame``; all floats.

    Raises:
        BevappsError: ``frames`` < 1.
    """
    grid = grid or BevGrid()
    if frames < 1:
        raise BevappsError(f"frames must be >= 1, got {frames}")
    scene = list(_moving_cars_scene(grid, vehicles, frames, seed))
    steps = np.linspace(0.5, 15.0, 30)
    with tempfile.TemporaryDirectory(prefix="viz_bench_") as tmpdir:
        out = Path(path) if path is not None else Path(tmpdir) / "bench.rrd"
        t0, c0 = time.perf_counter(), time.process_time()
        with Recorder.open(rrd=out, app_id="bevapps_bench_logging", grid=grid) as rec:
            for f, (road, vehicle, dets, trails) in enumerate(scene):
                t = f * KITTI_FRAME_DT_S
                rec.log_layout(f, t, road, vehicle, grid)
                rec.log_detections(f, t, dets)
                rec.log_tracks(f, t, dets, trails)
                for k in range(min(forecasts, len(dets))):
                    c = dets.centre_xz_m[k]
                    traj = np.stack([np.full_like(steps, c[0]), c[1] + steps], axis=1)
                    rec.log_forecast(f, t, int(dets.track_id[k]), traj, truth_xz_m=traj + 0.2)
                rec.log_scalar("live_tracks", f, t, len(dets))
                rec.log_scalar("detections", f, t, len(dets))
            t_log = time.perf_counter() - t0
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        size = out.stat().st_size
    return {
        "frames": float(frames),
        "vehicles": float(vehicles),
        "seconds": total,
        "log_seconds": t_log,
        "frames_per_s": frames / total,
        "ms_per_frame": 1e3 * total / frames,
        "cpu_seconds": cpu,
        "frames_per_cpu_s": frames / max(cpu, 1e-9),
        "file_bytes": float(size),
        "bytes_per_frame": size / frames,
    }


def bench_logging_overhead(dataset: SequenceSource, seqs: list[str], source: str = "detections",
                           repeat: int = 2) -> dict[str, float]:
    """Wall time of the tracking pipeline on ``seqs`` with and without logging to an ``.rrd``.

    The pipeline is rasterise + blobs + tracking (``default`` preset) + writing results in
    memory; each variant keeps the best of ``repeat`` runs.

    Args:
        dataset: the KITTI-format tracking dataset holding ``seqs``.
        seqs: sequence ids (``"0003"``), run one after another in one recording.
        source: raster source, as ``bevapps track --source`` (``"detections"`` …).
        repeat: runs per variant (>= 1).

    Returns:
        ``frames``, ``pipeline_s``, ``pipeline_with_rrd_s`` (seconds), ``overhead_fraction``
        (``(logged - plain) / plain``) and ``rrd_bytes_per_frame``.
    """
    from bevapps.tracking_run import RUN_PRESETS, track_sequence

    config = RUN_PRESETS["default"]
    frames = sum(dataset.num_frames(s) for s in seqs)

    def run(rrd: Path | None) -> float:
        t0 = time.perf_counter()
        with Recorder.open(rrd=rrd, app_id="bevapps_bench") as rec:
            offset = 0
            for s in seqs:
                result = track_sequence(dataset, s, source, config, recorder=rec, frame_offset=offset)
                offset += result.num_frames
        return time.perf_counter() - t0

    with tempfile.TemporaryDirectory(prefix="bevapps_bench_") as tmp:
        path = Path(tmp) / "bench.rrd"
        plain = min(run(None) for _ in range(repeat))
        logged = min(run(path) for _ in range(repeat))
        size = path.stat().st_size
    return {"frames": frames, "pipeline_s": plain, "pipeline_with_rrd_s": logged,
            "overhead_fraction": (logged - plain) / plain, "rrd_bytes_per_frame": size / frames}
