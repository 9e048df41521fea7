"""Pipeline glue for tracking: a SequenceSource's sequence → occupancy → blobs → tracks → KITTI results."""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bevapps.choices import TRACK_SOURCES
from bevapps.kitti import KittiObjects, KittiTracking, describe_frames, normalise_sequence
from bevapps.sequence_source import SequenceSource
from bevapps.sources import RasterConfig, SequenceRaster, rasterise_sequence
from bevapps.viz import NullRecorder
from bevcore.errors import BevappsError, InputFormatError
from bevcore.tomlconfig import dataclass_from_dict, load_toml, merge_tables, refuse_nan
from layout.grid import BevGrid
from layout.noise import NoiseConfig, degrade_occupancy
from tracking import (PRESETS, VEHICLE_CLASSES, BlobTracker, Detections, SmoothingConfig, TrackerConfig,
                      extract_blobs, ground_to_world, refine_edge_centres, smooth_centres, world_to_ground)

__all__ = [
    "RUN_PRESETS",
    "default_preset",
    "TrackRunConfig",
    "TrackRunResult",
    "ego_motion",
    "ego_motions",
    "load_track_config",
    "track_raster",
    "track_sequence",
    "track_trails",
    "tracks_to_kitti",
    "warn_missing_frames",
]


@dataclass(frozen=True)
class TrackRunConfig:
    """How a sequence is rasterised, tracked and written.

    tracker: the :class:`TrackerConfig` (its ``camera_height_m`` is also the ``y`` written
    for every box). raster: how labels/detections become occupancy (``min_score`` only
    affects detections). backfill: report a confirmed track from its first observation
    (offline results), not only from the frame it was confirmed in. final_confirmation:
    write a track only when its mean blob score over its whole life still reaches the
    tracker's ``sigma_h`` (the confirmation test, redone once the track is known; low-score
    blobs matched after the confirmation can pull a track below it). box_height_m: the
    ``h`` written for every box (occupancy has no height). smoothing: smooth each written
    track's centres over its whole life in the world frame (offline, see
    :mod:`tracking.smoothing`); off by default, on in the ``monolayout`` preset.
    """

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    raster: RasterConfig = field(default_factory=RasterConfig)
    backfill: bool = True
    final_confirmation: bool = False
    box_height_m: float = 1.5
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)

    def __post_init__(self) -> None:
        if not self.box_height_m > 0:
            raise BevappsError(f"box_height_m must be positive, got {self.box_height_m}")
        refuse_nan(self)  # tracker, blob and raster thresholds included


#: Named run configurations: the tracker preset of the same name (:data:`tracking.PRESETS`), and
#: the detection score below which detections are not rasterised. ``paper`` keeps AB3DMOT's
#: PointRCNN threshold (3.24; the best single threshold for it, see docs/tracking.md); ``default``
#: rasterises every detection with a non-negative score and lets the tracker's track-level
#: confidence (``sigma_h``) decide.
RUN_PRESETS: dict[str, TrackRunConfig] = {
    "paper": TrackRunConfig(tracker=PRESETS["paper"], raster=RasterConfig(min_score=3.24)),
    "default": TrackRunConfig(tracker=PRESETS["default"], raster=RasterConfig(min_score=0.0), final_confirmation=True),
}
#: ``monolayout``: the default preset for the packaged layout network's vehicle layouts, which are
#: softer than rasterised boxes. Its tracker is the tracker preset ``monolayout``: cells count as
#: occupied above 0.8 and a track is confirmed when its blobs' peak occupancy averages 0.9. Chosen
#: on the network's validation scenes (bevapps synth seed 2000, layout/weights/MODEL_CARD.md),
#: never on its test scenes. Without the default preset's re-identification of lost tracks, which
#: changed nothing on those scenes; the written tracks are smoothed (:mod:`tracking.smoothing`).
#: The figures are in docs/tracking.md and the model card.
RUN_PRESETS["monolayout"] = dataclasses.replace(
    RUN_PRESETS["default"],
    tracker=PRESETS["monolayout"],
    smoothing=SmoothingConfig(enabled=True, process_noise=2.0, measurement_noise_m=0.4))


def default_preset(source: str) -> str:
    """The run preset a source starts from when none is named.

    Args:
        source: the layout source (``"labels"``, ``"detections"``, ``"monolayout"``).

    Returns:
        ``"monolayout"`` for the layout network's occupancies, ``"default"`` for anything else
        (rasterised labels and detections).
    """
    return "monolayout" if source == "monolayout" else "default"


def _plain(value):
    """A dataclass as nested dicts with lists for tuples (what a TOML file would hold)."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def load_track_config(path: str | Path | None = None, preset: str | None = None,
                      fallback: str = "default") -> TrackRunConfig:
    """The run configuration: a preset with the file's tables laid over it.

    The preset is the ``preset`` argument, else the file's top-level ``preset`` key, else
    ``fallback``. A missing ``raster.min_score`` means no threshold (−inf).

    Args:
        path: a TOML file of ``[tracker]``, ``[raster]`` … tables and top-level keys of
            :class:`TrackRunConfig`; None for the preset alone.
        preset: a name in :data:`RUN_PRESETS` (``paper``, ``default``, ``monolayout``).
        fallback: the preset when neither ``preset`` nor the file names one.

    Returns:
        The validated :class:`TrackRunConfig`.

    Raises:
        InputFormatError: an unknown preset, section or key, a bad value, or a file that is
            missing or not valid TOML (naming the file and the valid names).
    """
    data = load_toml(path) if path is not None else {}
    data = dict(data)
    file_preset = data.pop("preset", None)
    name = preset or file_preset or fallback
    if name not in RUN_PRESETS:
        raise InputFormatError(f"unknown preset {name!r}; valid: {', '.join(RUN_PRESETS)}",
                               Path(path) if path is not None and preset is None else None)
    merged = merge_tables(_plain(RUN_PRESETS[name]), data)
    # TOML has no way to write "no threshold" except -inf; keep it allowed
    if merged["raster"].get("min_score") is None:
        merged["raster"]["min_score"] = -math.inf
    return dataclass_from_dict(TrackRunConfig, merged, Path(path) if path is not None else None)


@dataclass(frozen=True, eq=False)
class TrackRunResult:
    """What :func:`track_sequence` returns.

    results: the KITTI tracking results (:func:`tracks_to_kitti`); num_frames: the sequence's
    length; track_seconds: wall seconds of blobs + association, excluding I/O and
    rasterisation; skipped_frames: frames that failed validation and were skipped.
    """

    results: KittiObjects
    num_frames: int
    track_seconds: float  # blobs + association, excluding I/O and rasterisation
    skipped_frames: list[int]


def ego_motions(poses: np.ndarray | None) -> list[np.ndarray | None] | None:
    """:func:`ego_motion` of every frame at once, in one stacked computation.

    Args:
        poses: (T, 4, 4) ``frame0_T_cam`` rigid poses, metres; or None.

    Returns:
        A list of T (4, 4) float64 ``cur_T_prev`` (None at frame 0); None without poses.
    """
    if poses is None:
        return None
    poses = np.asarray(poses, np.float64)
    if len(poses) < 2:
        return [None] * len(poses)
    R, p = poses[1:, :3, :3], poses[1:, :3, 3]
    cur_T_0 = np.zeros((len(R), 4, 4))
    cur_T_0[:, :3, :3] = R.transpose(0, 2, 1)
    cur_T_0[:, :3, 3] = -np.einsum("tji,tj->ti", R, p)  # rigid inverse
    cur_T_0[:, 3, 3] = 1.0
    return [None, *(cur_T_0 @ poses[:-1])]


def ego_motion(poses: np.ndarray | None, t: int) -> np.ndarray | None:
    """The ego motion into frame ``t``: ``cur_T_prev`` from ``frame0_T_cam`` poses.

    Args:
        poses: (T, 4, 4) ``frame0_T_cam`` rigid poses, metres; or None.
        t: the current frame.

    Returns:
        (4, 4) float64 ``cur_T_prev`` (frame t−1's camera frame → frame t's), or None without
        poses, at frame 0, or for ``t`` >= T.
    """
    if poses is None or t == 0 or t >= len(poses):
        return None
    R, p = poses[t][:3, :3], poses[t][:3, 3]
    cur_T_0 = np.eye(4)
    cur_T_0[:3, :3], cur_T_0[:3, 3] = R.T, -R.T @ p  # rigid inverse
    return cur_T_0 @ poses[t - 1]


def track_raster(
    raster_vehicle: np.ndarray,
    grid: BevGrid,
    config: TrackRunConfig,
    poses: np.ndarray | None = None,
    progress: str | None = None,
    recorder: NullRecorder | None = None,
    frame_offset: int = 0,
    road: np.ndarray | None = None,
) -> tuple[BlobTracker, float, list[int]]:
    """Run the tracker over (T, N, N) occupancy.

    One odd frame never stops the sequence: a frame that fails validation is skipped with a
    warning (the tracks coast over it). With poses and ``tracker.ego_motion``, each frame's
    tracks are moved by the ego motion first.

    Args:
        raster_vehicle: (T, N, N) float vehicle occupancy in [0, 1] on ``grid``.
        grid: the BEV grid (N × N cells).
        config: the run configuration (its ``tracker``).
        poses: (T', 4, 4) ``frame0_T_cam`` poses, metres; None for no ego-motion compensation.
        progress: a progress-bar label (bar on stderr), or None for no bar.
        recorder: a :class:`bevapps.viz.Recorder` to log each frame's layout, blobs, tracks
            (with trails in the current camera frame) and two scalars to, at timeline frame
            ``frame_offset + t``; logging is outside the timed section.
        frame_offset: added to the frame numbers logged.
        road: optional (T, N, N) road occupancy to log (else an empty road).

    Returns:
        ``(tracker, seconds, skipped)``: the tracker after the last frame, the wall seconds of
        blobs + association, and the indices of the skipped frames.
    """
    recorder = recorder or NullRecorder()
    tracker = BlobTracker(config.tracker, grid)
    rate_hz = config.tracker.frame_rate_hz
    empty_road = np.zeros(grid.shape, np.float32)
    frames = range(len(raster_vehicle))
    if progress:
        frames = tqdm(frames, desc=progress, unit="frame", leave=False, disable=None)
    elapsed, skipped = 0.0, []
    blob_cfg = config.tracker.blobs
    motions = ego_motions(poses[:len(raster_vehicle)]) if poses is not None and config.tracker.ego_motion else None
    for t in frames:
        t0 = time.perf_counter()
        try:
            dets = extract_blobs(raster_vehicle[t], grid, blob_cfg, frame=t)
        except BevappsError as exc:
            warnings.warn(f"frame {t}: skipped ({exc})", stacklevel=2)
            skipped.append(t)
            dets = Detections.empty(grid, t)
        tracked = tracker.update(dets, motions[t] if motions is not None and t < len(motions) else None)
        elapsed += time.perf_counter() - t0
        if recorder.enabled:
            f, ts = frame_offset + t, (frame_offset + t) / rate_hz
            vehicle = raster_vehicle[t] if t not in skipped else np.zeros(grid.shape, np.float32)
            recorder.log_layout(f, ts, road[t] if road is not None else empty_road, vehicle, grid)
            recorder.log_detections(f, ts, dets)
            recorder.log_tracks(f, ts, tracked, track_trails(tracker, tracked.track_id, poses, t))
            recorder.log_scalar("tracking/live_tracks", f, ts, len(tracked))
            recorder.log_scalar("tracking/blobs", f, ts, len(dets))
    return tracker, elapsed, skipped


def track_trails(tracker: BlobTracker, ids: np.ndarray, poses: np.ndarray | None, t: int,
                 length: int = 20) -> dict[int, np.ndarray]:
    """The last ``length`` observed centres of each reported track, in frame t's camera frame.

    Observations are stored in their own frame's camera frame; the poses move them into
    frame t's (at the tracker's camera height). Without poses covering them they are
    returned as stored.

    Args:
        tracker: the tracker after frame ``t``.
        ids: (K,) int track ids reported at frame ``t``.
        poses: (T, 4, 4) ``frame0_T_cam`` poses, metres; or None.
        t: the current frame.
        length: observations per trail, at most.

    Returns:
        ``{track_id: (L, 2) float64 (x, z) centres, metres}``, L <= ``length``, oldest first.
    """
    wanted = set(ids.tolist())
    trails = {}
    for track in tracker.tracks:
        if track.track_id not in wanted:
            continue
        frames = np.asarray(track.frames[-length:], np.int64)
        xz = np.asarray(track.centres_xz_m[-length:], np.float64)
        if poses is not None and len(poses) > t and frames.max() < len(poses):
            xz = world_to_ground(ground_to_world(xz, poses[frames], tracker.config.camera_height_m), poses[t])
        trails[track.track_id] = xz
    return trails


def tracks_to_kitti(tracker: BlobTracker, config: TrackRunConfig, poses: np.ndarray | None = None) -> KittiObjects:
    """Confirmed tracks → KITTI tracking results.

    Type = the track's vehicle class (the majority of its blobs' footprint classes; ``Car``
    for every track without classes), image fields −1, alpha −10, score = the track's mean
    blob score, ``h`` = ``box_height_m``, ``y`` = the tracker's ``camera_height_m``. Boxes whose
    blob scores below the tracker's ``sigma_report`` are left out, and with
    ``final_confirmation`` the tracks whose mean score ends below ``sigma_h``; without
    ``backfill`` only boxes from the confirmation on. With edge completion, the centres of
    blobs cut by the grid's border are completed with the track's own size where it was also
    seen whole (:func:`tracking.history.refine_edge_centres`). With ``smoothing.enabled``, each
    track's centres are then smoothed over all its blobs (:func:`tracking.smooth_centres`), in
    the world frame of ``poses``.

    Args:
        tracker: the tracker after the sequence's last frame.
        config: the run configuration (``backfill``, ``final_confirmation``, ``box_height_m``,
            ``smoothing``, the tracker's thresholds).
        poses: (T, 4, 4) ``frame0_T_cam`` poses of the sequence, metres, for the smoothing; None
            to smooth in the camera frame (the tracker's own assumption without ego motion).

    Returns:
        One row per reported box: locations and sizes in metres, yaw in radians.
    """
    h = tracker.history()
    centre = (refine_edge_centres(h) if config.tracker.blobs.edge_completion
              else h.centre_xz_m)
    if config.smoothing.enabled:
        centre = smooth_centres(h.frame, h.track_id, centre, config.smoothing, config.tracker.frame_rate_hz,
                                poses, config.tracker.camera_height_m)
    keep = np.ones(len(h), bool) if config.backfill else h.frame >= h.confirmed_at
    if config.final_confirmation:
        keep &= h.mean_score >= config.tracker.sigma_h
    if config.tracker.sigma_report > 0:
        keep &= h.score >= config.tracker.sigma_report
    k = int(keep.sum())
    xz, lw = centre[keep], h.size_lw_m[keep]
    return KittiObjects(
        frame=h.frame[keep],
        track_id=h.track_id[keep],
        type=np.asarray(VEHICLE_CLASSES)[h.class_id[keep]].astype("<U14"),
        truncated=np.zeros(k),
        occluded=np.zeros(k, np.int64),
        alpha_rad=np.full(k, -10.0),
        bbox_xyxy_px=np.full((k, 4), -1.0),
        size_hwl_m=np.stack([np.full(k, config.box_height_m), lw[:, 1], lw[:, 0]], axis=1).reshape(k, 3),
        location_xyz_m=np.stack([xz[:, 0], np.full(k, config.tracker.camera_height_m), xz[:, 1]],
                                axis=1).reshape(k, 3),
        rotation_y_rad=h.yaw_rad[keep],
        score=h.mean_score[keep],
    )


def layouts_from_images(dataset: SequenceSource, seq: str, model, batch_size: int = 8,
                        progress: bool = False, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Run a :class:`layout.MonoLayout` over ``image_02`` of ``seq`` (:func:`bevapps.layout_workers.predict_layouts`).

    Frames are keyed as the dataset's ``image_frames`` gives them (a KITTI root: by the file names):
    a frame whose image is missing, or cannot be read, is empty (unobserved) at its own index,
    with a warning naming it, so one bad file never stops a run nor shifts the later frames
    off their poses (a failing batch is retried image by image).

    Args:
        dataset: the dataset holding the sequence's images.
        seq: the sequence (``7``, ``"0007"`` …).
        model: the layout network (``predict``, ``grid``).
        batch_size: images per forward pass.
        progress: show a progress bar on stderr.
        workers: processes of one torch thread each (1: this one); the layouts are the same.

    Returns:
        ``(road, vehicle)``, each (T, N, N) float32 occupancy in [0, 1] on the model's grid
        (a kind the model lacks is all zeros); T = the last image's frame number + 1.

    Raises:
        InputFormatError: the sequence has no ``image_02`` frames, an image is misnamed, or an
            image's frame is beyond the poses.
    """
    from bevapps.layout_workers import predict_layouts

    frames = dataset.image_frames(seq)
    if not frames:
        raise InputFormatError(f"sequence {seq}: no image_02 frames for --source monolayout",
                               _image_folder(dataset, seq, frames))
    num_frames = max(frames) + 1
    warn_missing_frames(dataset, seq, frames)
    with tqdm(total=len(frames), desc=f"layout {seq}", unit="image", leave=False,
              disable=None if progress else True) as bar:
        road_seen, vehicle_seen = predict_layouts(model, list(frames.values()), batch_size, workers,
                                                  on_batch=bar.update)
    index = np.fromiter(frames, np.int64, len(frames))
    road = np.zeros((num_frames, *road_seen.shape[1:]), np.float32)
    vehicle = np.zeros_like(road)
    road[index], vehicle[index] = road_seen, vehicle_seen
    return road, vehicle


def _image_folder(dataset: SequenceSource, seq: str, frames: dict[int, Path]) -> Path | None:
    """For messages: a KITTI root's ``image_02/NNNN``, else the first image's folder (None: no images)."""
    if isinstance(dataset, KittiTracking):
        return dataset.image_dir(seq)
    return next(iter(frames.values())).parent if frames else None


def warn_missing_frames(dataset: SequenceSource, seq: str, frames: dict[int, Path]) -> list[int]:
    """Warn (once, naming them) about the frames below the last image that have no image.

    Args:
        dataset: the dataset of the sequence.
        seq: the sequence.
        frames: its ``image_frames``.

    Returns:
        The missing frame numbers, ascending (empty: none, and no warning).
    """
    missing = sorted(set(range(max(frames) + 1)) - set(frames)) if frames else []
    if missing:
        warnings.warn(f"{_image_folder(dataset, seq, frames)}: no image for frame(s) {describe_frames(missing)} "
                      "(FFFFFF.png); skipped as unobserved frames, the later frames keep their numbers", stacklevel=3)
    return missing


def track_sequence(
    dataset: SequenceSource,
    seq: str,
    source: str,
    config: TrackRunConfig | None = None,
    grid: BevGrid | None = None,
    progress: bool = False,
    raster: SequenceRaster | None = None,
    noise: NoiseConfig | None = None,
    noise_seed: int = 0,
    recorder: NullRecorder | None = None,
    frame_offset: int = 0,
    model=None,
) -> TrackRunResult:
    """Rasterise ``source`` of sequence ``seq`` and track it; returns KITTI results.

    Args:
        dataset: the dataset: a KITTI root, or any :class:`~bevapps.sequence_source.SequenceSource`.
        seq: the sequence (``7``, ``"0007"`` …).
        source: ``"labels"``, ``"detections"`` or ``"monolayout"`` (runs ``model`` on the
            sequence's images instead of rasterising boxes; the grid is then the model's).
        config: the run configuration; default ``TrackRunConfig()``.
        grid: the BEV grid for rasterised sources; default ``BevGrid()``.
        progress: show progress bars on stderr.
        raster: an already rasterised sequence to track (rasterised sources only).
        noise: degrade the occupancy first with the layout-noise model (:mod:`layout.noise`),
            drawn from ``numpy.random.default_rng([noise_seed, int(seq)])``.
        noise_seed: the seed of that noise.
        recorder: where to log the run (see :func:`track_raster`).
        frame_offset: added to the frame numbers logged.
        model: a :class:`layout.MonoLayout`, for ``source="monolayout"``.

    Returns:
        The :class:`TrackRunResult`: the KITTI results, the frame count, the tracking seconds
        and the skipped frames.

    Raises:
        BevappsError: an unknown ``source``; ``monolayout`` without ``model`` or with
            ``noise``; or a rasterisation error (see :func:`rasterise_sequence`).
        InputFormatError: the sequence's files are missing or malformed.
    """
    config = config or TrackRunConfig()
    seq = normalise_sequence(seq)
    road = None
    if source == "monolayout":
        if model is None:
            raise BevappsError("--source monolayout needs a model (--weights FOLDER|CHECKPOINT)")
        if noise is not None:
            raise BevappsError("the layout-noise model degrades rasterised boxes; it does not apply to monolayout")
        grid = model.grid
        road, vehicle = layouts_from_images(dataset, seq, model, progress=progress)
        num_frames = len(vehicle)
    else:
        if source not in TRACK_SOURCES:
            raise BevappsError(f"unknown source {source!r}; valid sources: {', '.join(TRACK_SOURCES)}")
        grid = grid or BevGrid()
        if raster is None:
            raster = rasterise_sequence(dataset, seq, source, grid, config.raster)
        vehicle, num_frames = raster.vehicle, raster.num_frames
        if noise is not None:
            rng = np.random.default_rng([noise_seed, int(seq)])
            vehicle = degrade_occupancy(vehicle, raster.label_image, grid, noise, rng)
    poses = dataset.poses(seq) if config.tracker.ego_motion else None
    if recorder is not None and recorder.enabled:
        recorder.log_text(f"sequence {seq} ({source}): frames {frame_offset}…{frame_offset + num_frames - 1}",
                          frame=frame_offset, time_s=frame_offset / config.tracker.frame_rate_hz)
    tracker, elapsed, skipped = track_raster(
        vehicle, grid, config, poses, progress=f"track {seq} ({source})" if progress else None,
        recorder=recorder, frame_offset=frame_offset, road=road,
    )
    if poses is None and config.smoothing.enabled:
        poses = dataset.poses(seq)  # the smoother's world frame, even where the tracker runs without
        if poses is None:
            warnings.warn(f"sequence {seq}: no ego poses; the written tracks are smoothed in the camera frame",
                          stacklevel=2)
    return TrackRunResult(tracks_to_kitti(tracker, config, poses), num_frames, elapsed, skipped)
