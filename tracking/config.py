"""The tracker's settings and its named presets (``paper``, ``default``, ``monolayout``).

Knob names follow the IoU tracker (Bochinski et al. 2017: ``sigma_l``, ``sigma_h``,
``sigma_iou``), SORT (``max_age``, ``min_hits``) and ByteTrack (a second association pass
for low-score blobs) where they mean the same.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from bevcore.constants import KITTI_CAMERA_HEIGHT_M
from bevcore.errors import BevappsError
from bevcore.ranges import check_ranges
from tracking.associate import ASSOCIATIONS
from tracking.blobs import BlobConfig

__all__ = ["MOTION_MODELS", "PRESETS", "TrackerConfig", "preset"]

MOTION_MODELS = ("none", "kalman")

#: The physical range of each numeric setting (bevcore.ranges): beyond it a value is a typo, not a choice.
TRACKER_RANGES = {
    "min_hits": (1, 1000, "frames"),
    "max_age": (0, 1000, "frames"),
    "frame_rate_hz": (0.1, 1000.0, "Hz"),
    "process_noise": (1e-6, 1e4, "m²/s³"),
    "measurement_noise_m": (1e-4, 100.0, "m"),
    "camera_height_m": (0.2, 10.0, "m"),
    "distance_gate_m": (0.0, 100.0, "m"),
}


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (see ``configs/tracking.toml`` for a documented file); every value is
    checked on construction and a bad one raises :class:`~bevcore.errors.BevappsError` naming it.

    association: ``"greedy-iou"`` (the paper's maximum-overlap association) or
    ``"hungarian-iou"``. sigma_iou: minimum mask IoU of a match. sigma_l: blobs whose
    score is below it are ignored. sigma_high: blobs scoring at least this are associated
    first and may start tracks; blobs between sigma_l and sigma_high are only matched to
    the tracks that the first pass left, in a second pass (ByteTrack's low-score recovery),
    and never start a track (0: one pass over every blob). sigma_h: a track is confirmed
    only when its mean blob score reaches it (track-level confidence). sigma_report: a
    confirmed track's box is reported in a frame only when its blob scores at least this
    (the low-score blobs below it still keep the track alive). min_hits: matched frames
    before a track is confirmed. max_age: frames a track survives without a match
    (coasting on its prediction; not reported). motion: ``"none"`` (the previous mask as
    it was) or ``"kalman"`` (a constant-velocity Kalman filter shifts the mask to the
    predicted centre). ego_motion: warp previous masks and states into the current frame
    when the caller passes the ego motion. frame_rate_hz: for the Kalman filter's time
    step. process_noise / measurement_noise_m: Kalman filter noise (acceleration spectral
    density in m²/s³, position noise standard deviation in m). camera_height_m: height of
    the camera above the road, for ego-motion warping. distance_gate_m: a second stage of
    each pass matches what IoU left by predicted-centre distance up to this (0 = off).
    reidentify: a confirmed track that ended is kept at its predicted ground position, and
    a new track confirmed within the gate of that prediction takes its id
    (:mod:`tracking.reid`; needs the Kalman filter).
    """

    association: str = "hungarian-iou"
    sigma_iou: float = 0.05
    sigma_l: float = 0.0
    sigma_high: float = 0.0
    sigma_h: float = 0.0
    sigma_report: float = 0.0
    min_hits: int = 1
    max_age: int = 0
    motion: str = "none"
    ego_motion: bool = False
    frame_rate_hz: float = 10.0
    process_noise: float = 4.0
    measurement_noise_m: float = 0.15
    camera_height_m: float = KITTI_CAMERA_HEIGHT_M
    distance_gate_m: float = 0.0
    reidentify: bool = False
    blobs: BlobConfig = field(default_factory=BlobConfig)

    def __post_init__(self) -> None:
        if self.association not in ASSOCIATIONS:
            raise BevappsError(f"unknown association {self.association!r}; valid: {', '.join(ASSOCIATIONS)}")
        if self.motion not in MOTION_MODELS:
            raise BevappsError(f"unknown motion model {self.motion!r}; valid: {', '.join(MOTION_MODELS)}")
        if not 0.0 <= self.sigma_iou <= 1.0:
            raise BevappsError(f"sigma_iou must be in [0, 1], got {self.sigma_iou}")
        for name in ("sigma_l", "sigma_high", "sigma_h", "sigma_report"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise BevappsError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.min_hits < 1 or self.max_age < 0:
            raise BevappsError(f"need min_hits >= 1 and max_age >= 0, got {self.min_hits}, {self.max_age}")
        if self.reidentify and self.motion != "kalman":
            raise BevappsError("reidentify needs motion = \"kalman\" (the lost tracks' velocity and covariance)")
        if self.distance_gate_m < 0:
            raise BevappsError(f"distance_gate_m must be >= 0, got {self.distance_gate_m}")
        if self.frame_rate_hz <= 0 or self.process_noise <= 0 or self.measurement_noise_m <= 0:
            raise BevappsError("frame_rate_hz, process_noise and measurement_noise_m must be positive")
        check_ranges("TrackerConfig", self, TRACKER_RANGES)


#: Named configurations. ``paper``: MonoLayout's method and nothing else — connected
#: components and greedy max-IoU between consecutive frames. ``default``: see docs/tracking.md
#: for what each option adds and the measurements behind the choice.
PRESETS: dict[str, TrackerConfig] = {
    "paper": TrackerConfig(association="greedy-iou", sigma_iou=1e-9, min_hits=1, max_age=0),
    "default": TrackerConfig(
        association="hungarian-iou",
        sigma_iou=0.05,
        sigma_h=0.797,  # the occupancy of a raw PointRCNN score of 4 (bevapps.sources.score_to_occupancy)
        sigma_high=0.797,  # blobs below the confirmation score only extend tracks (second pass)
        min_hits=3,
        max_age=3,
        motion="kalman",
        ego_motion=True,
        distance_gate_m=2.5,
        reidentify=True,
        blobs=BlobConfig(split="size-prior", edge_completion=True, score="peak", vehicle_class="footprint",
                         footprint="moments"),
    ),
}
#: ``monolayout``: the default preset for the packaged layout network's vehicle layouts
#: (``bevapps track --source monolayout``), which are softer than rasterised boxes: cells count as
#: occupied above 0.8 and a track is confirmed when its blobs' peak occupancy averages 0.9, without
#: the default preset's re-identification of lost tracks. Everything else is the default preset.
#: Chosen on the network's validation scenes (layout/weights/MODEL_CARD.md).
PRESETS["monolayout"] = replace(PRESETS["default"], sigma_h=0.9, reidentify=False,
                                blobs=replace(PRESETS["default"].blobs, threshold=0.8))


def preset(name: str) -> TrackerConfig:
    """The named configuration of :data:`PRESETS`.

    Args:
        name: ``"paper"``, ``"default"`` or ``"monolayout"``.

    Returns:
        The preset's :class:`TrackerConfig` (frozen; lay changes over it with
        ``dataclasses.replace``).

    Raises:
        BevappsError: an unknown name (the message lists the valid ones).
    """
    try:
        return PRESETS[name]
    except KeyError:
        raise BevappsError(f"unknown tracker preset {name!r}; valid: {', '.join(PRESETS)}") from None
