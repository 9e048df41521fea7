"""Grids on disk: ``.npz`` files written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bevapps.sources import SequenceRaster
from bevcore.errors import InputFormatError
from bevcore.files import atomic_write, read_npz
from layout.grid import BevGrid

__all__ = ["load_sequence_raster", "save_npz_atomic", "save_sequence_raster"]

RASTER_FORMAT_VERSION = 1


def save_npz_atomic(path: str | os.PathLike, compress: bool = True, within: str | os.PathLike | None = None,
                    **arrays: np.ndarray) -> Path:
    """``np.savez(_compressed)`` through a temporary file and a rename (:func:`bevcore.files.atomic_write`).

    Args:
        path: the ``.npz`` file to write (replaced whole, or left as it was on failure).
        compress: ``np.savez_compressed`` if True, else ``np.savez``.
        within: the output root: no links allowed below it; None for no such check.
        **arrays: the arrays to store, by name.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        BevappsError: as :func:`~bevcore.files.atomic_write` (the output is a folder, link or
            special file, or its folder cannot be written in).
    """
    with atomic_write(path, "wb", within=within) as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)
    return Path(path)


def save_sequence_raster(path: str | os.PathLike, raster: SequenceRaster, frames: slice | None = None,
                         within: str | os.PathLike | None = None) -> Path:
    """One ``.npz`` with ``vehicle (T, N, N)``, ``label_image (T, N, N)`` and the objects.

    ``label_image`` value k+1 refers to row k of the ``object_*`` arrays. Also stored:
    ``format_version``, ``sequence``, ``source``, ``grid_size`` (cells), ``grid_range_m``
    (metres) and ``frame`` (T,).

    Args:
        path: the ``.npz`` file to write, atomically.
        raster: the rasterised sequence.
        frames: the frames to store (``vehicle``, ``label_image`` and ``frame``); None for all.
            The ``object_*`` arrays are stored whole.
        within: the output root for :func:`save_npz_atomic`.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        BevappsError: as :func:`save_npz_atomic`.
    """
    sl = frames or slice(None)
    o = raster.objects
    return save_npz_atomic(
        path,
        within=within,
        format_version=np.int64(RASTER_FORMAT_VERSION),
        sequence=np.str_(raster.sequence),
        source=np.str_(raster.source),
        grid_size=np.int64(raster.grid.size),
        grid_range_m=np.float64(raster.grid.range_m),
        frame=np.arange(raster.num_frames)[sl],
        vehicle=raster.vehicle[sl],
        label_image=raster.label_image[sl],
        object_frame=o.frame,
        object_track_id=o.track_id,
        object_type=o.type,
        object_centre_xz_m=o.centre_xz_m,
        object_size_lw_m=o.size_lw_m,
        object_yaw_rad=o.rotation_y_rad,
        object_score=o.score,
    )


def load_sequence_raster(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a file written by :func:`save_sequence_raster`.

    Args:
        path: the ``.npz`` file.

    Returns:
        The arrays by name (``vehicle`` (T, N, N), ``label_image`` (T, N, N), ``object_*`` …),
        plus ``grid``: the :class:`~layout.grid.BevGrid` of ``grid_size`` and ``grid_range_m``.

    Raises:
        InputFormatError: the file is missing, is not a readable ``.npz``, lacks
            ``format_version``, ``grid_size``, ``grid_range_m``, ``vehicle`` or
            ``label_image``, or has another format version.
    """
    path = Path(path)
    data = read_npz(path, "raster file")
    for key in ("format_version", "grid_size", "grid_range_m", "vehicle", "label_image"):
        if key not in data:
            raise InputFormatError(f"missing array {key!r}; found {', '.join(sorted(data))}", path)
    if int(data["format_version"]) != RASTER_FORMAT_VERSION:
        raise InputFormatError(f"unsupported format_version {int(data['format_version'])}", path)
    data["grid"] = BevGrid(int(data["grid_size"]), float(data["grid_range_m"]))
    return data


