"""The residual read-out of the ConvLSTM-ENet forecaster: a sub-cell move of its prior.

With ``[model] offset_head = H > 0`` every step of a ``frame = "cv"`` model adds to its
scores a Gaussian log-prior whose centre is not fixed at the frame centre (the
constant-turn-rate point) but moved by the deviation this head predicts for the frame
being forecast: from the recurrent states (spatially averaged) and the observed track
expressed in its own heading frame (:func:`kinematic_features`), the head gives, along and
across the heading, the coefficients of ``t``, ``t²`` and ``t³`` (``t`` the time of that
frame after the last observed one, seconds); the deviation is that polynomial, turned into
(x, z) by the constant-turn-rate heading at that frame. The head's last layer starts at
zero, so an untrained model forecasts exactly its prior baseline; training learns the
deviation, in metres, with a position loss (:mod:`forecast.train.cached`).

Why an explicit move of the prior and not only the decoder's scores: a shift of the
target by a fraction of a 1.25 m cell is a tiny, badly conditioned change of 32 × 32
scores, while the soft-argmax of a Gaussian moves one-to-one with its centre, so the
gradient of a position loss reaches the deviation undiminished. Why a polynomial in time
and not a per-step increment: what CTRV gets wrong is mostly a speed error (∝ t), an
acceleration (∝ t²) and a change of yaw rate (∝ t² … t³); increments summed over 30 steps
let early noise compound (a first run with them moved away from the prior on both
validation sets within 50 iterations).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError

__all__ = ["CONTEXT_FEATURES", "KINEMATIC_FEATURES", "POLYNOMIAL_DEGREE", "ROAD_VIEW_SCALE", "HeadInput", "OffsetHead", "gaussian_log_prior", "kinematic_features"]


POLYNOMIAL_DEGREE = 3  # the deviation along and across the heading: c1 t + c2 t² + c3 t³
KINEMATIC_FEATURES = 23  # 9 velocities × (along, across) + speed + yaw rate + last offset (2) + 1
CONTEXT_FEATURES = 4  # the mean of each context channel (lane, obstacles, road, vehicles) of the last observed frame
# the road view's features enter the head scaled down: 360 of them beside 27 kinematic and context ones of order 1
# (an Adam step of the same size on every weight would otherwise move the hidden layer mostly by the road view)
ROAD_VIEW_SCALE = 0.1


@dataclass(frozen=True, eq=False)
class HeadInput:
    """What the offset head reads besides the recurrent states, fixed for a roll-out.

    kinematics: (B, K) :func:`kinematic_features`; heading_rad: (B,) heading of the frame's
    motion at the last observed frame; yaw_rate_rad: (B,) per frame (0 for straight frames);
    context: (B, 4) the mean of each context channel of the last observed frame (which
    layout channels a source fills: real KITTI here has no road, lane or obstacles, the
    synthetic scenes do; their traffic moves differently); road: (B, R) the context channels
    sampled ahead of the target in its heading frame (:func:`forecast.inputs.road_view.road_view`,
    flattened, times :data:`ROAD_VIEW_SCALE`), for a head built with ``road_dim = R``."""

    kinematics: Tensor
    heading_rad: Tensor
    yaw_rate_rad: Tensor
    context: Tensor | None = None
    road: Tensor | None = None
    # filled by OffsetHead.prepare, once per roll-out: the hidden layer's part from the inputs above
    # (B, H), the time basis (K, 3) and the rotations (B, K, 2, 2) of frames 0 … K − 1
    static_hidden: Tensor | None = None
    basis: Tensor | None = None
    rotations: Tensor | None = None
    road_gate: Tensor | None = None  # (B,) 1 where the road head applies (a source with a layout), else 0


def kinematic_features(history_xz_m: Tensor, velocity_xz_m: Tensor, frame_rate_hz: float,
                       anchor_xz_m: Tensor | None = None, context: Tensor | None = None) -> HeadInput:
    """The observed track in its own heading frame, for the offset head.

    Args:
        history_xz_m: (B, 10, 2) observed centres, metres.
        velocity_xz_m: (B, 2) metres per frame, or (B, 3) with the yaw rate (rad per frame),
            the frame's motion (:func:`forecast.network.moving_frame.fit_frame_motion`).
        frame_rate_hz: frames per second.
        anchor_xz_m: (B, 2) where the frame's path starts (default: the last centre).
        context: (B, 4) per context channel min(1, 10 × its mean) (:attr:`HeadInput.context`; default zeros).

    Returns:
        :class:`HeadInput` whose ``kinematics`` (B, 23) are, all of order 1: the 9
        frame-to-frame velocities along the heading minus the fitted speed and across it
        (m/s), the fitted speed (tens of m/s), the yaw rate (rad/s), the last centre's offset
        from the path's start along and across the heading (m) and a constant. They do not
        change when the whole track is turned (the head predicts in the same frame).

    Raises:
        BevappsError: not 10 observed centres.
    """
    if history_xz_m.ndim != 3 or history_xz_m.shape[1:] != (10, 2):
        raise BevappsError(f"the offset head reads 10 observed centres (B, 10, 2), got {tuple(history_xz_m.shape)}")
    v = velocity_xz_m[:, :2]
    w = velocity_xz_m[:, 2] if velocity_xz_m.shape[-1] == 3 else torch.zeros_like(v[:, 0])
    heading = torch.atan2(v[:, 1], v[:, 0])
    e1 = torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # (B, 2) along
    e2 = torch.stack([e1[:, 1], -e1[:, 0]], -1)  # across
    speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True) * frame_rate_hz  # m/s
    vel = (history_xz_m[:, 1:] - history_xz_m[:, :-1]) * frame_rate_hz  # (B, 9, 2) m/s
    along = (vel * e1[:, None]).sum(-1) - speed
    across = (vel * e2[:, None]).sum(-1)
    start = anchor_xz_m if anchor_xz_m is not None else history_xz_m[:, -1]
    last = history_xz_m[:, -1] - start
    kin = torch.cat([along, across, speed / 10.0, (w * frame_rate_hz)[:, None], (last * e1).sum(-1, keepdim=True),
                     (last * e2).sum(-1, keepdim=True), torch.ones_like(speed)], -1)
    ctx = context if context is not None else torch.zeros_like(kin[:, :CONTEXT_FEATURES])
    return HeadInput(kin.float(), heading.float(), w.float(), ctx.float())


class OffsetHead(nn.Module):
    """Recurrent states + the observed track → the deviation (B, 2) metres of the prior's centre.

    The deviation is predicted along and across the frame's heading at the step's frame
    (the constant-turn-rate heading ``heading + yaw_rate · index``) and rotated back to
    (x, z), so that what is learned does not depend on the direction of travel.

    With ``road_dim > 0`` (``[model] offset_road_view``) a second MLP of the same shape, the
    **road head** (``road_layers``), reads the same inputs plus the road view
    (:attr:`HeadInput.road`) and adds its polynomial coefficients to the first one's, but only
    for targets whose source fills a layout channel (lane, obstacles or road: the mean of one
    of them above zero). Real KITTI here has none, so there the head forecasts exactly as
    without the road head; its output layer starts at zero, so a road head added to a
    trained head (``--init``) starts as that head.

    Args:
        bottleneck_channels: channels of the bottleneck ConvLSTM's hidden state.
        skip_channels: channels of the N/4 skip ConvLSTM's hidden state.
        hidden: width of each hidden layer.
        scale_m: metres per unit of the output layer.
        kinematic_dim: size of :func:`kinematic_features`' vector.
        road_dim: size of :attr:`HeadInput.road` (0: no road head, the heads before it).

    The hidden layers' columns are, in order: the states, the kinematics, the context means,
    (the road head only) the road view, and the time of the step.
    """

    def __init__(self, bottleneck_channels: int, skip_channels: int, hidden: int, scale_m: float,
                 kinematic_dim: int = KINEMATIC_FEATURES, road_dim: int = 0) -> None:
        super().__init__()
        self.scale_m = float(scale_m)
        self.road_dim = int(road_dim)
        base = bottleneck_channels + skip_channels + kinematic_dim + CONTEXT_FEATURES + 1
        self.layers = _mlp(base, hidden)
        self.road_layers = _mlp(base + self.road_dim, hidden) if self.road_dim else None

    def prepare(self, head_input: HeadInput, frame_rate_hz: float = KITTI_FRAME_RATE_HZ, frames: int = 64) -> HeadInput:
        """What does not change during a roll-out, computed once.

        The hidden layers' part from the kinematics, context (and road view), the road head's
        gate, the time basis ``scale_m · (t, t², t³)`` (t seconds after the last observed
        frame) and the rotation from (along, across) to (x, z) of frames 0 … ``frames`` − 1.

        Args:
            head_input: the roll-out's :class:`HeadInput` (:func:`kinematic_features`).
            frame_rate_hz: frames per second (the time of frame k is ``k / frame_rate_hz``).
            frames: number of frames the basis and rotations cover.

        Returns:
            A copy of ``head_input`` with ``static_hidden`` (B, H) (with a road head: (B, 2H), the
            road head's part after the first's and its gate in ``road_gate`` (B,)), ``basis``
            (frames, 3) metres and ``rotations`` (B, frames, 2, 2) filled in.

        Raises:
            BevappsError: a head with a road view given no (or another size of) ``head_input.road``.
        """
        lin = self.layers[0]
        kin = head_input.kinematics.to(lin.weight.dtype)
        ctx = head_input.context if head_input.context is not None else kin.new_zeros(kin.shape[0], CONTEXT_FEATURES)
        ctx = ctx.to(kin.dtype)
        k0 = lin.in_features - kin.shape[1] - CONTEXT_FEATURES - 1  # the states' columns come first
        static = torch.addmm(lin.bias, torch.cat([kin, ctx], 1), lin.weight[:, k0:-1].t())
        gate = None
        if self.road_layers is not None:
            road = head_input.road
            if road is None or road.shape != (kin.shape[0], self.road_dim):
                raise BevappsError(f"this offset head reads a road view of {self.road_dim} features per target, got "
                                   f"{None if road is None else tuple(road.shape)}")
            rl = self.road_layers[0]
            static = torch.cat([static, torch.addmm(rl.bias, torch.cat([kin, ctx, road.to(kin.dtype)], 1),
                                                    rl.weight[:, k0:-1].t())], 1)
            gate = (ctx[:, :3].sum(1) > 0).to(kin.dtype)  # lane, obstacles, road: a source with a layout
        t = torch.arange(frames, dtype=kin.dtype, device=kin.device) / frame_rate_hz
        basis = torch.stack([t**p for p in range(1, POLYNOMIAL_DEGREE + 1)], -1) * self.scale_m  # (K, 3)
        th = head_input.heading_rad.to(kin.dtype)[:, None] + head_input.yaw_rate_rad.to(kin.dtype)[:, None] * \
            torch.arange(frames, dtype=kin.dtype, device=kin.device)
        c, s = torch.cos(th), torch.sin(th)
        # along e1 = (cos, sin), across e2 = (sin, −cos): (x, z) = R (along, across)
        rot = torch.stack([torch.stack([c, s], -1), torch.stack([s, -c], -1)], -2)  # (B, K, 2, 2)
        return dataclasses.replace(head_input, static_hidden=static, basis=basis, rotations=rot, road_gate=gate)

    def coefficients(self, states: Tensor, head_input: HeadInput, time_fraction: Tensor | float) -> Tensor:
        """The polynomial's coefficients along and across the heading.

        Args:
            states: (B, S) or (B, K, S) spatial means of the two hidden states (K steps at once).
            head_input: the roll-out's prepared :class:`HeadInput` (:meth:`prepare`).
            time_fraction: the step's frame index / 30, a number or (K,) for (B, K, S) states.

        Returns:
            (B, [K,] 2, 3) coefficients (units of ``scale_m`` metres).
        """
        hi, n = head_input, states.shape[-1]
        tf = torch.as_tensor(time_fraction, dtype=states.dtype, device=states.device)
        static = hi.static_hidden if states.ndim == 2 else hi.static_hidden[:, None]
        tf = tf if states.ndim == 2 else tf.view(1, -1, 1)
        coeff = _mlp_out(self.layers, states, static[..., :self.layers[0].out_features], tf, n)
        if self.road_layers is not None:
            gate = hi.road_gate if states.ndim == 2 else hi.road_gate[:, None]
            road = _mlp_out(self.road_layers, states, static[..., self.layers[0].out_features:], tf, n)
            coeff = coeff + gate[..., None] * road
        return coeff.unflatten(-1, (2, POLYNOMIAL_DEGREE))

    def forward(self, h_bottleneck: Tensor, h_skip: Tensor, head_input: HeadInput, frame_index: int,
                frame_rate_hz: float = KITTI_FRAME_RATE_HZ) -> Tensor:
        """The deviation of the prior's centre from the frame centre for one predicted frame.

        Args:
            h_bottleneck: (B, Cb, n, n) float hidden state of the bottleneck ConvLSTM.
            h_skip: (B, Cs, m, m) float hidden state of the N/4 skip ConvLSTM.
            head_input: the roll-out's :class:`HeadInput`, best through :meth:`prepare` (prepared
                here when it is not, or does not cover ``frame_index``).
            frame_index: frames after the last observed one of the frame being predicted.
            frame_rate_hz: frames per second.

        Returns:
            (B, 2) float deviation ``(x, z)``, metres.
        """
        hi = head_input
        if hi.static_hidden is None or hi.basis is None or hi.rotations is None or frame_index >= hi.basis.shape[0]:
            hi = self.prepare(head_input, frame_rate_hz, max(64, frame_index + 1))
        states = torch.cat([h_bottleneck.mean((-2, -1)), h_skip.mean((-2, -1))], 1)
        coeff = self.coefficients(states, hi, frame_index / 30.0)
        out = coeff @ hi.basis[frame_index]  # (B, 2) along, across, metres
        return (hi.rotations[:, frame_index] @ out[:, :, None])[:, :, 0]


def _mlp(inputs: int, hidden: int) -> nn.Sequential:
    """Linear → ReLU → Linear to the 2 × 3 coefficients, the last layer zero (the untrained head adds nothing)."""
    layers = nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, 2 * POLYNOMIAL_DEGREE))
    nn.init.zeros_(layers[2].weight)
    nn.init.zeros_(layers[2].bias)
    return layers


def _mlp_out(layers: nn.Sequential, states: Tensor, static: Tensor, time_fraction: Tensor, n: int) -> Tensor:
    """One MLP's output from the states (…, n), its prepared static part and the time column."""
    w = layers[0].weight
    bias = static + time_fraction * w[:, -1]
    h = torch.addmm(bias, states, w[:, :n].t()) if states.ndim == 2 else bias + states @ w[:, :n].t()
    return layers[2](torch.relu(h))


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
