"""Configuration of the synthetic scene generator (``configs/synth.toml``).

Three frozen sections — :class:`WorldConfig` (roads and traffic), :class:`RenderConfig`
(camera image) and :class:`OutputConfig` (what is written) — read with
:func:`bevcore.tomlconfig.dataclass_from_dict`, so unknown keys are errors. Ranges are
``(low, high)`` tuples drawn uniformly once per scene; ``*_choices`` tuples are drawn from
uniformly (repeat a value to weight it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from bevcore.constants import KITTI_CAMERA_HEIGHT_M
from bevcore.errors import BevappsError, InputFormatError
from bevcore.ranges import check_ranges
from bevcore.tomlconfig import dataclass_from_dict, load_toml

__all__ = ["OutputConfig", "RenderConfig", "SynthConfig", "WorldConfig", "load_synth_config"]


def _check_range(owner: str, name: str, value: tuple[float, ...], lo: float = -math.inf, hi: float = math.inf) -> None:
    if len(value) != 2 or not (lo <= value[0] <= value[1] <= hi):
        raise BevappsError(f"{owner}.{name} must be a (low, high) pair with {lo} <= low <= high <= {hi}, got {value!r}")


def _check_positive(owner: str, name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise BevappsError(f"{owner}.{name} must be a positive number, got {value!r}")


def _check_probability(owner: str, name: str, value: float) -> None:
    if not (0.0 <= value <= 1.0):
        raise BevappsError(f"{owner}.{name} must be a probability in [0, 1], got {value!r}")


@dataclass(frozen=True)
class WorldConfig:
    """Roads, traffic and the ego vehicle. Distances in metres, speeds in m/s, rates per second."""

    # -- roads
    lane_width_m: tuple[float, float] = (2.9, 3.6)
    forward_lanes_choices: tuple[int, ...] = (1, 1, 2)
    backward_lanes_choices: tuple[int, ...] = (0, 1, 1, 1, 2)
    sidewalk_width_m: tuple[float, float] = (1.5, 3.5)
    parking_probability: float = 0.5
    parking_width_m: float = 2.2
    parked_gap_m: tuple[float, float] = (1.0, 12.0)
    parked_empty_probability: float = 0.3
    parked_empty_m: tuple[float, float] = (15.0, 80.0)
    straight_length_m: tuple[float, float] = (50.0, 160.0)
    curve_probability: float = 0.45
    curve_radius_m: tuple[float, float] = (35.0, 200.0)
    curve_angle_rad: tuple[float, float] = (0.25, 1.4)
    junction_probability: float = 0.7
    t_junction_share: float = 0.4
    junction_angle_jitter_rad: float = 0.25
    cross_lane_width_m: tuple[float, float] = (2.8, 3.4)
    cross_arm_length_m: float = 70.0
    turn_radius_m: float = 7.0
    # -- traffic
    speed_limit_mps: tuple[float, float] = (11.0, 18.0)
    cross_speed_limit_mps: tuple[float, float] = (8.0, 13.0)
    desired_speed_sigma: float = 0.12
    flow_per_lane_vps: tuple[float, float] = (0.04, 0.22)
    cross_flow_vps: tuple[float, float] = (0.02, 0.1)
    turn_probability: float = 0.3
    lane_change_rate_per_s: float = 0.02
    lane_change_duration_s: float = 3.5
    speed_change_rate_per_s: float = 0.05
    signal_cycle_s: tuple[float, float] = (30.0, 60.0)
    main_green_share: tuple[float, float] = (0.6, 0.8)
    car_share: float = 0.86
    van_share: float = 0.10
    truck_share: float = 0.04
    # -- ego
    ego_speed_factor: tuple[float, float] = (0.7, 1.0)
    camera_height_m: float = KITTI_CAMERA_HEIGHT_M  # 1.65
    camera_forward_offset_m: float = 0.8
    warmup_s: float = 25.0

    def __post_init__(self) -> None:
        o = "WorldConfig"
        for name in ("lane_width_m", "sidewalk_width_m", "parked_gap_m", "parked_empty_m", "straight_length_m",
                     "curve_radius_m", "curve_angle_rad", "cross_lane_width_m", "speed_limit_mps",
                     "cross_speed_limit_mps", "flow_per_lane_vps", "cross_flow_vps", "signal_cycle_s",
                     "ego_speed_factor"):
            _check_range(o, name, getattr(self, name), lo=0.0)
        _check_range(o, "main_green_share", self.main_green_share, 0.1, 0.9)
        _check_range(o, "curve_angle_rad", self.curve_angle_rad, 0.0, math.pi / 2 * 1.5)
        if self.lane_width_m[0] < 2.0:
            raise BevappsError(f"WorldConfig.lane_width_m must be at least 2 m wide, got {self.lane_width_m!r}")
        if self.straight_length_m[0] < 40.0:
            raise BevappsError(f"WorldConfig.straight_length_m must start at 40 m or more, got {self.straight_length_m!r}")
        if self.curve_radius_m[0] < 20.0:
            raise BevappsError(f"WorldConfig.curve_radius_m must start at 20 m or more, got {self.curve_radius_m!r}")
        if not self.forward_lanes_choices or any(n < 1 or n > 4 for n in self.forward_lanes_choices):
            raise BevappsError(f"WorldConfig.forward_lanes_choices must list lane counts 1..4, got {self.forward_lanes_choices!r}")
        if not self.backward_lanes_choices or any(n < 0 or n > 4 for n in self.backward_lanes_choices):
            raise BevappsError(f"WorldConfig.backward_lanes_choices must list lane counts 0..4, got {self.backward_lanes_choices!r}")
        for name in ("parking_probability", "parked_empty_probability", "curve_probability", "junction_probability",
                     "t_junction_share", "turn_probability"):
            _check_probability(o, name, getattr(self, name))
        for name in ("parking_width_m", "cross_arm_length_m", "turn_radius_m", "lane_change_duration_s",
                     "camera_height_m"):
            _check_positive(o, name, getattr(self, name))
        for name in ("desired_speed_sigma", "lane_change_rate_per_s", "speed_change_rate_per_s", "warmup_s",
                     "junction_angle_jitter_rad", "camera_forward_offset_m", "car_share", "van_share", "truck_share"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise BevappsError(f"{o}.{name} must be a non-negative number, got {getattr(self, name)!r}")
        if self.car_share + self.van_share + self.truck_share <= 0:
            raise BevappsError("WorldConfig.car_share + van_share + truck_share must be positive")
        check_ranges(o, self, {
            "warmup_s": (0.0, 600.0, "s"), "camera_height_m": (0.2, 10.0, "m"),
            "camera_forward_offset_m": (0.0, 10.0, "m"), "parking_width_m": (1.0, 10.0, "m"),
            "cross_arm_length_m": (10.0, 1000.0, "m"), "turn_radius_m": (1.0, 200.0, "m"),
            "lane_change_duration_s": (0.1, 60.0, "s"), "lane_change_rate_per_s": (0.0, 10.0, "per s"),
            "speed_change_rate_per_s": (0.0, 10.0, "per s"), "desired_speed_sigma": (0.0, 1.0, "(a fraction)"),
            "junction_angle_jitter_rad": (0.0, math.pi / 4, "rad")})
        for name, hi in (("straight_length_m", 10_000.0), ("curve_radius_m", 10_000.0), ("parked_empty_m", 10_000.0),
                         ("parked_gap_m", 1000.0), ("speed_limit_mps", 70.0), ("cross_speed_limit_mps", 70.0),
                         ("flow_per_lane_vps", 10.0), ("cross_flow_vps", 10.0), ("signal_cycle_s", 3600.0),
                         ("lane_width_m", 10.0), ("sidewalk_width_m", 50.0), ("cross_lane_width_m", 10.0)):
            _check_range(o, name, getattr(self, name), lo=0.0, hi=hi)


#: The ground raster of :class:`RenderConfig` is held in memory a few times over: at most this many cells.
MAX_GROUND_CELLS = 5e7


@dataclass(frozen=True)
class RenderConfig:
    """Camera image. ``image_scale`` scales KITTI's 1242×375 image and P2 (tests use small ones)."""

    image_scale: float = 1.0
    ground_res_m: float = 0.08
    ground_half_width_m: float = 45.0
    ground_far_m: float = 140.0
    fog_distance_m: tuple[float, float] = (50.0, 140.0)
    exposure: tuple[float, float] = (0.75, 1.2)
    min_visible_px: float = 100.0
    max_label_distance_m: float = 65.0
    png_compression: int = 1

    def __post_init__(self) -> None:
        o = "RenderConfig"
        if not (0.05 <= self.image_scale <= 2.0):
            raise BevappsError(f"RenderConfig.image_scale must lie in [0.05, 2], got {self.image_scale!r}")
        for name in ("ground_res_m", "ground_half_width_m", "ground_far_m", "max_label_distance_m"):
            _check_positive(o, name, getattr(self, name))
        _check_range(o, "fog_distance_m", self.fog_distance_m, lo=1.0, hi=1e6)
        _check_range(o, "exposure", self.exposure, lo=0.1, hi=3.0)
        if not (self.min_visible_px >= 1):
            raise BevappsError(f"RenderConfig.min_visible_px must be >= 1, got {self.min_visible_px!r}")
        if not (0 <= self.png_compression <= 9):
            raise BevappsError(f"RenderConfig.png_compression must be 0..9, got {self.png_compression!r}")
        if self.ground_far_m < 45.0 or self.ground_half_width_m < 21.0:
            raise BevappsError("RenderConfig.ground_far_m must be >= 45 m and ground_half_width_m >= 21 m "
                               f"(the ground raster must cover the BEV grid), got {self.ground_far_m!r}, "
                               f"{self.ground_half_width_m!r}")
        check_ranges(o, self, {"ground_res_m": (0.01, 2.0, "m"), "ground_half_width_m": (21.0, 1000.0, "m"),
                               "ground_far_m": (45.0, 2000.0, "m"), "min_visible_px": (1.0, 1e7, "px"),
                               "max_label_distance_m": (1.0, 1000.0, "m")})
        cells = 2 * self.ground_half_width_m * self.ground_far_m / self.ground_res_m ** 2
        if cells > MAX_GROUND_CELLS:
            raise BevappsError(f"RenderConfig: the ground raster (2 ground_half_width_m × ground_far_m at "
                               f"ground_res_m) would be {cells:.3g} cells; at most {MAX_GROUND_CELLS:g} (a coarser "
                               "ground_res_m or a smaller extent)")


@dataclass(frozen=True)
class OutputConfig:
    """What :func:`bevapps.synth.writer.write_dataset` writes."""

    grid_size: int = 128
    range_m: float = 40.0
    val_scenes: int = 1
    images: bool = True
    bev: bool = True

    def __post_init__(self) -> None:
        if self.grid_size < 8:
            raise BevappsError(f"OutputConfig.grid_size must be >= 8, got {self.grid_size!r}")
        _check_positive("OutputConfig", "range_m", self.range_m)
        if self.val_scenes < 0:
            raise BevappsError(f"OutputConfig.val_scenes must be >= 0, got {self.val_scenes!r}")
        check_ranges("OutputConfig", self, {"grid_size": (8, 4096, "cells"), "range_m": (1.0, 1000.0, "m"),
                                            "val_scenes": (0, 100_000, "scenes")})


@dataclass(frozen=True)
class SynthConfig:
    """The whole generator: ``[world]``, ``[render]``, ``[output]``."""

    world: WorldConfig = field(default_factory=WorldConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: {g.name: getattr(getattr(self, f.name), g.name) for g in fields(getattr(self, f.name))}
                for f in fields(self)}


def load_synth_config(path: str | Path | None) -> SynthConfig:
    """Read ``path`` (TOML) into a :class:`SynthConfig`; ``None`` gives the defaults.

    Args:
        path: the TOML file (keys as the fields of :class:`SynthConfig`), or None.

    Returns:
        The configuration.

    Raises:
        InputFormatError: naming the file, if it is missing, unreadable, not valid TOML, or has
            an unknown key, a value of the wrong type or a value :class:`SynthConfig` refuses.
    """
    if path is None:
        return SynthConfig()
    data = load_toml(path)
    if not isinstance(data, dict):  # pragma: no cover - tomllib always returns a dict
        raise InputFormatError("expected a TOML table", path)
    return dataclass_from_dict(SynthConfig, data, Path(path))
