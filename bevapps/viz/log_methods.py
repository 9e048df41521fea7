"""The logging calls of a :class:`~bevapps.viz.recorder.Recorder` (``log_*``, ``clear_*``),
mixed into it by :class:`LogMethods`: what each call sends to the open ``rr.RecordingStream``,
at which entity path (docs/rerun.md has the entity tree and the timelines)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from bevapps.viz.entities import (
    CAMERA,
    DETECTION_RGB,
    DETECTIONS,
    FORECAST,
    FORECAST_RGB,
    LOG,
    METRICS,
    ROAD,
    ROAD_CLASS,
    TEXT_LEVELS,
    TRACKS,
    TRAILS,
    TRUTH,
    TRUTH_BOXES,
    TRUTH_RGB,
    VEHICLE_CLASS,
    VEHICLES,
    check_entity_name,
    check_grid_image,
    check_xz,
    outlines,
    to_view,
    track_colours,
)
from bevcore.errors import BevappsError
from layout.grid import BevGrid

if TYPE_CHECKING:  # no runtime import: tracking pulls in OpenCV
    from tracking.types import Detections

__all__ = ["LogMethods"]


class LogMethods:
    """The ``log_*`` and ``clear_*`` methods of :class:`~bevapps.viz.recorder.Recorder`.

    A mixin: the recorder's constructor sets the state these methods use, ``_rr`` (the
    ``rerun`` module), ``_rec`` (the open recording stream), ``grid`` (the default BEV grid),
    ``_time`` (the last time set), ``_last_class_image`` (entity → last class image logged) and
    ``_forecast_ids`` (targets whose forecast is shown).
    """

    _rr: Any
    _rec: Any
    grid: BevGrid
    _time: tuple[int, float] | None
    _last_class_image: dict[str, np.ndarray]
    _forecast_ids: set[int]

    def _set_time(self, frame: int, time_s: float) -> None:
        key = (int(frame), float(time_s))
        if key != self._time:
            if key[0] < 0 or not math.isfinite(key[1]):
                raise BevappsError(f"frame must be >= 0 and time_s finite, got frame={frame!r}, "
                                   f"time_s={time_s!r}")
            self._rec.set_time("frame", sequence=key[0])
            self._rec.set_time("time", duration=key[1])
            self._time = key

    def log_layout(self, frame: int, time_s: float, road: np.ndarray, vehicle: np.ndarray,
                   grid: BevGrid, *, as_probability: bool = False) -> None:
        """One frame's layout at ``world/bev/road`` and ``world/bev/vehicles``.

        Logged as uint8 class images (occupied at > 0.5, the project's rule) under the static
        AnnotationContext of ``world/bev``; a class image equal to the last one logged is not
        logged again. With ``as_probability``, uint8 grey images (probability × 255) instead.

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            road: (N, N) float road occupancy probabilities in [0, 1] of ``grid``.
            vehicle: (N, N) float vehicle occupancy probabilities in [0, 1] of ``grid``.
            grid: the BEV grid (N × N cells).
            as_probability: log grey probability images rather than class images.

        Raises:
            BevappsError: ``road`` or ``vehicle`` not of ``grid.shape``, ``frame`` < 0 or ``time_s``
                not finite.
        """
        rr = self._rr
        road = check_grid_image("road", road, grid)
        vehicle = check_grid_image("vehicle", vehicle, grid)
        self._set_time(frame, time_s)
        if as_probability:
            for path, occ, order in ((ROAD, road, 0.0), (VEHICLES, vehicle, 1.0)):
                img = np.clip(np.rint(np.asarray(occ, np.float32) * 255), 0, 255).astype(np.uint8)
                self._rec.log(path, rr.Image(img, color_model="L", opacity=0.6, draw_order=order))
            return
        for path, occ, cls, order in ((ROAD, road, ROAD_CLASS, 0.0), (VEHICLES, vehicle, VEHICLE_CLASS, 1.0)):
            img = (occ > 0.5).view(np.uint8) * np.uint8(cls)
            last = self._last_class_image.get(path)
            if last is not None and np.array_equal(last, img):
                continue  # unchanged (e.g. a source without road): the viewer keeps showing the last one
            self._last_class_image[path] = img
            self._rec.log(path, rr.SegmentationImage(img, opacity=1.0, draw_order=order))

    def log_image(self, frame: int, time_s: float, image: np.ndarray, *,
                  jpeg_quality: int | None = 80) -> None:
        """A camera frame at ``world/camera/image``, JPEG-encoded (OpenCV) unless ``jpeg_quality`` is None.

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            image: (H, W, 3) RGB or (H, W) grey uint8 image.
            jpeg_quality: JPEG quality 0 … 100; None logs the raw pixels.

        Raises:
            BevappsError: ``image`` not uint8 (H, W, 3) or (H, W), JPEG encoding failed, ``frame``
                < 0 or ``time_s`` not finite.
        """
        rr = self._rr
        img = np.asarray(image)
        if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise BevappsError(f"image must be uint8 (H, W, 3) RGB or (H, W) grey, got {img.dtype} "
                               f"{img.shape}")
        self._set_time(frame, time_s)
        if jpeg_quality is None:
            self._rec.log(CAMERA, rr.Image(img, color_model="L" if img.ndim == 2 else "RGB"))
            return
        import cv2

        ok, buf = cv2.imencode(".jpg", img if img.ndim == 2 else img[:, :, ::-1],
                               [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise BevappsError(f"could not JPEG-encode the camera image of frame {frame}")
        self._rec.log(CAMERA, rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))

    def log_detections(self, frame: int, time_s: float, dets: "Detections") -> None:
        """One frame's blobs as closed footprint outlines at ``world/bev/detections``.

        An empty batch is logged when there are none (it clears the last frame's).

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            dets: the frame's ``tracking.types.Detections`` (centres, sizes in metres, yaw in
                radians, on ``dets.grid``).

        Raises:
            BevappsError: ``frame`` < 0 or ``time_s`` not finite.
        """
        rr = self._rr
        self._set_time(frame, time_s)
        strips = outlines(dets.grid, dets.centre_xz_m, dets.size_lw_m, dets.yaw_rad)
        self._rec.log(DETECTIONS, rr.LineStrips2D(strips, colors=DETECTION_RGB, radii=0.15))

    def log_truth_boxes(self, frame: int, time_s: float, centre_xz_m: np.ndarray, size_lw_m: np.ndarray,
                        yaw_rad: np.ndarray, grid: BevGrid) -> None:
        """Ground-truth footprints of one frame as green closed outlines at ``world/truth/boxes``.

        An empty batch is logged when K = 0.

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            centre_xz_m: (K, 2) footprint centres ``(x, z)``, metres.
            size_lw_m: (K, 2) length and width, metres.
            yaw_rad: (K,) KITTI ``rotation_y``, radians.
            grid: the BEV grid to draw on.

        Raises:
            BevappsError: ``centre_xz_m`` or ``size_lw_m`` not (K, 2) and finite, different K among
                the three, ``frame`` < 0 or ``time_s`` not finite.
        """
        rr = self._rr
        centre = check_xz("centre_xz_m", centre_xz_m)
        size = check_xz("size_lw_m", size_lw_m)
        yaw = np.asarray(yaw_rad, np.float64).reshape(-1)
        if not (len(centre) == len(size) == len(yaw)):
            raise BevappsError(f"truth boxes: {len(centre)} centres, {len(size)} sizes, {len(yaw)} yaws")
        self._set_time(frame, time_s)
        strips = outlines(grid, centre, size, yaw)
        self._rec.log(TRUTH_BOXES, rr.LineStrips2D(strips, colors=TRUTH_RGB, radii=0.12))

    def log_tracks(self, frame: int, time_s: float, tracked_dets: "Detections",
                   trails: Mapping[int, np.ndarray] | None = None) -> None:
        """The tracker's output at ``world/tracks``: footprint outlines labelled with the id, and centres.

        One colour per id, stable over the run (:func:`~bevapps.viz.entities.track_colours`).

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            tracked_dets: ``Detections`` with ``track_id`` (metres, radians, on their grid).
            trails: track id → (T, 2) past centres ``(x, z)``, metres, one strip each at
                ``world/tracks/trails`` (strips of fewer than 2 points are skipped); None logs no
                trails.

        Raises:
            BevappsError: a trail not (T, 2) finite, ``frame`` < 0 or ``time_s`` not finite.
        """
        rr = self._rr
        grid = tracked_dets.grid
        self._set_time(frame, time_s)
        ids = np.asarray(tracked_dets.track_id, dtype=np.int64)
        colours = track_colours(ids)
        strips = outlines(grid, tracked_dets.centre_xz_m, tracked_dets.size_lw_m, tracked_dets.yaw_rad)
        centres = to_view(grid, np.asarray(tracked_dets.centre_xz_m, np.float64).reshape(-1, 2))
        labels = [str(i) for i in ids.tolist()]
        self._rec.log(TRACKS, rr.LineStrips2D(strips, colors=colours, labels=labels, radii=0.2),
                      rr.Points2D(centres, colors=colours, radii=0.5))
        if trails is not None:
            keep = [(int(k), check_xz(f"trails[{k}]", v)) for k, v in trails.items()]
            keep = [(k, v) for k, v in keep if len(v) >= 2]
            trail_colours = track_colours(np.array([k for k, _ in keep], np.int64))
            self._rec.log(TRAILS, rr.LineStrips2D([to_view(grid, v) for _, v in keep], colors=trail_colours,
                                                  radii=0.15))

    def log_forecast(self, frame: int, time_s: float, target_id: int, trajectory_xz_m: np.ndarray,
                     modes: tuple[np.ndarray, np.ndarray] | None = None, truth_xz_m: np.ndarray | None = None,
                     *, grid: BevGrid | None = None) -> None:
        """A forecast of track ``target_id`` at ``world/forecast/<id>`` (line strip + points).

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            target_id: the track id (the entity's last path part).
            trajectory_xz_m: (T, 2) predicted future centres ``(x, z)``, metres.
            modes: optional ``((K, T, 2) trajectories, (K,) probabilities)`` →
                ``world/forecast/<id>/modes``: one thin line each, its opacity its probability
                relative to the most likely mode's.
            truth_xz_m: optional (T', 2) ground-truth future ``(x, z)``, metres →
                ``world/truth/<id>``.
            grid: the BEV grid; default the recorder's.

        Raises:
            BevappsError: a bad shape, non-finite values, ``frame`` < 0 or ``time_s`` not finite.
        """
        rr = self._rr
        grid = grid or self.grid
        tid = int(target_id)
        traj = to_view(grid, check_xz("trajectory_xz_m", trajectory_xz_m))
        self._set_time(frame, time_s)
        self._rec.log(f"{FORECAST}/{tid}", rr.LineStrips2D([traj], colors=FORECAST_RGB, radii=0.15),
                      rr.Points2D(traj, colors=FORECAST_RGB, radii=0.35))
        self._forecast_ids.add(tid)
        if modes is not None:
            paths, p = modes
            p = np.asarray(p, np.float64)
            paths = np.asarray(paths, np.float64)
            if paths.ndim != 3 or p.shape != paths.shape[:1] or not np.isfinite(p).all() or (p < 0).any():
                raise BevappsError(f"modes must be (K, T, 2) trajectories and (K,) probabilities >= 0, got "
                                   f"{paths.shape} and {p.shape}")
            alpha = np.rint(40 + 215 * p / max(float(p.max()), 1e-12)).astype(np.uint8)
            colours = np.concatenate([np.tile(np.asarray(FORECAST_RGB, np.uint8), (len(p), 1)), alpha[:, None]], 1)
            self._rec.log(f"{FORECAST}/{tid}/modes",
                          rr.LineStrips2D([to_view(grid, check_xz(f"modes[{j}]", m)) for j, m in enumerate(paths)],
                                          colors=colours, radii=0.08))
        if truth_xz_m is not None:
            truth = to_view(grid, check_xz("truth_xz_m", truth_xz_m))
            self._rec.log(f"{TRUTH}/{tid}", rr.LineStrips2D([truth], colors=TRUTH_RGB, radii=0.15),
                          rr.Points2D(truth, colors=TRUTH_RGB, radii=0.35))

    def clear_forecast(self, frame: int, time_s: float, target_id: int) -> None:
        """Remove the forecast and truth of ``target_id`` from this frame on (e.g. the target is lost).

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            target_id: the track id.

        Raises:
            BevappsError: ``frame`` < 0 or ``time_s`` not finite.
        """
        rr = self._rr
        self._set_time(frame, time_s)
        self._rec.log(f"{FORECAST}/{int(target_id)}", rr.Clear(recursive=True))
        self._rec.log(f"{TRUTH}/{int(target_id)}", rr.Clear(recursive=True))
        self._forecast_ids.discard(int(target_id))

    def clear_forecasts(self, frame: int, time_s: float) -> None:
        """Remove every forecast still shown from this frame on: a new sequence starts here.

        Called at a sequence's first frame, so that a replay of several sequences never shows
        the last one's forecasts and never gets a frame past the last sequence's end.

        Args:
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).

        Raises:
            BevappsError: ``frame`` < 0 or ``time_s`` not finite.
        """
        for tid in sorted(self._forecast_ids):
            self.clear_forecast(frame, time_s, tid)

    def log_scalar(self, name: str, frame: int, time_s: float, value: float) -> None:
        """One value of the series ``metrics/<name>`` (e.g. ``live_tracks``, ``ade_m``).

        Args:
            name: the series, a relative entity path (letters, digits, ``_-./``).
            frame: the ``frame`` timeline value (>= 0).
            time_s: the ``time`` timeline value, seconds (finite).
            value: the value (converted to ``float``), in the series' units.

        Raises:
            BevappsError: a bad ``name``, ``frame`` < 0 or ``time_s`` not finite.
        """
        name = check_entity_name("scalar name", name)
        self._set_time(frame, time_s)
        self._rec.log(f"{METRICS}/{name}", self._rr.Scalars(float(value)))

    def log_text(self, msg: str, level: str = "INFO", *, frame: int | None = None,
                 time_s: float | None = None) -> None:
        """A message at ``log``, at ``frame``/``time_s`` (both or neither), else at the last frame logged.

        Args:
            msg: the text.
            level: TRACE, DEBUG, INFO, WARN, ERROR or CRITICAL (any case).
            frame: the ``frame`` timeline value (>= 0), or None.
            time_s: the ``time`` timeline value, seconds, or None.

        Raises:
            BevappsError: an unknown level, only one of ``frame`` and ``time_s``, ``frame`` < 0 or
                ``time_s`` not finite.
        """
        lvl = str(level).upper()
        if lvl not in TEXT_LEVELS:
            raise BevappsError(f"log level must be one of {', '.join(TEXT_LEVELS)}, got {level!r}")
        if (frame is None) != (time_s is None):
            raise BevappsError(f"log_text: give frame and time_s together, got frame={frame!r}, "
                               f"time_s={time_s!r}")
        if frame is not None and time_s is not None:
            self._set_time(frame, time_s)
        self._rec.log(LOG, self._rr.TextLog(str(msg), level=lvl))
