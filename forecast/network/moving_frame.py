"""Moving-frame geometry of the forecaster: where each step's grid sits, and read-outs.

A ``frame = "cv"`` model runs every step on a copy of the input grid translated so that its
centre follows the target's constant-velocity or constant-turn-rate extrapolation
(:func:`frame_offsets`, fitted by :func:`fit_frame_motion`); maps are moved onto those
frames by :func:`shift_maps`, and positions are read from heatmaps by
:func:`heatmap_positions`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bevcore.errors import BevappsError
from forecast.baselines import fit_constant_turn_rate
from forecast.network.config import POSITION_ESTIMATORS, ForecastModelConfig
from layout.grid import BevGrid

__all__ = ["fit_frame_motion", "frame_offsets", "heatmap_positions", "least_squares_line_torch", "shift_maps"]


def shift_maps(maps: Tensor, offsets_xz_m: Tensor, range_m: float) -> Tensor:
    """Translated copies of maps (bilinear, zeros beyond the grid).

    Rows run from far (large z) to near, columns from left to right, as :class:`BevGrid`.

    Args:
        maps: (B, C, n, n) float maps on a square grid of side ``range_m`` (any resolution).
        offsets_xz_m: (B, 2) float offsets ``(x, z)``, metres.
        range_m: side of the grid, metres.

    Returns:
        (B, C, n, n) maps whose cell at point ``q`` holds the bilinear sample of the input at
        ``q + offset``.
    """
    b = maps.shape[0]
    theta = torch.zeros(b, 2, 3, dtype=maps.dtype, device=maps.device)
    theta[:, 0, 0] = 1.0
    theta[:, 1, 1] = 1.0
    theta[:, 0, 2] = offsets_xz_m[:, 0].to(maps.dtype) * (2.0 / range_m)   # x → columns
    theta[:, 1, 2] = -offsets_xz_m[:, 1].to(maps.dtype) * (2.0 / range_m)  # z → rows, upwards
    coords = F.affine_grid(theta, list(maps.shape), align_corners=False)
    return F.grid_sample(maps, coords, mode="bilinear", padding_mode="zeros", align_corners=False)

def least_squares_line_torch(pos_xz_m: Tensor) -> tuple[Tensor, Tensor]:
    """The least-squares line through observed centres, in torch.

    :func:`forecast.baselines.least_squares_line` for finite centres.

    Args:
        pos_xz_m: (B, T, 2) float finite centres, metres.

    Returns:
        ``(point, velocity)``: the line's point at the last frame (B, 2) metres and its velocity
        (B, 2) metres per frame (zero for T = 1).
    """
    t = pos_xz_m.shape[1]
    if t < 2:
        return pos_xz_m[:, -1], torch.zeros_like(pos_xz_m[:, -1])
    k = torch.arange(t, dtype=pos_xz_m.dtype, device=pos_xz_m.device) - (t - 1)
    dk = k - k.mean()
    mean = pos_xz_m.mean(1)
    vel = (dk.view(1, -1, 1) * (pos_xz_m - mean[:, None])).sum(1) / (dk * dk).sum()
    return mean - k.mean() * vel, vel

def heatmap_positions(
    probabilities: Tensor, grid: BevGrid, method: str = "local-soft-argmax", radius_cells: int = 3
) -> Tensor:
    """Positions from heatmaps.

    ``"argmax"``: centre of the most probable cell. ``"soft-argmax"``: expectation of the
    cell centres under the (renormalised) map. ``"local-soft-argmax"``: the expectation
    over the cells within ``radius_cells`` (Chebyshev) of the argmax, robust to a second
    mode far away.

    Args:
        probabilities: (..., N, N) float non-negative maps on ``grid``.
        grid: the maps' grid (cell centres in metres).
        method: ``"argmax"``, ``"soft-argmax"`` or ``"local-soft-argmax"``.
        radius_cells: the window radius of ``"local-soft-argmax"``, cells.

    Returns:
        (..., 2) positions ``(x, z)``, metres, in the maps' dtype.

    Raises:
        BevappsError: an unknown method, or maps not ending in the grid's shape.
    """
    if method not in POSITION_ESTIMATORS:
        raise BevappsError(f"unknown position method {method!r}; valid: {', '.join(POSITION_ESTIMATORS)}")
    n = grid.size
    if probabilities.shape[-2:] != (n, n):
        raise BevappsError(f"heatmaps must end in {grid.shape} for {grid}, got {tuple(probabilities.shape)}")
    centres = torch.as_tensor(grid.cell_centres_m(), dtype=probabilities.dtype, device=probabilities.device)
    flat = probabilities.flatten(-2)  # (..., N²)
    if method == "argmax":
        return centres.view(-1, 2)[flat.argmax(dim=-1)]
    if method == "local-soft-argmax":
        idx = flat.argmax(dim=-1)
        r = torch.arange(n, device=flat.device)
        pr, pc = (idx // n)[..., None, None], (idx % n)[..., None, None]
        near = ((r.view(n, 1) - pr).abs() <= radius_cells) & ((r.view(1, n) - pc).abs() <= radius_cells)
        flat = flat * near.flatten(-2).to(flat.dtype)
    w = flat / flat.sum(dim=-1, keepdim=True).clamp_min(1e-30)
    return w @ centres.view(-1, 2)


def fit_frame_motion(pos_xz_m: Tensor, config: ForecastModelConfig) -> tuple[Tensor, Tensor]:
    """The motion of a ``frame = "cv"`` model's frames from the observed centres.

    Args:
        pos_xz_m: (B, T, 2) finite observed centres, metres.
        config: the model config (``frame_velocity``, ``frame_velocity_frames``, ``frame_rate_hz``).

    Returns:
        ``anchor_xz_m`` (B, 2) and ``velocity_xz_m``: (B, 2) metres per frame, or for
        ``frame_velocity = "ctrv"`` (B, 3), the velocity at the last frame and the yaw rate
        (rad per frame).
    """
    pos = pos_xz_m
    if config.frame_velocity == "least-squares":
        return least_squares_line_torch(pos)
    if config.frame_velocity == "ctrv":  # (B, 3) "velocity": metres per frame and the yaw rate
        a, v, w = fit_constant_turn_rate(pos.detach().cpu().numpy().astype(np.float64),
                                         frame_rate_hz=config.frame_rate_hz)
        motion = np.concatenate([v, w[:, None]], 1)
        return (torch.as_tensor(a, dtype=pos.dtype, device=pos.device),
                torch.as_tensor(motion, dtype=pos.dtype, device=pos.device))
    k = min(config.frame_velocity_frames, pos.shape[1] - 1)
    vel = (pos[:, -1] - pos[:, -1 - k]) / k if k > 0 else torch.zeros_like(pos[:, -1])
    return pos[:, -1], vel


def frame_offsets(anchor_xz_m: Tensor, velocity_xz_m: Tensor, index: Tensor | list[int],
                  centre_xz_m: Tensor) -> Tensor:
    """Offsets of the frames ``index`` frames after the last observed one (negative: observed frames).

    The extrapolated point ``anchor + index · velocity`` (or the point on the
    constant-turn-rate arc, for a (B, 3) ``velocity_xz_m``) minus the frame centre, so that a
    point ``q`` of the frame is ``q + offset`` on the grid.

    Args:
        anchor_xz_m: (B, 2) float anchor at the last observed frame, metres.
        velocity_xz_m: (B, 2) float velocity, metres per frame, or (B, 3) ``(vx, vz, yaw
            rate)`` in metres per frame and rad per frame.
        index: (K,) frame indices.
        centre_xz_m: (2,) float the frame centre, metres.

    Returns:
        (B, K, 2) float offsets, metres, in ``anchor_xz_m``'s dtype.
    """
    idx = torch.as_tensor(index, dtype=anchor_xz_m.dtype, device=anchor_xz_m.device)
    centre = centre_xz_m.to(idx.dtype)
    if velocity_xz_m.shape[-1] == 3:  # "ctrv": (vx, vz, yaw rate) → points on the arc
        v, w = velocity_xz_m[:, :2].double(), velocity_xz_m[:, 2:].double()  # (B, 2), (B, 1)
        k = idx.double().view(1, -1)
        speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        th = torch.atan2(v[:, 1:], v[:, :1])
        small = w.abs() < 1e-9
        ws = torch.where(small, torch.ones_like(w), w)
        dx = torch.where(small, speed * k * torch.cos(th), speed / ws * (torch.sin(th + w * k) - torch.sin(th)))
        dz = torch.where(small, speed * k * torch.sin(th), speed / ws * (torch.cos(th) - torch.cos(th + w * k)))
        path = torch.stack([dx, dz], -1).to(anchor_xz_m.dtype)
        return anchor_xz_m[:, None] + path - centre
    return anchor_xz_m[:, None] + velocity_xz_m[:, None] * idx.view(1, -1, 1) - centre
