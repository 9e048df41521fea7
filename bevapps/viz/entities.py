"""The entity tree, colours and view coordinates of the Rerun recordings (no rerun import).

The tree is listed in docs/rerun.md; every BEV entity is drawn in grid-cell coordinates
(x = column, y = row), converted by :func:`to_view`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bevcore.checks import check_shape
from bevcore.errors import BevappsError
from layout.grid import BevGrid
from layout.raster import box_corners_xz_m

__all__ = [
    "BEV",
    "CAMERA",
    "CLASSES",
    "DETECTIONS",
    "DETECTION_RGB",
    "ENTITY_PATHS",
    "FORECAST",
    "FORECAST_RGB",
    "LOG",
    "METRICS",
    "ROAD",
    "ROAD_CLASS",
    "TEXT_LEVELS",
    "TIMELINES",
    "TRACKS",
    "TRAILS",
    "TRUTH",
    "TRUTH_BOXES",
    "TRUTH_RGB",
    "VEHICLES",
    "VEHICLE_CLASS",
    "check_entity_name",
    "check_grid_image",
    "check_xz",
    "outlines",
    "to_view",
    "track_colours",
]

TIMELINES = ("frame", "time")

CAMERA = "world/camera/image"
BEV = "world/bev"
ROAD = "world/bev/road"
VEHICLES = "world/bev/vehicles"
DETECTIONS = "world/bev/detections"
TRACKS = "world/tracks"
TRAILS = "world/tracks/trails"
FORECAST = "world/forecast"
TRUTH = "world/truth"
TRUTH_BOXES = "world/truth/boxes"
METRICS = "metrics"
LOG = "log"
ENTITY_PATHS = (CAMERA, BEV, ROAD, VEHICLES, DETECTIONS, TRACKS, TRAILS, FORECAST, TRUTH, METRICS, LOG)

ROAD_CLASS, VEHICLE_CLASS = 1, 2
CLASSES = (  # (id, label, RGBA); class 0 is transparent so vehicles overlay the road
    (0, "free", (0, 0, 0, 0)),
    (ROAD_CLASS, "road", (95, 95, 105, 255)),
    (VEHICLE_CLASS, "vehicle", (255, 150, 40, 255)),
)
TEXT_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
DETECTION_RGB = (235, 235, 235)
FORECAST_RGB = (230, 60, 220)
TRUTH_RGB = (60, 220, 90)


def track_colours(track_id: np.ndarray) -> np.ndarray:
    """Stable colours of track ids: the same id always the same colour.

    Golden-ratio hue steps, so neighbouring ids differ clearly (saturation 0.8, value 0.95).

    Args:
        track_id: (K,) integer track ids (any shape, flattened).

    Returns:
        (K, 3) uint8 RGB.
    """
    ids = np.asarray(track_id, dtype=np.int64).reshape(-1)
    h = (ids * 0.6180339887498949 + 0.11) % 1.0
    s, v = 0.80, 0.95
    i = np.floor(h * 6).astype(np.int64) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    vv = np.full_like(h, v)
    pp, qq, tt = np.full_like(h, p), q, t
    r = np.choose(i, [vv, qq, pp, pp, tt, vv])
    g = np.choose(i, [tt, vv, vv, qq, pp, pp])
    b = np.choose(i, [pp, pp, tt, vv, vv, qq])
    return np.round(np.stack([r, g, b], axis=1) * 255).astype(np.uint8)


def to_view(grid: BevGrid, xz_m: np.ndarray) -> np.ndarray:
    """Metres to view coordinates (grid cells: x = column, y = row).

    Args:
        grid: the BEV grid.
        xz_m: (…, 2) positions ``(x, z)`` in the camera frame, metres.

    Returns:
        (…, 2) float32 continuous ``(col, row)`` cell coordinates.
    """
    return grid.metres_to_continuous(xz_m)[..., ::-1].astype(np.float32)


def outlines(grid: BevGrid, centre_xz_m: np.ndarray, size_lw_m: np.ndarray,
              yaw_rad: np.ndarray) -> np.ndarray:
    """Closed footprint outlines in view coordinates (the first corner repeated at the end).

    Args:
        grid: the BEV grid.
        centre_xz_m: (K, 2) footprint centres ``(x, z)``, metres.
        size_lw_m: (K, 2) length and width, metres.
        yaw_rad: (K,) KITTI ``rotation_y``, radians.

    Returns:
        (K, 5, 2) float32 ``(col, row)`` corners.
    """
    corners = box_corners_xz_m(centre_xz_m, size_lw_m, yaw_rad)  # (K, 4, 2)
    closed = np.concatenate([corners, corners[:, :1]], axis=1)
    return to_view(grid, closed)


def check_xz(name: str, a: Any) -> np.ndarray:
    """``a`` as a (T, 2) float64 array of finite ``(x, z)`` metres.

    Args:
        name: the argument, for the message.
        a: anything ``np.asarray`` turns into floats.

    Returns:
        (T, 2) float64.

    Raises:
        BevappsError: another shape, or a non-finite value.
    """
    arr = check_shape(name, np.asarray(a, dtype=np.float64), ("T", 2), detail="of (x, z) metres")
    if not np.isfinite(arr).all():
        raise BevappsError(f"{name} contains non-finite values")
    return arr


def check_grid_image(name: str, a: Any, grid: BevGrid) -> np.ndarray:
    """``a`` must be a numpy array of ``grid.shape``; returns it.

    Args:
        name: the argument, for the message.
        a: the image to check (any dtype).
        grid: the BEV grid (N × N cells).

    Returns:
        ``a``, unchanged: (N, N).

    Raises:
        BevappsError: ``a`` is not a numpy array of shape (N, N).
    """
    return check_shape(name, a, grid.shape, detail=f"for {grid}")


def check_entity_name(kind: str, name: str) -> str:
    """``name`` must be a relative entity path of letters, digits, ``_-./``.

    Args:
        kind: what the name is, for the message (``"scalar name"``).
        name: the path: non-empty, no leading or trailing ``/``, no ``//``.

    Returns:
        ``name``, unchanged.

    Raises:
        BevappsError: ``name`` is not such a string.
    """
    if not isinstance(name, str) or not name or not all(ch.isalnum() or ch in "_-./" for ch in name) \
            or name.startswith("/") or name.endswith("/") or "//" in name:
        raise BevappsError(f"{kind} must be a non-empty path of letters, digits, '_', '-', '.' and '/', "
                           f"got {name!r}")
    return name
