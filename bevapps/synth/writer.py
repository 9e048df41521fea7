"""Write synthetic scenes as a KITTI tracking dataset plus BEV layout-training ground truth.

``OUT`` works as ``--kitti-root`` for the KITTI readers and ``OUT/bev`` as the dataset root of
``bevapps train-layout``. The folder tree is in docs/synthetic.md ("What is written"). An
existing ``OUT`` must be empty or an earlier synthetic dataset (its ``synth.json`` says so),
which is replaced only at the end: the new one is built in a hidden folder beside it and
swapped in, so an error or an interrupt leaves the earlier dataset whole; an earlier dataset
holding a file synth does not write (a user's notes in ``label_02/``) is refused, naming it,
rather than deleted with it; a second run writing the same folder meanwhile is refused (its
lock). Every file is written through a temporary file and a rename; the same seed and configuration give byte-identical files.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from bevapps.kitti import KittiObjects
from bevapps.sources import RasterConfig, rasterise_frame
from bevapps.synth.config import SynthConfig
from bevapps.synth.render import FrameRender, SceneRenderer, calibration_text
from bevapps.synth.world import TYPE_NAMES, SceneTrajectory, simulate_scene
from bevcore.errors import BevappsError
from bevcore.files import (atomic_link, atomic_write_bytes, atomic_write_text, make_dirs, output_lock,
                           read_text)
from layout.grid import BevGrid

__all__ = ["SYNTH_FILE", "SYNTH_FORMAT_VERSION", "SynthSummary", "format_labels", "frame_labels",
           "generate_scene", "is_synth_root", "write_dataset"]

SYNTH_FORMAT_VERSION = 1


def is_synth_root(root: str | os.PathLike) -> bool:
    """Whether ``root`` holds a dataset written by ``bevapps synth`` (its ``synth.json`` says so).

    Args:
        root: a folder.

    Returns:
        True where ``root/synth.json`` is a regular file naming this generator and format.
    """
    marker = Path(root) / "synth.json"
    if not marker.is_file() or marker.is_symlink():
        return False
    try:
        meta = json.loads(read_text(marker, "synth.json"))
    except (ValueError, BevappsError):
        return False
    return isinstance(meta, dict) and meta.get("generator") == GENERATOR \
        and meta.get("format_version") == SYNTH_FORMAT_VERSION


@dataclass(frozen=True)
class SynthSummary:
    """What :func:`write_dataset` wrote, and how fast."""

    out: Path
    scenes: int
    frames: int
    label_lines: int
    images: int
    seconds: float
    simulate_seconds: float
    render_seconds: float

    @property
    def frames_per_s(self) -> float:
        return self.frames / max(self.seconds, 1e-9)


def _scene_rngs(seed: int, scene: int) -> tuple[np.random.Generator, np.random.Generator]:
    return np.random.default_rng([seed, scene, 0]), np.random.default_rng([seed, scene, 1])


def generate_scene(seed: int, scene: int, num_frames: int, config: SynthConfig) -> tuple[SceneTrajectory, SceneRenderer]:
    """Simulate scene ``scene`` of ``seed`` and set up its renderer (deterministic).

    The world and the appearance have their own generators, seeded ``[seed, scene, 0]`` and
    ``[seed, scene, 1]``.

    Args:
        seed: the dataset's seed (>= 0).
        scene: the scene index (its sequence name is ``f"{scene:04d}"``).
        num_frames: frames to simulate (0.1 s apart).
        config: gives the world and render settings.

    Returns:
        ``(trajectory, renderer)``: the simulated :class:`SceneTrajectory` and a
        :class:`SceneRenderer` for it.
    """
    world_rng, render_rng = _scene_rngs(seed, scene)
    traj = simulate_scene(world_rng, config.world, num_frames)
    return traj, SceneRenderer(traj, config.render, render_rng)


def frame_labels(renderer: SceneRenderer, render: FrameRender, frame: int) -> KittiObjects:
    """The labelled vehicles of ``frame``: visible enough, near enough; KITTI fields filled in.

    A vehicle is labelled when some part is in front of the camera, its 2-D box is on screen,
    at least ``min_visible_px`` (× image_scale²) pixels of it are visible and its centre is
    within ``max_label_distance_m``. ``occluded`` is 0/1/2 for a visible share of ≥ 0.8 /
    ≥ 0.4 / less; ``truncated`` 0/1/2 for a truncation below 0.15 / 0.5 / above.

    Args:
        renderer: the scene's renderer (gives the scene and the render config).
        render: ``renderer.render(frame)``.
        frame: the frame index.

    Returns:
        The frame's labels (K rows): boxes in px, sizes and locations in metres, angles in
        radians, ``score`` NaN.
    """
    sc, cfg = renderer.scene, renderer.cfg
    loc, ry = renderer.frame_objects_cam(frame)
    dist = np.hypot(loc[:, 0], loc[:, 2])
    min_px = max(1.0, cfg.min_visible_px * cfg.image_scale**2)
    keep = (render.depth_ok & np.isfinite(render.bbox_xyxy_px).all(axis=1) & (render.visible_px >= min_px)
            & (dist <= cfg.max_label_distance_m))
    idx = np.flatnonzero(keep)
    frac = render.visible_px[idx] / np.maximum(render.projected_px[idx], 1.0)
    occluded = np.where(frac >= 0.8, 0, np.where(frac >= 0.4, 1, 2)).astype(np.int64)
    tr = render.truncation[idx]
    truncated = np.where(tr < 0.15, 0.0, np.where(tr < 0.5, 1.0, 2.0))
    alpha = (ry[idx] - np.arctan2(loc[idx, 0], loc[idx, 2]) + np.pi) % (2 * np.pi) - np.pi
    k = len(idx)
    return KittiObjects(
        frame=np.full(k, frame, np.int64),
        track_id=sc.track_id[frame][idx].astype(np.int64),
        type=np.array([TYPE_NAMES[t] for t in sc.type_index[frame][idx]], dtype="<U14"),
        truncated=truncated,
        occluded=occluded,
        alpha_rad=alpha,
        bbox_xyxy_px=render.bbox_xyxy_px[idx],
        size_hwl_m=sc.size_hwl_m[frame][idx],
        location_xyz_m=loc[idx],
        rotation_y_rad=ry[idx],
        score=np.full(k, np.nan),
    )


def format_labels(objects: KittiObjects) -> str:
    """KITTI ``label_02`` lines (17 fields, no score), sorted by frame then track id.

    Args:
        objects: the labels to write (``truncated`` is rounded to an integer).

    Returns:
        One newline-terminated line per object (``""`` when there are none).
    """
    o = objects[np.lexsort((objects.track_id, objects.frame))]
    return "".join(
        "%d %d %s %d %d %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f\n"
        % (o.frame[i], o.track_id[i], o.type[i], round(o.truncated[i]), o.occluded[i], o.alpha_rad[i],
           *o.bbox_xyxy_px[i], *o.size_hwl_m[i], *o.location_xyz_m[i], o.rotation_y_rad[i])
        for i in range(len(o))
    )


def format_poses(frame0_T_cam: np.ndarray) -> str:
    """ORB-SLAM3-style pose lines: the top 3 × 4 of each pose, row-major, ``%.9f``.

    Args:
        frame0_T_cam: (T, 4, 4) camera poses in frame 0's camera frame, metres.

    Returns:
        T newline-terminated lines of 12 numbers.
    """
    return "".join(" ".join(f"{v:.9f}" for v in T[:3, :].reshape(-1)) + "\n" for T in frame0_T_cam)


def _ground_cells(renderer: SceneRenderer, classes: np.ndarray, grid: BevGrid) -> np.ndarray:
    """The top-view raster ``classes`` sampled at the grid's cell centres (nearest; 0 outside)."""
    cfg = renderer.cfg
    xz = grid.cell_centres_m()
    col = np.floor((xz[..., 0] + cfg.ground_half_width_m) / cfg.ground_res_m).astype(np.int64)
    row = np.floor((cfg.ground_far_m - xz[..., 1]) / cfg.ground_res_m).astype(np.int64)
    inside = (row >= 0) & (row < classes.shape[0]) & (col >= 0) & (col < classes.shape[1])
    return np.where(inside, classes[np.clip(row, 0, classes.shape[0] - 1), np.clip(col, 0, classes.shape[1] - 1)], 0)


def bev_static_layouts(renderer: SceneRenderer, render: FrameRender, grid: BevGrid) -> tuple[np.ndarray, np.ndarray]:
    """(lane, obstacles) (N, N) bool layouts of one frame on ``grid``.

    ``lane``: cells a lane marking touches (the ground raster's markings dilated by half a
    grid cell before sampling, so thin lines do not alias away); ``obstacles``: kerbed
    sidewalk cells. The ground raster is sampled at the cell centres (nearest; outside it
    counts as ground).

    Args:
        renderer: the scene's renderer (gives the ground raster's extent and resolution).
        render: the frame's :class:`FrameRender` (its ``ground_class`` raster).
        grid: the BEV grid (N × N cells).

    Returns:
        ``(lane, obstacles)``, each (N, N) bool.
    """
    g = render.ground_class
    half = max(1, int(round(grid.res_m / 2 / renderer.cfg.ground_res_m)))
    marks = cv2.dilate((g == 3).astype(np.uint8), np.ones((2 * half + 1, 2 * half + 1), np.uint8))
    lane = _ground_cells(renderer, marks, grid) > 0
    obstacles = _ground_cells(renderer, g, grid) == 1
    return lane, obstacles


def bev_layouts(renderer: SceneRenderer, render: FrameRender, objects: KittiObjects, grid: BevGrid):
    """(road, vehicle, visible) (N, N) bool layouts of one frame on ``grid``.

    ``road``: road and marking cells of the ground raster; ``vehicle``: the labelled Car, Van
    and Truck footprints (occupancy > 0.5); ``visible``: cells whose ground point projects into
    the image onto no vehicle pixel, never under a vehicle.

    Args:
        renderer: the scene's renderer (camera, camera height, ground raster).
        render: the frame's :class:`FrameRender` (``ground_class`` and ``ids``).
        objects: the frame's labels (:func:`frame_labels`).
        grid: the BEV grid (N × N cells).

    Returns:
        ``(road, vehicle, visible)``, each (N, N) bool.
    """
    xz = grid.cell_centres_m()
    cls = _ground_cells(renderer, render.ground_class, grid)
    road = cls >= 2
    vehicle = rasterise_frame(objects[np.isin(objects.type, TYPE_NAMES)], grid, RasterConfig()).occupancy > 0.5
    cam = renderer.camera
    pts = np.stack([xz[..., 0], np.full(xz.shape[:2], renderer.scene.camera_height_m), xz[..., 1]], -1)
    uv = np.floor(cam.project(pts)).astype(np.int64)
    on = (uv[..., 0] >= 0) & (uv[..., 0] < cam.width_px) & (uv[..., 1] >= 0) & (uv[..., 1] < cam.height_px)
    ids = render.ids[np.clip(uv[..., 1], 0, cam.height_px - 1), np.clip(uv[..., 0], 0, cam.width_px - 1)]
    visible = on & (ids == 0) & ~vehicle  # the ground under a vehicle is never seen (exact at the edges)
    return road, vehicle, visible


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, data)


def _png(a: np.ndarray, level: int) -> bytes:
    ok, buf = cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:  # pragma: no cover - OpenCV failure
        raise BevappsError("PNG encoding failed")
    return buf.tobytes()


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    atomic_link(src, dst)


_OUTPUTS = ("calib", "label_02", "ego_pose_orbslam3", "image_02", "bev", "synth.json")
GENERATOR = "bevapps.synth"  # the marker: synth.json's "generator"


def _check_out(out: Path, also_replace: tuple[str, ...] = ()) -> str:
    """What ``out`` is: ``"new"``, ``"empty"`` or ``"dataset"`` (an earlier one of ours, to be
    replaced; ``also_replace`` names entries a caller keeps inside it). Anything else is an
    error, raised before any work."""
    if os.path.lexists(out) and not out.is_dir():
        raise BevappsError(f"out {out} exists and is not a folder")
    if not out.exists():
        return "new"
    entries = sorted(os.listdir(out))
    if not entries:
        return "empty"
    marker = out / "synth.json"
    if not marker.is_file() or marker.is_symlink():
        raise BevappsError(f"out {out} is not empty and holds no synth.json: expected a new or empty folder, "
                           "or an earlier bevapps synth dataset to replace")
    try:
        meta = json.loads(read_text(marker, "synth.json"))
    except ValueError:
        meta = None
    if not isinstance(meta, dict) or meta.get("generator") != GENERATOR \
            or meta.get("format_version") != SYNTH_FORMAT_VERSION:
        raise BevappsError(f"out {out}: its synth.json was not written by bevapps synth (format "
                           f"{SYNTH_FORMAT_VERSION}); refusing to replace the folder")
    extra = [e for e in entries if e not in _OUTPUTS and e not in also_replace]
    if extra:
        raise BevappsError(f"out {out} holds entries bevapps synth does not write ({', '.join(extra[:5])}"
                           f"{' …' if len(extra) > 5 else ''}); refusing to replace the folder")
    foreign = _foreign_file(out)
    if foreign is not None:  # the swap deletes the earlier dataset as a whole: never a user's file in it
        raise BevappsError(f"out {out}: {foreign} is not a file bevapps synth writes; refusing to replace the "
                           "folder (move it away first)")
    return "dataset"


#: the files of an earlier dataset (``synth.json`` aside), as paths relative to its folder
SYNTH_FILE = re.compile(r"(calib|label_02|ego_pose_orbslam3)/[0-9]{4}\.txt|image_02/[0-9]{4}/[0-9]{6}\.png"
                        r"|bev/(train|val)\.txt"
                        r"|bev/(images|road|vehicle|visible|lane|obstacles)/[0-9]{4}_[0-9]{6}\.png")


def _foreign_file(out: Path) -> Path | None:
    """The first entry inside an earlier dataset's folders at ``out`` that :func:`write_dataset`
    does not write (a file of another name, a special file), or None; links are removed as links."""
    for name in _OUTPUTS:
        top = out / name
        if name == "synth.json" or not os.path.lexists(top) or top.is_symlink():
            continue  # a link is removed as a link, what it points at is never entered
        if not top.is_dir():
            return top
        for folder, dirs, files in os.walk(top):
            dirs.sort()
            for entry in sorted(files) + [d for d in dirs if os.path.islink(os.path.join(folder, d))]:
                path = Path(folder) / entry
                rel = path.relative_to(out).as_posix()
                if not SYNTH_FILE.fullmatch(rel) or not (path.is_symlink() or path.is_file()):
                    return path
    return None


def _swap_in(build: Path, out: Path, state: str) -> None:
    """Put the finished ``build`` folder at ``out``: renames only, the earlier dataset (if any)
    moved aside first and deleted last (``shutil.rmtree`` unlinks symbolic links, never follows
    them)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(build, 0o777 & ~umask)  # mkdtemp made it 0700
    if state in ("new", "empty"):
        try:
            if state == "empty":
                os.rmdir(out)
            os.rename(build, out)
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            raise BevappsError(f"out {out}: a folder appeared there while the dataset was written (another "
                               "run?); it is left as it is and the new dataset was not moved in") from None
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.synth-old-", dir=out.parent))
    os.rmdir(old)
    os.rename(out, old)
    try:
        os.rename(build, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def write_dataset(
    out: str | os.PathLike,
    num_scenes: int,
    num_frames: int,
    seed: int = 0,
    config: SynthConfig | None = None,
    progress: bool = True,
    on_scene: Callable[[int, SceneTrajectory, KittiObjects], None] | None = None,
    also_replace: tuple[str, ...] = (),
) -> SynthSummary:
    """Generate ``num_scenes`` scenes of ``num_frames`` frames each into ``out`` (see the module docstring).

    Everything is built in a temporary folder beside ``out`` and renamed into place; an
    earlier dataset of ``bevapps synth`` at ``out`` is replaced only once the new one is
    complete. A link at ``out`` is kept and what it points at is replaced.

    Args:
        out: the dataset folder: new, empty, or an earlier ``bevapps synth`` dataset.
        num_scenes: scenes (sequences ``0000`` …), 1 … 10000.
        num_frames: frames per scene (>= 1), 0.1 s apart.
        seed: the dataset's seed (>= 0); the same seed and config give the same dataset.
        config: world, render and output settings; default ``SynthConfig()``.
        progress: show a progress bar on stderr.
        on_scene: called as ``on_scene(scene, trajectory, labels)`` after each scene is written.
        also_replace: entry names besides the dataset's own that an earlier ``out`` may hold and
            that are replaced with it (a caller's outputs written inside the dataset folder).

    Returns:
        The :class:`SynthSummary` of what was written, ``out`` set to the final folder.

    Raises:
        BevappsError: a bad ``num_scenes``, ``num_frames`` or ``seed``; ``out`` is not a folder,
            or holds anything but an earlier ``bevapps synth`` dataset (and ``also_replace``), a
            file inside its folders included; another run is writing ``out`` (its lock
            ``.<name>.lock`` beside it); or its parent folder cannot be written in.
    """
    config = config or SynthConfig()
    for name, value, lo in (("num_scenes", num_scenes, 1), ("num_frames", num_frames, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
            raise BevappsError(f"{name} must be an integer >= {lo}, got {value!r}")
    if num_scenes > 10000:
        raise BevappsError(f"num_scenes must be at most 10000 (sequence names are 4 digits), got {num_scenes}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise BevappsError(f"seed must be a non-negative integer, got {seed!r}")
    out = Path(out)
    # a link: replace what it points at, keep the link; "NEW/../ds": the folder the kernel would
    # reach (".." resolved now, before NEW exists, so an earlier dataset there is seen as one)
    if out.is_symlink() or ".." in out.parts:
        out = Path(os.path.realpath(out))
    if not out.parent.exists():
        _check_out(out, tuple(also_replace))
        make_dirs(out.parent, what="out")
    with output_lock(out, "out"):  # a second run writing `out` meanwhile is refused
        state = _check_out(out, tuple(also_replace))
        try:
            build = Path(tempfile.mkdtemp(prefix=f".{out.name}.synth-", dir=out.parent))
        except OSError as exc:
            raise BevappsError(f"out {out}: cannot write in {out.parent} ({exc.strerror or exc})") from None
        try:
            summary = _write_tree(build, num_scenes, num_frames, seed, config, progress, on_scene)
            _swap_in(build, out, state)
        except BaseException:
            shutil.rmtree(build, ignore_errors=True)
            raise
    return dataclasses.replace(summary, out=out)


def _write_tree(out: Path, num_scenes: int, num_frames: int, seed: int, config: SynthConfig, progress: bool,
                on_scene: Callable[[int, SceneTrajectory, KittiObjects], None] | None) -> SynthSummary:
    """Everything :func:`write_dataset` writes, into the (new, empty) folder ``out``."""
    oc = config.output
    grid = BevGrid(oc.grid_size, oc.range_m)
    level = config.render.png_compression
    t_start = time.perf_counter()
    t_sim = t_render = 0.0
    n_lines = n_images = 0
    scene_info = []
    ids_by_scene: list[list[str]] = []
    bar = tqdm(total=num_scenes * num_frames, desc="synth", unit="frame", disable=not progress)
    for scene in range(num_scenes):
        seq = f"{scene:04d}"
        t0 = time.perf_counter()
        traj, renderer = generate_scene(seed, scene, num_frames, config)
        t_sim += time.perf_counter() - t0
        labels = []
        ids = []
        for f in range(num_frames):
            t0 = time.perf_counter()
            r = renderer.render(f, colour=oc.images)
            t_render += time.perf_counter() - t0
            objs = frame_labels(renderer, r, f)
            labels.append(objs)
            id_ = f"{seq}_{f:06d}"
            ids.append(id_)
            if oc.images:
                img_path = out / "image_02" / seq / f"{f:06d}.png"
                _atomic_write_bytes(img_path, _png(r.rgb[..., ::-1], level))
                n_images += 1
                if oc.bev:
                    _link_or_copy(img_path, out / "bev" / "images" / f"{id_}.png")
            if oc.bev:
                road, vehicle, visible = bev_layouts(renderer, r, objs, grid)
                lane, obstacles = bev_static_layouts(renderer, r, grid)
                for kind, a in (("road", road), ("vehicle", vehicle), ("visible", visible), ("lane", lane),
                                ("obstacles", obstacles)):
                    _atomic_write_bytes(out / "bev" / kind / f"{id_}.png", _png(a.astype(np.uint8) * 255, 9))
            bar.update(1)
        objects = KittiObjects.concatenate(labels)
        atomic_write_text(out / "label_02" / f"{seq}.txt", format_labels(objects), encoding="ascii")
        atomic_write_text(out / "calib" / f"{seq}.txt", calibration_text(config.render.image_scale),
                          encoding="ascii")
        frame0_T_cam = np.linalg.inv(traj.world_T_cam[0]) @ traj.world_T_cam
        atomic_write_text(out / "ego_pose_orbslam3" / f"{seq}.txt", format_poses(frame0_T_cam),
                          encoding="ascii")
        n_lines += len(objects)
        ids_by_scene.append(ids)
        net = traj.network
        scene_info.append({
            "sequence": seq, "frames": num_frames, "label_lines": len(objects),
            "tracks": int(len(np.unique(objects.track_id))), "lane_width_m": round(net.lane_width_m, 3),
            "forward_lanes": net.forward_lanes, "backward_lanes": net.backward_lanes,
            "parking": list(net.parking), "junctions": ["X" if len(j.arms) == 2 else "T" for j in net.junctions],
            "speed_limit_mps": round(net.speed_limit_mps, 3), "parked_cars": int(len(net.parked_xz_m)),
            "ego_distance_m": round(float(np.hypot(*np.diff(frame0_T_cam[:, [0, 2], 3], axis=0).T).sum()), 3),
        })
        if on_scene is not None:
            on_scene(scene, traj, objects)
    bar.close()
    if oc.bev:
        n_val = min(oc.val_scenes, num_scenes - 1) if num_scenes > 1 else 0
        train = [i for ids in ids_by_scene[: num_scenes - n_val] for i in ids]
        val = [i for ids in ids_by_scene[num_scenes - n_val:] for i in ids]
        atomic_write_text(out / "bev" / "train.txt", "".join(i + "\n" for i in train), encoding="ascii")
        atomic_write_text(out / "bev" / "val.txt", "".join(i + "\n" for i in val), encoding="ascii")
    meta = {"format_version": SYNTH_FORMAT_VERSION, "generator": GENERATOR, "seed": int(seed),
            "scenes": num_scenes, "frames_per_scene": num_frames, "grid_size": grid.size, "range_m": grid.range_m,
            "config": config.to_dict(), "scene_summary": scene_info}
    atomic_write_text(out / "synth.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    total = time.perf_counter() - t_start
    return SynthSummary(out, num_scenes, num_scenes * num_frames, n_lines, n_images, total, t_sim, t_render)
