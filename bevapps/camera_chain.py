"""The camera-image chain on a synthetic scene: render → layout network → tracking → forecasting.

:func:`run_camera_chain` simulates and renders one seeded ``bevapps synth`` scene (camera
images, labels, poses and BEV ground truth), runs a :class:`layout.MonoLayout` on its images,
tracks the predicted vehicle occupancy, forecasts the tracks with the predicted road in the
road channel, and scores the layouts (per-frame IoU against the scene's BEV ground truth) and
the tracks (MOT metrics against its labels) beside the oracle, the same tracker on the
rasterised ground truth. ``bevapps demo`` runs it; the replay gets the camera images and the
ground-truth boxes beside the predicted layouts, blobs, tracks and forecasts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevapps.evaluation import evaluate_sequences
from bevapps.forecasting.run import ForecastRunConfig, ForecastRunResult, forecast_sequence
from bevapps.kitti import KittiTracking
from bevapps.sequence_source import SequenceSource
from bevapps.tracking_run import (
    RUN_PRESETS,
    TrackRunConfig,
    layouts_from_images,
    track_raster,
    track_sequence,
    tracks_to_kitti,
)
from bevapps.viz import NullRecorder
from bevcore.errors import BevappsError
from layout.metrics import ClassScores, LayoutScorer
from layout.train import read_layout_file

__all__ = ["CameraChainResult", "run_camera_chain"]

SEQUENCE = "0000"


@dataclass
class CameraChainResult:
    """layout: {kind: ClassScores} of the predicted layouts against the BEV ground truth;
    tracking / oracle: the rows of :func:`bevapps.evaluation.evaluate_sequences` for the
    tracks on the predicted layouts and on the rasterised ground truth; seconds per stage."""

    root: Path
    num_frames: int
    layout: dict[str, ClassScores]
    tracking: dict[str, dict[str, float]]
    oracle: dict[str, dict[str, float]]
    forecast: ForecastRunResult
    seconds: dict[str, float] = field(default_factory=dict)


def _synthesise(out: Path, seed: int, frames: int, progress: bool) -> None:
    from bevapps.synth.config import SynthConfig
    from bevapps.synth.writer import write_dataset

    # the chain's own forecasts/ live inside the scene folder: replaced with it on the next run
    write_dataset(out, 1, frames, seed=seed, config=SynthConfig(), progress=progress, also_replace=("forecasts",))


def _score_layouts(root: Path, road: np.ndarray, vehicle: np.ndarray) -> dict[str, ClassScores]:
    bev = root / "bev"
    scores = {}
    for kind, pred in (("road", road), ("vehicle", vehicle)):
        scorer = LayoutScorer()
        for t in range(len(pred)):
            name = f"{SEQUENCE}_{t:06d}.png"
            truth = read_layout_file(bev / kind / name, pred.shape[1], key=kind)
            visible = read_layout_file(bev / "visible" / name, pred.shape[1], key="visible")
            scorer.update(pred[t] > 0.5, truth, visible)
        scores[kind] = scorer.result()
    return scores


def _log_camera_and_truth(recorder: NullRecorder, dataset: SequenceSource, grid: Any, num_frames: int,
                          frame_offset: int, rate_hz: float) -> None:
    from PIL import Image

    labels = dataset.labels(SEQUENCE).split_by_frame(num_frames)
    images = dataset.image_frames(SEQUENCE)  # keyed by frame number: a missing image logs no camera view
    for t in range(num_frames):
        f = frame_offset + t
        if t in images:
            with Image.open(images[t]) as im:
                recorder.log_image(f, f / rate_hz, np.asarray(im.convert("RGB")))
        objs = labels[t]
        keep = np.isin(objs.type, ("Car", "Van", "Truck"))
        xz = objs.location_xyz_m[keep][:, [0, 2]].reshape(-1, 2)
        lw = objs.size_hwl_m[keep][:, [2, 1]].reshape(-1, 2)
        recorder.log_truth_boxes(f, f / rate_hz, xz, lw, objs.rotation_y_rad[keep], grid)


def run_camera_chain(
    out: str | Path,
    model: Any,
    forecaster: Any,
    *,
    seed: int,
    frames: int,
    track_config: TrackRunConfig | None = None,
    oracle_config: TrackRunConfig | None = None,
    run: ForecastRunConfig | None = None,
    recorder: NullRecorder | None = None,
    frame_offset: int = 0,
    progress: bool = False,
    workers: int = 1,
) -> CameraChainResult:
    """Render scene 0 of ``seed`` (``frames`` frames) into ``out`` and run the chain on it.

    MonoLayout on the camera images → tracking → forecasting with the predicted road, written
    under ``out/forecasts``; layouts are scored against the scene's BEV ground truth, tracks
    against its labels beside the oracle (the same tracker on the rasterised labels).

    Args:
        out: the folder of the synthetic scene (replaced, with its ``forecasts/``).
        model: a road+vehicle :class:`layout.MonoLayout` whose grid is the forecaster's.
        forecaster: the forecaster for :func:`~bevapps.forecasting.run.forecast_sequence`.
        seed: seed of the synthetic scene.
        frames: frames to render (0.1 s apart).
        track_config: tracks (and forecasts) the network's layouts (default preset ``monolayout``).
        oracle_config: tracks the rasterised labels beside them (default preset ``default``).
        run: forecast-run settings; None for the defaults of ``forecast_sequence``.
        recorder: where to log the camera images, ground-truth boxes, layouts, tracks and
            forecasts; default a :class:`~bevapps.viz.NullRecorder`.
        frame_offset: added to the frame numbers logged (several runs in one recording).
        progress, workers: progress bars on stderr; processes for the layout network (one thread each).

    Returns:
        The :class:`CameraChainResult`: layout scores per kind, tracking and oracle MOT rows,
        the forecast run, and wall seconds per stage.

    Raises:
        BevappsError: ``model`` is not a road+vehicle layout model, or a stage fails on its
            input.
    """
    track_config = track_config or RUN_PRESETS["monolayout"]
    oracle_config = oracle_config or RUN_PRESETS["default"]
    if set(model.kinds) != {"road", "vehicle"}:
        raise BevappsError(f"the camera chain needs a road+vehicle layout model, got {'+'.join(model.kinds)}")
    out = Path(out)
    recorder = recorder or NullRecorder()
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    _synthesise(out, seed, frames, progress)
    seconds["synthesise"] = time.perf_counter() - t0
    dataset = KittiTracking(out)
    grid = model.grid

    t0 = time.perf_counter()
    road, vehicle = layouts_from_images(dataset, SEQUENCE, model, progress=progress, workers=workers)
    seconds["layout"] = time.perf_counter() - t0
    layout_scores = _score_layouts(out, road, vehicle)

    t0 = time.perf_counter()
    poses = dataset.poses(SEQUENCE)
    tracker, _, _ = track_raster(vehicle, grid, track_config, poses if track_config.tracker.ego_motion else None)
    tracking = evaluate_sequences(dataset, {SEQUENCE: tracks_to_kitti(tracker, track_config, poses)})
    oracle_run = track_sequence(dataset, SEQUENCE, "labels", oracle_config, grid)
    oracle = evaluate_sequences(dataset, {SEQUENCE: oracle_run.results})
    seconds["tracking"] = time.perf_counter() - t0

    if recorder.enabled:
        recorder.log_text(f"synthetic scene (seed {seed}): camera → MonoLayout → tracking → forecasting",
                          frame=frame_offset, time_s=frame_offset / track_config.tracker.frame_rate_hz)
        _log_camera_and_truth(recorder, dataset, grid, len(vehicle), frame_offset,
                              track_config.tracker.frame_rate_hz)
    t0 = time.perf_counter()
    forecast = forecast_sequence(dataset, SEQUENCE, "monolayout", forecaster, out_dir=out / "forecasts",
                                 track_config=track_config, run=run, grid=grid, recorder=recorder,
                                 frame_offset=frame_offset, progress=progress, layouts=(road, vehicle))
    seconds["forecast"] = time.perf_counter() - t0
    return CameraChainResult(out, len(vehicle), layout_scores, tracking, oracle, forecast, seconds)
