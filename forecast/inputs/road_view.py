"""The road ahead of a target, in its own heading frame: what the offset head reads of the layout.

The offset head (:mod:`forecast.network.offset_head`) otherwise sees the context channels only as
spatial means and the recurrent states only spatially averaged: it cannot tell where the
road goes. :func:`road_view` samples the context channels (lane, obstacles, road,
vehicles) of the last observed frame at a small fixed pattern of points laid out in the
target's heading frame: ``along`` metres ahead and ``across`` metres to the right of the
heading, from the start of the target's constant-turn-rate path. A curve of the road ahead
then appears as road cells on one side of the pattern, whatever the direction of travel;
a straight road along the heading gives features symmetric across it. Points beyond the
grid read zero, and a sixth plane says which points lie on the grid (so that "no road" and
"off the grid" differ).

Geometry: the grids of :class:`layout.grid.BevGrid` (the camera at the bottom centre, x to
the right, z ahead, rows from far to near), as :func:`forecast.network.moving_frame.shift_maps`.
Across is the direction ``(sin θ, −cos θ)`` for the heading ``(cos θ, sin θ)``, the same
as the offset head's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from bevcore.errors import BevappsError

__all__ = ["ROAD_VIEW_ACROSS_M", "ROAD_VIEW_AHEAD_M", "road_view", "road_view_points", "road_view_size"]

ROAD_VIEW_AHEAD_M = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0)
ROAD_VIEW_ACROSS_M = (-20.0, -15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0, 20.0)


def road_view_size(channels: int = 4) -> int:
    """Features :func:`road_view` gives per target: (channels + 1) × ahead × across points.

    Args:
        channels: context channels sampled.

    Returns:
        The feature count (360 for the four context channels and the default pattern).
    """
    return (channels + 1) * len(ROAD_VIEW_AHEAD_M) * len(ROAD_VIEW_ACROSS_M)


def road_view_points(position_xz_m: Tensor, heading_rad: Tensor) -> Tensor:
    """The sample pattern's points for each target.

    Args:
        position_xz_m: (B, 2) float where the pattern starts, metres (camera frame).
        heading_rad: (B,) float heading of the target's motion, radians (``atan2(z, x)``).

    Returns:
        (B, A, L, 2) float points ``(x, z)``, metres: ``position + a · e_along + l · e_across``
        for the ahead distances a (:data:`ROAD_VIEW_AHEAD_M`, A of them) and across offsets l
        (:data:`ROAD_VIEW_ACROSS_M`, L of them; positive to the right of the heading).

    Raises:
        BevappsError: shapes other than (B, 2) and (B,).
    """
    if position_xz_m.ndim != 2 or position_xz_m.shape[1] != 2 or heading_rad.shape != position_xz_m.shape[:1]:
        raise BevappsError(f"road_view_points needs positions (B, 2) and headings (B,), got "
                           f"{tuple(position_xz_m.shape)} and {tuple(heading_rad.shape)}")
    dt = position_xz_m.dtype
    c, s = torch.cos(heading_rad.to(dt)), torch.sin(heading_rad.to(dt))
    along = torch.stack([c, s], -1)[:, None, None]  # (B, 1, 1, 2)
    across = torch.stack([s, -c], -1)[:, None, None]
    a = torch.tensor(ROAD_VIEW_AHEAD_M, dtype=dt, device=position_xz_m.device).view(1, -1, 1, 1)
    lat = torch.tensor(ROAD_VIEW_ACROSS_M, dtype=dt, device=position_xz_m.device).view(1, 1, -1, 1)
    return position_xz_m[:, None, None] + a * along + lat * across


def road_view(context: Tensor, position_xz_m: Tensor, heading_rad: Tensor, range_m: float) -> Tensor:
    """Context channels sampled on the heading-aligned pattern (bilinear; zeros beyond the grid).

    Args:
        context: (B, C, n, n) float context maps on a square grid of side ``range_m`` (any
            resolution; the camera at the bottom centre).
        position_xz_m: (B, 2) float where the pattern starts, metres.
        heading_rad: (B,) float heading, radians.
        range_m: side of the grid, metres (> 0).

    Returns:
        (B, C + 1, A, L) float: the C channels at the points of :func:`road_view_points`, then
        1 where the point lies on the grid and 0 where it does not.

    Raises:
        BevappsError: ``context`` not (B, C, n, n) for the B positions, or ``range_m`` not > 0.
    """
    if context.ndim != 4 or context.shape[0] != position_xz_m.shape[0] or context.shape[-1] != context.shape[-2]:
        raise BevappsError(f"road_view needs context maps (B, C, n, n) for {position_xz_m.shape[0]} targets, "
                           f"got {tuple(context.shape)}")
    if not range_m > 0:
        raise BevappsError(f"road_view: range_m must be > 0, got {range_m!r}")
    pts = road_view_points(position_xz_m.to(context.dtype), heading_rad)
    # grid_sample's (u, v) in [-1, 1]: u = x · 2 / range (columns), v = 1 − z · 2 / range (rows from far)
    uv = torch.stack([pts[..., 0] * (2.0 / range_m), 1.0 - pts[..., 1] * (2.0 / range_m)], -1)
    samples = F.grid_sample(context, uv, mode="bilinear", padding_mode="zeros", align_corners=False)
    inside = (uv.abs() <= 1.0).all(-1).to(context.dtype)[:, None]  # (B, 1, A, L)
    return torch.cat([samples, inside], 1)
