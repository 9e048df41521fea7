"""The residual read-out of the ConvLSTM-ENet forecaster: a sub-cell move of its prior.

With ``[model] offset_head = H > 0`` every step of a ``frame = "cv"`` model adds to its
scores a Gaussian log-prior whose centre is not fixed at the frame centre (the
constant-turn-rate point) but at ``deviation + increment``: ``deviation`` (B, 2) metres is
where the previous step's heatmap put the target relative to its frame centre (its
soft-argmax; zero for the first prediction), ``increment`` (B, 2) metres is what this head
reads from the recurrent states (spatially averaged) and from the observed track expressed in
its own heading frame (:func:`kinematic_features`). The head's last layer starts at zero, so an untrained
model keeps a zero deviation and forecasts exactly its prior baseline; training learns
the increments, in metres, with a position loss (:mod:`forecast.train_cached`).

Why an explicit move of the prior and not only the decoder's scores: a shift of the
target by a fraction of a 1.25 m cell is a tiny, badly conditioned change of 32 × 32
scores, while the soft-argmax of a Gaussian moves one-to-one with its centre, so the
gradient of a position loss reaches the increment undiminished.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["KINEMATIC_FEATURES", "HeadInput", "OffsetHead", "gaussian_log_prior", "kinematic_features"]


KINEMATIC_FEATURES = 23  # 10 observed centres × (along, across) + speed + yaw rate + 1


@dataclass(frozen=True, eq=False)
class HeadInput:
    """What the offset head reads besides the recurrent states, fixed for a roll-out.

    kinematics: (B, K) :func:`kinematic_features`; heading_rad: (B,) heading of the frame's
    motion at the last observed frame; yaw_rate_rad: (B,) per frame (0 for straight frames)."""

    kinematics: Tensor
    heading_rad: Tensor
    yaw_rate_rad: Tensor


def kinematic_features(history_xz_m: Tensor, velocity_xz_m: Tensor, frame_rate_hz: float) -> HeadInput:
    """The observed track in its own heading frame, for the offset head.

    Args:
        history_xz_m: (B, T, 2) observed centres, metres (T = 10 for the features' size).
        velocity_xz_m: (B, 2) metres per frame, or (B, 3) with the yaw rate (rad per frame),
            the frame's motion (:func:`forecast.moving_frame.fit_frame_motion`).
        frame_rate_hz: frames per second.

    Returns:
        :class:`HeadInput`: the centres relative to the last one, along and across the
        heading (tenths of metres), speed (tens of m/s), yaw rate (rad/s) and a constant.
    """
    v = velocity_xz_m[:, :2]
    w = velocity_xz_m[:, 2] if velocity_xz_m.shape[-1] == 3 else torch.zeros_like(v[:, 0])
    heading = torch.atan2(v[:, 1], v[:, 0])
    e1 = torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # (B, 2) along
    e2 = torch.stack([e1[:, 1], -e1[:, 0]], -1)  # across
    rel = history_xz_m - history_xz_m[:, -1:]
    along = (rel * e1[:, None]).sum(-1) / 10.0
    across = (rel * e2[:, None]).sum(-1) / 10.0
    speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True) * frame_rate_hz / 10.0
    kin = torch.cat([along, across, speed, (w * frame_rate_hz)[:, None], torch.ones_like(speed)], -1)
    return HeadInput(kin.float(), heading.float(), w.float())


class OffsetHead(nn.Module):
    """Recurrent states + the observed track → the increment (B, 2) metres of the prior's centre.

    The increment is predicted along and across the frame's heading at the step's frame
    (the constant-turn-rate heading ``heading + yaw_rate · index``) and rotated back to
    (x, z), so that what is learned does not depend on the direction of travel.

    Args:
        bottleneck_channels: channels of the bottleneck ConvLSTM's hidden state.
        skip_channels: channels of the N/4 skip ConvLSTM's hidden state.
        hidden: width of the hidden layer.
        scale_m: metres per unit of the output layer.
        kinematic_dim: size of :func:`kinematic_features`' vector.
    """

    def __init__(self, bottleneck_channels: int, skip_channels: int, hidden: int, scale_m: float,
                 kinematic_dim: int = KINEMATIC_FEATURES) -> None:
        super().__init__()
        self.scale_m = float(scale_m)
        self.layers = nn.Sequential(
            nn.Linear(bottleneck_channels + skip_channels + kinematic_dim + 1, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2),
        )
        nn.init.zeros_(self.layers[2].weight)  # the untrained model is exactly its prior
        nn.init.zeros_(self.layers[2].bias)

    def forward(self, h_bottleneck: Tensor, h_skip: Tensor, head_input: HeadInput, frame_index: int) -> Tensor:
        """h_bottleneck (B, Cb, n, n), h_skip (B, Cs, m, m), the roll-out's :class:`HeadInput`
        and the index (frames after the last observed one) of the frame being predicted →
        increment (B, 2) metres (x, z)."""
        a = h_bottleneck.mean((-2, -1))
        b = h_skip.mean((-2, -1))
        step = torch.full_like(a[:, :1], frame_index / 30.0)
        out = self.layers(torch.cat([a, b, head_input.kinematics.to(a.dtype), step], dim=1)) * self.scale_m
        th = head_input.heading_rad.to(a.dtype) + head_input.yaw_rate_rad.to(a.dtype) * frame_index
        c, s = torch.cos(th), torch.sin(th)
        # along e1 = (cos, sin), across e2 = (sin, −cos)
        return torch.stack([out[:, 0] * c + out[:, 1] * s, out[:, 0] * s - out[:, 1] * c], -1)


def gaussian_log_prior(centres_xz_m: Tensor, mean_xz_m: Tensor, sigma_m: float) -> Tensor:
    """The log-prior ``-|q - mean|² / (2σ²)`` at the cell centres.

    Args:
        centres_xz_m: (N, N, 2) cell centres, metres.
        mean_xz_m: (B, 2) the prior's centres, metres (same frame as the cell centres).
        sigma_m: the Gaussian's sigma, metres (> 0).

    Returns:
        (B, N, N) log-prior values (0 at the mean).
    """
    d = centres_xz_m[None] - mean_xz_m[:, None, None].to(centres_xz_m.dtype)
    return -(d * d).sum(-1) / (2 * sigma_m**2)
