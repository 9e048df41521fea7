"""Forecasting windows from KITTI, and INFER's on-disk training layout.

* :func:`scene_from_kitti`: one KITTI tracking sequence → :class:`forecast.inputs.dataset.SceneSequence`
  (vehicle occupancy and instance labels rasterised from ground-truth tracks, ``label_02``,
  or from ``bevapps track`` output, a KITTI tracking results file; poses from the root).
  **Road, lane and obstacles are zeros** for the real KITTI data here: it has no images,
  so there is no road layout. Road layouts are read from ``ROOT/bev/road/NNNN_FFFFFF.png``
  when the root has them (``bevapps synth`` writes them), or passed as ``road=`` (e.g.
  MonoLayout's road layouts); lane markings and obstacles from ``ROOT/bev/lane/`` and
  ``ROOT/bev/obstacles/`` likewise (``bevapps synth``: markings, kerbed sidewalks).
* :func:`make_windows`: the windows of several sequences as a ``torch`` dataset.
* :func:`export_infer`: INFER's folder tree (per-frame PNG channels and the
  ``sequence vehicleId startFrame endFrame numFrames`` CSV) for INFER's own training code.

  Tree (``NNNN`` sequence, ``FFFFFF`` frame, ``VVVVVV`` track id, all zero-padded)::

      lane/NNNN/FFFFFF.png  obstacles/NNNN/FFFFFF.png  road/NNNN/FFFFFF.png
      targetGT/NNNN/FFFFFF/VVVVVV.png      target heatmap (Gaussian, σ = adapter.sigma_m)
      target/NNNN/FFFFFF/VVVVVV.png        the same heatmap (INFER's own "target" came from
                                           its detector; here there is one estimate)
      non-gaussian/NNNN/FFFFFF/VVVVVV.png  the target's blob mask
      vehicles/NNNN/FFFFFF/VVVVVV.png      other vehicles (the target's blob removed)
      windows.csv                          sequence vehicleId startFrame endFrame numFrames
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from bevapps.choices import TRACK_ORIGINS
from bevapps.kitti import KittiTracking, normalise_sequence, read_labels
from bevapps.sources import RasterConfig, rasterise_sequence
from bevcore.errors import BevappsError, InputFormatError
from bevcore.files import atomic_write
from bevcore.files import atomic_write_text as _atomic_write_text
from bevcore.tomlconfig import dataclass_from_dict, load_toml
from forecast.inputs.dataset import ForecastWindows
from forecast.inputs.windows import SceneSequence, WindowConfig, WindowSpec, find_windows
from forecast.inputs.adapter import AdapterConfig, render_channels
from layout.grid import BevGrid
from layout.images import to_8bit

__all__ = [
    "FORECAST_TABLES",
    "INFER_FOLDERS",
    "ExportSummary",
    "export_infer",
    "load_forecast_data_config",
    "make_windows",
    "read_bev_layer",
    "read_bev_layers",
    "scene_from_kitti",
]

#: INFER's channel folders (``KittiDataset.py``): per-frame ones and per-(frame, vehicle) ones.
INFER_FOLDERS = {
    "frame": ("lane", "obstacles", "road"),
    "vehicle": ("target", "targetGT", "non-gaussian", "vehicles"),
}


#: The tables of a forecast TOML (configs/forecast.toml); another one is refused.
FORECAST_TABLES = ("adapter", "windows", "model", "train")


def load_forecast_data_config(path: str | os.PathLike | None) -> tuple[AdapterConfig, WindowConfig]:
    """``[adapter]`` and ``[windows]`` of a forecast config file.

    Other sections are left to their own readers.

    Args:
        path: the TOML file, or None for the defaults.

    Returns:
        ``(adapter, windows)``: the :class:`AdapterConfig` and :class:`WindowConfig`.

    Raises:
        InputFormatError: the file cannot be read or is not TOML, has a table besides
            :data:`FORECAST_TABLES`, or a key in these two tables
            is unknown or has the wrong type (naming the file and ``adapter.KEY`` / ``windows.KEY``).
    """
    if path is None:
        return AdapterConfig(), WindowConfig()
    data = load_toml(path)
    path = Path(path)
    unknown = sorted(set(data) - set(FORECAST_TABLES))
    if unknown:
        raise InputFormatError(f"unknown table(s) {', '.join(unknown)}; a forecast config has "
                               f"{', '.join(FORECAST_TABLES)}", path)
    adapter = dataclass_from_dict(AdapterConfig, data.get("adapter", {}), path, prefix="adapter.")
    windows = dataclass_from_dict(WindowConfig, data.get("windows", {}), path, prefix="windows.")
    return adapter, windows


class _ObjectsSource:
    """The two methods of a ``SequenceSource`` that :func:`rasterise_sequence` uses, over given objects."""

    def __init__(self, dataset: KittiTracking, objects):
        self._dataset, self._objects = dataset, objects

    def num_frames(self, seq: str) -> int:
        return self._dataset.num_frames(seq)

    def objects(self, seq: str, source: str):
        return self._objects


def scene_from_kitti(
    dataset: KittiTracking,
    seq: str,
    source: str = "labels",
    results_dir: str | os.PathLike | None = None,
    grid: BevGrid | None = None,
    raster: RasterConfig | None = None,
    road: np.ndarray | str | None = "auto",
    poses: bool = True,
) -> SceneSequence:
    """One KITTI sequence as a :class:`SceneSequence` (lane, obstacles: :func:`read_bev_layer`).

    Args:
        dataset: the KITTI tracking root.
        seq: the sequence (``"0"`` or ``"0000"``).
        source: ``"labels"`` (ground-truth tracks) or ``"results"`` (``results_dir/NNNN.txt``,
            KITTI tracking results such as ``bevapps track`` writes): :data:`bevapps.choices.TRACK_ORIGINS`.
        results_dir: the folder of results files, for ``source="results"``.
        grid: the BEV grid (N × N cells); None = ``BevGrid()``.
        raster: which classes are rasterised into the vehicles channel (default Car, Van, Truck).
        road: (T, N, N) float32 road layouts in [0, 1]; ``"auto"`` (default) reads
            ``ROOT/bev/road/NNNN_FFFFFF.png`` (255 = road, as ``bevapps synth`` writes) when the
            root has them for this sequence, else zeros (real KITTI here: no images); None = zeros.
        poses: load the ego poses when the root has them (needed for ego compensation).

    Returns:
        The scene's T frames: (T, N, N) rasters; observations in metres and radians, per frame.

    Raises:
        BevappsError: unknown ``source``, ``"results"`` without ``results_dir``, a bad ``road``.
        InputFormatError: a missing or malformed results file or BEV layout (naming the file).
    """
    grid = grid or BevGrid()
    raster = raster or RasterConfig()
    seq = normalise_sequence(seq)
    if source == "labels":
        r = rasterise_sequence(dataset, seq, "labels", grid, raster)
    elif source == "results":
        if results_dir is None:
            raise BevappsError(
                "source 'results' needs results_dir (a folder of NNNN.txt KITTI results files)"
            )
        path = Path(results_dir) / f"{seq}.txt"
        if not os.path.lexists(path):
            raise InputFormatError("tracking results file not found", path)
        objects = read_labels(path, *dataset.length(seq))  # frames inside the sequence, as for track
        r = rasterise_sequence(_ObjectsSource(dataset, objects), seq, "results", grid, raster)
    else:
        raise BevappsError(f"unknown track source {source!r}; valid: {', '.join(TRACK_ORIGINS)}")
    o = r.objects
    # an object keeps its label only where its blob has cells (a nearer box can hide it)
    cells = np.bincount(r.label_image.ravel(), minlength=len(o) + 1)[1:]
    label = np.where(cells > 0, np.arange(1, len(o) + 1), 0).astype(np.int64)
    t = r.num_frames
    if isinstance(road, str) and road != "auto":
        raise BevappsError(f"road must be an array, 'auto' or None, got {road!r}")
    # lane markings and static obstacles where the root has them (bevapps synth), else zeros
    root_road, lane, obstacles = read_bev_layers(dataset.root, seq, t, grid)
    if isinstance(road, str):
        road = root_road
    if road is None:
        road = np.zeros((t, *grid.shape), np.float32)
    return SceneSequence(
        lane=lane,
        obstacles=obstacles,
        name=seq,
        grid=grid,
        road=road,
        vehicle=r.vehicle,
        label_image=r.label_image,
        obs_frame=o.frame.astype(np.int64),
        obs_track_id=o.track_id.astype(np.int64),
        obs_type=o.type,
        obs_centre_xz_m=o.centre_xz_m.astype(np.float64),
        obs_size_lw_m=o.size_lw_m.astype(np.float64),
        obs_yaw_rad=o.rotation_y_rad.astype(np.float64),
        obs_label=label,
        frame0_T_cam=dataset.poses(seq) if poses else None,
    )


BEV_LAYERS = ("road", "lane", "obstacles")


def read_bev_layers(root: str | os.PathLike, seq: str, num_frames: int,
                    grid: BevGrid) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """The road, lane and obstacle layouts of ``seq`` (:func:`read_bev_layer`), each None where
    the root has none: what the forecasting windows and the online forecaster both read.

    Args:
        root, seq, num_frames, grid: as :func:`read_bev_layer`.

    Returns:
        ``(road, lane, obstacles)``, each (T, N, N) float32 in [0, 1] or None.

    Raises:
        InputFormatError: as :func:`read_bev_layer`.
    """
    road, lane, obstacles = (read_bev_layer(root, seq, num_frames, grid, kind) for kind in BEV_LAYERS)
    return road, lane, obstacles


def read_bev_layer(root: str | os.PathLike, seq: str, num_frames: int, grid: BevGrid,
                   kind: str = "road") -> np.ndarray | None:
    """Layouts ``ROOT/bev/KIND/NNNN_FFFFFF.png`` of frames 0 … T−1, as ``bevapps synth`` writes them.

    The root counts as having layouts for ``seq`` when the folder holds the first or the
    last frame's image.

    Args:
        root: the KITTI tracking root.
        seq: the sequence, four digits (``"0000"``).
        num_frames: T, the frames 0 … T−1 to read.
        grid: the BEV grid the images must match (N × N).
        kind: ``"road"``, ``"lane"`` or ``"obstacles"``.

    Returns:
        (T, N, N) float32 in [0, 1] (grey value / 255), or None when the root has none for ``seq``.

    Raises:
        BevappsError: ``kind`` is unknown.
        InputFormatError: some frames are missing, or an image is not N × N (naming the file).
    """
    if kind not in BEV_LAYERS:
        raise BevappsError(f"unknown BEV layer {kind!r}; valid: {', '.join(BEV_LAYERS)}")
    folder = Path(root) / "bev" / kind
    paths = [folder / f"{seq}_{f:06d}.png" for f in range(num_frames)]
    if not folder.is_dir() or not any(p.is_file() for p in paths[:1] + paths[-1:]):
        return None
    out = np.empty((num_frames, *grid.shape), np.float32)
    for f, path in enumerate(paths):
        if not path.is_file():
            raise InputFormatError(
                f"{kind} layout of frame {f} missing (the folder has other frames of {seq})", path
            )
        with Image.open(path) as im:
            a = np.asarray(to_8bit(im, path).convert("L"))
        if a.shape != grid.shape:
            raise InputFormatError(
                f"{kind} layout is {a.shape[0]}x{a.shape[1]}, the grid {grid.size}x{grid.size}", path
            )
        out[f] = a / np.float32(255)
    return out


def make_windows(
    dataset: KittiTracking,
    seqs: list[str],
    adapter: AdapterConfig | None = None,
    windows: WindowConfig | None = None,
    source: str = "labels",
    results_dir: str | os.PathLike | None = None,
    grid: BevGrid | None = None,
    raster: RasterConfig | None = None,
) -> ForecastWindows:
    """Windows of every sequence in ``seqs`` (training and evaluation alike).

    Args:
        dataset: the KITTI tracking root.
        seqs: the sequences (``"0"`` or ``"0000"``).
        adapter: how windows become channels; None = the defaults. Ego poses are loaded only
            when ``adapter.ego_compensation`` is set.
        windows: window length and selection; None = the defaults.
        source: ``"labels"`` or ``"results"`` (see :func:`scene_from_kitti`).
        results_dir: the folder of ``NNNN.txt`` results files, for ``source="results"``.
        grid: the BEV grid the scenes are rasterised on; None = ``BevGrid()``.
        raster: which classes are rasterised into the vehicles channel; None = the default.

    Returns:
        The windows of all sequences as a ``torch`` dataset.

    Raises:
        BevappsError: as :func:`scene_from_kitti` (bad source or inputs).
        InputFormatError: as :func:`scene_from_kitti` (missing or malformed files).
    """
    adapter = adapter or AdapterConfig()
    scenes = [
        scene_from_kitti(dataset, s, source, results_dir, grid, raster, poses=adapter.ego_compensation)
        for s in seqs
    ]
    return ForecastWindows(scenes, adapter, windows or WindowConfig())


# ---------------------------------------------------------------------------------------
# INFER's on-disk format
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExportSummary:
    out_dir: Path
    windows: int
    frame_pngs: int
    vehicle_pngs: int
    seconds: float


def _save_png_atomic(path: Path, image: np.ndarray, within: Path | None = None) -> None:
    """(M, M) float in [0, 1] → 8-bit grey PNG (``round(255 v)``), through a temporary file
    (no symbolic link below ``within``)."""
    data = np.round(np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)
    with atomic_write(path, "wb", within=within) as f:
        Image.fromarray(data, mode="L").save(f, format="PNG")


def infer_csv_rows(windows: list[WindowSpec]) -> str:
    """INFER's CSV rows ``sequence vehicleId startFrame endFrame numFrames``.

    Args:
        windows: the windows, one row each (``endFrame`` = the window's last frame).

    Returns:
        The rows, space-separated, each ending in a newline, no header; the sequence as an
        integer, as INFER's files have it.
    """
    return "".join(
        f"{int(w.sequence)} {w.track_id} {w.start_frame} {int(w.frames[-1])} {len(w.frames)}\n"
        for w in windows
    )


def export_infer(
    dataset: KittiTracking,
    seqs: list[str],
    out_dir: str | os.PathLike,
    adapter: AdapterConfig | None = None,
    windows: WindowConfig | None = None,
    source: str = "labels",
    results_dir: str | os.PathLike | None = None,
    csv_name: str = "windows.csv",
    progress: bool = False,
) -> ExportSummary:
    """Write INFER's training layout (see the module docstring) for ``seqs`` under ``out_dir``.

    Images are 8-bit grey, 256² at 0.5 m (the adapter's ``"infer"`` grid, whatever
    ``adapter.grid`` says), each frame in its own camera frame (INFER's format has no ego
    compensation), value ``round(255 v)``. Only frames inside some window are written.

    Args:
        dataset, seqs, source, results_dir, windows: as :func:`make_windows`.
        out_dir: the root written under (each file atomically, no symbolic link followed).
        adapter: ``sigma_m`` (metres) etc.; None = defaults (grid, target, ego compensation: above).
        csv_name: the CSV's file name under ``out_dir``; progress: show a progress bar.

    Returns:
        An :class:`ExportSummary` (windows, per-frame and per-vehicle PNGs written, seconds).

    Raises:
        BevappsError, InputFormatError: as :func:`scene_from_kitti`, or an unwritable output.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    base = adapter or AdapterConfig()
    heat_cfg = replace(base, grid="infer", target="heatmap", ego_compensation=False)
    mask_cfg = replace(heat_cfg, target="mask")
    windows = windows or WindowConfig()
    all_windows: list[WindowSpec] = []
    n_frame_png = n_vehicle_png = 0
    for seq in seqs:
        scene = scene_from_kitti(dataset, seq, source, results_dir, poses=False)
        specs = find_windows(scene, windows)
        all_windows += specs
        by_track: dict[int, dict[int, int]] = {}  # track → frame → index into a window's arrays
        for wi, w in enumerate(specs):
            d = by_track.setdefault(w.track_id, {})
            for j, f in enumerate(w.frames.tolist()):
                d.setdefault(f, (wi, j))
        it = tqdm(
            by_track.items(),
            desc=f"export-infer {scene.name}",
            unit="track",
            leave=False,
            disable=not progress,
        )
        shared_done: set[int] = set()
        for tid, fmap in it:
            frames = np.array(sorted(fmap), np.int64)
            pick = [fmap[f] for f in frames.tolist()]
            lab = np.array([specs[wi].label[j] for wi, j in pick])[None]
            xz = np.array([specs[wi].centre_xz_m[j] for wi, j in pick])[None]
            size = np.array([specs[wi].size_lw_m[j] for wi, j in pick])[None]
            yaw = np.array([specs[wi].yaw_rad[j] for wi, j in pick])[None]
            args = (scene.road[frames], scene.vehicle[frames], scene.label_image[frames], lab, xz, scene.grid)
            heat = render_channels(*args, heat_cfg, target_box=(size, yaw))[0]  # (T, 5, M, M)
            mask = render_channels(*args, mask_cfg, target_box=(size, yaw))[0, :, 0]
            for i, f in enumerate(frames.tolist()):
                stem = f"{scene.name}/{f:06d}"
                if f not in shared_done:
                    for c, name in ((1, "lane"), (2, "obstacles"), (3, "road")):
                        _save_png_atomic(out_dir / name / f"{stem}.png", heat[i, c], out_dir)
                    shared_done.add(f)
                    n_frame_png += 3
                v = f"{stem}/{tid:06d}.png"
                _save_png_atomic(out_dir / "targetGT" / v, heat[i, 0], out_dir)
                _save_png_atomic(out_dir / "target" / v, heat[i, 0], out_dir)
                _save_png_atomic(out_dir / "non-gaussian" / v, mask[i], out_dir)
                _save_png_atomic(out_dir / "vehicles" / v, heat[i, 4], out_dir)
                n_vehicle_png += 4
    _atomic_write_text(out_dir / csv_name, infer_csv_rows(all_windows), encoding="ascii", within=out_dir)
    return ExportSummary(out_dir, len(all_windows), n_frame_png, n_vehicle_png, time.perf_counter() - t0)
