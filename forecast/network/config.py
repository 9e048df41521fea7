"""The ``[model]`` configuration of the ConvLSTM-ENet forecaster and its numeric constants.

:class:`ForecastModelConfig` is what a checkpoint stores as its ``config`` and what
``configs/forecast.toml``'s ``[model]`` table fills; the network is :mod:`forecast.network.model`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from typing import Any

import numpy as np

from bevcore.constants import KITTI_FRAME_RATE_HZ
from bevcore.errors import BevappsError, InputFormatError
from bevcore.ranges import check_ranges
from forecast.network.enet import ENetConfig, parse_block
from forecast.inputs.adapter import CHANNELS
from layout.grid import BevGrid

__all__ = [
    "FLOAT32_TINY",
    "FRAMES",
    "FRAME_VELOCITIES",
    "HEADS",
    "POSITION_ESTIMATORS",
    "TINY",
    "TINY_BELOW",
    "ForecastModelConfig",
]

POSITION_ESTIMATORS = ("argmax", "soft-argmax", "local-soft-argmax")
FRAMES = ("grid", "cv")
FRAME_VELOCITIES = ("last-frames", "least-squares", "ctrv")
HEADS = ("grid", "pooled")
FLOAT32_TINY = float(np.finfo(np.float32).tiny)
TINY = 1e-30  # below float32's smallest normal number (1.2e-38) only after a few products
# the largest float32 below float32(TINY): for float32 x, ``x > TINY_BELOW`` ⇔ ``x >= TINY``
TINY_BELOW = float(np.nextafter(np.float32(TINY), np.float32(0)))


@dataclass(frozen=True)
class ForecastModelConfig:
    """The ``[model]`` section of ``configs/forecast.toml``.

    grid_size / grid_range_m: the BEV grid the model runs on (:class:`BevGrid`; side a
    multiple of 8; the adapter's native grid). The input is the adapter's five channels
    (:data:`forecast.inputs.adapter.CHANNELS`, target first). widths … dropout: the ENet
    (:class:`ENetConfig`).
    lstm_kernel: ConvLSTM gate kernel. input_pool: the network runs on the inputs
    average-pooled by this factor and its scores are bilinearly upsampled back to the grid
    (1 = full resolution; 2 quarters the cost, the heatmaps stay on the grid). position: how positions are read from heatmaps.
    frame_rate_hz: time step of the roll-out (KITTI: 10 Hz).
    frame: where the network looks. ``"grid"``: every step on the input grid itself.
    ``"cv"`` (default): every step on a copy of the grid translated so that its centre
    follows the target's constant-velocity extrapolation (velocity = mean displacement of
    the target channel's centre over the last ``frame_velocity_frames`` observed frames);
    the network then predicts where the target deviates from constant velocity, and a
    target never leaves the network's view because the input grid ends.
    frame_velocity: how the ``"cv"`` frame's motion is fitted. ``"last-frames"`` (the
    checkpoints before it had the option): anchored at the last observed centre, velocity
    = mean displacement over the last ``frame_velocity_frames`` frames.
    ``"least-squares"``: a least-squares straight line through *all* observed centres,
    anchored at its point at the last frame (:func:`forecast.baselines.least_squares_velocity`,
    the strongest constant-velocity baseline), so the untrained model is that baseline.
    ``"ctrv"``: the frame follows the constant-turn-rate fit of the observed centres
    (:func:`forecast.baselines.constant_turn_rate`: speed and heading at the last frame, yaw
    rate), an arc instead of a line, so the untrained model is the CTRV baseline.
    head: where the scores live. ``"grid"`` (the checkpoints before the option): upsampled
    back to the input grid, every step's softmax, feedback and read-out on N × N cells.
    ``"pooled"``: on the pooled grid the network runs on (N/p cells a side,
    :attr:`ConvLSTMENet.head_grid`): the softmax, the fed-back heatmap and the soft-argmax
    read-out (sub-cell: the expectation of the cell centres) stay there, so no step touches
    N × N maps; :meth:`Forecast.grid_heatmaps` still gives N × N maps on the input grid.
    Needs ``frame = "cv"``.
    prior_sigma_m: ``"cv"`` only: a Gaussian log-prior of this sigma at the frame centre is
    added to the scores, and the output layer starts at zero, so an untrained network *is*
    the constant-velocity forecast and training learns the correction (0 = no prior).
    offset_head: hidden width of the residual read-out (:class:`forecast.network.offset_head.OffsetHead`;
    0 = none, the checkpoints before it). With it, every step moves the prior's centre from
    the frame centre by a learned sub-cell deviation (a polynomial in time whose
    coefficients the head reads from the recurrent states and the observed track),
    ``offset_scale_m`` metres per unit of the head's output; the head's last layer starts
    at zero, so the untrained model is still exactly its prior.
    offset_road_view: the offset head also reads the context channels of the last observed
    frame sampled on a heading-aligned pattern ahead of the target
    (:func:`forecast.inputs.road_view.road_view`; False: the checkpoints before it, channel means only).
    """

    grid_size: int = 128
    grid_range_m: float = 40.0
    widths: tuple[int, ...] = (8, 16, 32)
    stage1_blocks: tuple[str, ...] = ("regular",)
    stage2_blocks: tuple[str, ...] = ("regular", "dilated2", "asymmetric5", "dilated4")
    decoder_blocks: tuple[int, ...] = (1, 1)
    projection_ratio: int = 4
    dropout: float = 0.0
    lstm_kernel: int = 3
    input_pool: int = 2
    position: str = "soft-argmax"
    soft_argmax_radius_cells: int = 3
    frame_rate_hz: float = KITTI_FRAME_RATE_HZ
    frame: str = "cv"
    frame_velocity_frames: int = 3
    prior_sigma_m: float = 2.0
    frame_velocity: str = "last-frames"
    head: str = "grid"
    offset_head: int = 0
    offset_scale_m: float = 0.1
    offset_road_view: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(self.widths))
        object.__setattr__(self, "decoder_blocks", tuple(self.decoder_blocks))
        object.__setattr__(self, "stage1_blocks", tuple(self.stage1_blocks))
        object.__setattr__(self, "stage2_blocks", tuple(self.stage2_blocks))
        grid = self.grid  # validates size / range
        if not isinstance(self.input_pool, int) or self.input_pool < 1:
            raise BevappsError(f"model.input_pool must be a positive integer, got {self.input_pool!r}")
        if grid.size % (8 * self.input_pool):
            raise BevappsError(f"model.grid_size must be a multiple of 8 × input_pool = {8 * self.input_pool} "
                               f"(three 2× poolings after the input pooling), got {grid.size}")
        if self.position not in POSITION_ESTIMATORS:
            raise BevappsError(f"unknown model.position {self.position!r}; valid: {', '.join(POSITION_ESTIMATORS)}")
        if not isinstance(self.lstm_kernel, int) or self.lstm_kernel < 1 or self.lstm_kernel % 2 == 0:
            raise BevappsError(f"model.lstm_kernel must be a positive odd integer, got {self.lstm_kernel!r}")
        if self.soft_argmax_radius_cells < 0:
            raise BevappsError(f"model.soft_argmax_radius_cells must be >= 0, got {self.soft_argmax_radius_cells}")
        if not self.frame_rate_hz > 0:
            raise BevappsError(f"model.frame_rate_hz must be > 0, got {self.frame_rate_hz}")
        if self.frame not in FRAMES:
            raise BevappsError(f"unknown model.frame {self.frame!r}; valid: {', '.join(FRAMES)}")
        if not isinstance(self.frame_velocity_frames, int) or self.frame_velocity_frames < 1:
            raise BevappsError(f"model.frame_velocity_frames must be a positive integer, "
                               f"got {self.frame_velocity_frames!r}")
        if self.frame_velocity not in FRAME_VELOCITIES:
            raise BevappsError(f"unknown model.frame_velocity {self.frame_velocity!r}; "
                               f"valid: {', '.join(FRAME_VELOCITIES)}")
        if self.head not in HEADS:
            raise BevappsError(f"unknown model.head {self.head!r}; valid: {', '.join(HEADS)}")
        if self.head == "pooled" and self.frame != "cv":
            raise BevappsError("model.head = 'pooled' needs model.frame = 'cv'")
        if not self.prior_sigma_m >= 0:
            raise BevappsError(f"model.prior_sigma_m must be >= 0, got {self.prior_sigma_m}")
        if not isinstance(self.offset_head, int) or self.offset_head < 0:
            raise BevappsError(f"model.offset_head must be an integer >= 0 (hidden width; 0 = none), "
                               f"got {self.offset_head!r}")
        if self.offset_head and (self.frame != "cv" or self.head != "pooled" or not self.prior_sigma_m > 0):
            raise BevappsError("model.offset_head needs frame = 'cv', head = 'pooled' and prior_sigma_m > 0 "
                               "(it moves the prior's centre)")
        if not isinstance(self.offset_road_view, bool) or (self.offset_road_view and not self.offset_head):
            raise BevappsError(f"model.offset_road_view must be true or false, and true only with offset_head > 0; "
                               f"got {self.offset_road_view!r} (offset_head {self.offset_head})")
        if not self.offset_scale_m > 0:
            raise BevappsError(f"model.offset_scale_m must be > 0, got {self.offset_scale_m}")
        check_ranges("ForecastModelConfig", self, {
            "grid_size": (8, 4096, "cells"), "grid_range_m": (1.0, 1000.0, "m"), "projection_ratio": (1, 64, ""),
            "dropout": (0.0, 0.99, "(a probability)"), "lstm_kernel": (1, 15, "cells"), "input_pool": (1, 64, "cells"),
            "soft_argmax_radius_cells": (0, 64, "cells"), "frame_rate_hz": (0.1, 1000.0, "Hz"),
            "frame_velocity_frames": (1, 100, "frames"), "prior_sigma_m": (0.0, 100.0, "m"),
            "offset_head": (0, 4096, "hidden units"), "offset_scale_m": (1e-4, 100.0, "m")})
        for b in (*self.stage1_blocks, *self.stage2_blocks):
            parse_block(b)
        self.enet_config()  # validates widths etc.

    @property
    def grid(self) -> BevGrid:
        return BevGrid(self.grid_size, self.grid_range_m)

    @property
    def head_grid(self) -> BevGrid:
        """The grid of the scores and heatmaps: the input grid, or the pooled one (``head = "pooled"``)."""
        if self.head == "pooled":
            return BevGrid(self.grid_size // self.input_pool, self.grid_range_m)
        return self.grid

    @property
    def in_channels(self) -> int:
        return len(CHANNELS)

    @property
    def time_step_s(self) -> float:
        return 1.0 / self.frame_rate_hz

    def enet_config(self) -> ENetConfig:
        return ENetConfig(in_channels=self.in_channels, out_channels=1, widths=self.widths,  # type: ignore[arg-type]
                          stage1_blocks=self.stage1_blocks, stage2_blocks=self.stage2_blocks,
                          decoder_blocks=self.decoder_blocks,  # type: ignore[arg-type]
                          projection_ratio=self.projection_ratio, dropout=self.dropout)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | PathLike | None = None) -> "ForecastModelConfig":
        """Checkpoint config → config (lists become tuples); unknown keys and bad values name the file.

        Args:
            d: the checkpoint's ``config`` entry (:meth:`to_dict`).
            path: the checkpoint file, for error messages.

        Returns:
            The validated :class:`ForecastModelConfig`.

        Raises:
            InputFormatError: unknown keys (listing the valid ones) or a value the config rejects.
        """
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(valid))
        if unknown:
            raise InputFormatError(f"model config has unknown key(s) {', '.join(unknown)} (another architecture "
                                   f"or a newer version?); valid keys: {', '.join(valid)}", path)
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
        except (BevappsError, TypeError) as exc:
            raise InputFormatError(f"bad model config: {exc}", path) from None
