"""The recorders: :class:`Recorder` logs a run to an ``.rrd`` file and/or a live viewer through
an explicit ``rr.RecordingStream``; :class:`NullRecorder` does nothing (no logging option given).

Usage and the entity tree: docs/rerun.md. ``rerun`` is imported only when a :class:`Recorder`
is built.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bevapps.viz import viewer
from bevapps.viz.blueprint import default_blueprint
from bevapps.viz.entities import (
    BEV,
    CAMERA,
    CLASSES,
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
from bevapps.viz.viewer import LOCALHOST, RERUN_PIN, ServePlan, import_rerun, plan_serve, rerun_binary
from bevcore.errors import BevappsError
from bevcore.files import check_output_file, output_lock, publish, temp_file_beside
from layout.grid import BevGrid

if TYPE_CHECKING:  # no runtime import: tracking pulls in OpenCV, rerun is lazy
    from tracking.types import Detections

__all__ = ["NullRecorder", "Recorder", "check_rrd_path", "prepare_rrd"]


class NullRecorder:
    """Logging switched off: the same methods as :class:`Recorder`, doing nothing."""

    enabled = False
    rrd_path: Path | None = None
    serve_plan: ServePlan | None = None

    def __enter__(self) -> "NullRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self, *, discard: bool = False) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.close`; ignored.
        """
        return None

    def log_layout(self, frame: int, time_s: float, road: np.ndarray, vehicle: np.ndarray,
                   grid: BevGrid, *, as_probability: bool = False) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_layout`; ignored.
        """
        return None

    def log_image(self, frame: int, time_s: float, image: np.ndarray, *,
                  jpeg_quality: int | None = 80) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_image`; ignored.
        """
        return None

    def log_detections(self, frame: int, time_s: float, dets: "Detections") -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_detections`; ignored.
        """
        return None

    def log_truth_boxes(self, frame: int, time_s: float, centre_xz_m: np.ndarray, size_lw_m: np.ndarray,
                        yaw_rad: np.ndarray, grid: BevGrid) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_truth_boxes`; ignored.
        """
        return None

    def log_tracks(self, frame: int, time_s: float, tracked_dets: "Detections",
                   trails: Mapping[int, np.ndarray] | None = None) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_tracks`; ignored.
        """
        return None

    def log_forecast(self, frame: int, time_s: float, target_id: int, trajectory_xz_m: np.ndarray,
                     modes: tuple[np.ndarray, np.ndarray] | None = None, truth_xz_m: np.ndarray | None = None,
                     *, grid: BevGrid | None = None) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_forecast`; ignored.
        """
        return None

    def clear_forecast(self, frame: int, time_s: float, target_id: int) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.clear_forecast`; ignored.
        """
        return None

    def clear_forecasts(self, frame: int, time_s: float) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.clear_forecasts`; ignored.
        """
        return None

    def log_scalar(self, name: str, frame: int, time_s: float, value: float) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_scalar`; ignored.
        """
        return None

    def log_text(self, msg: str, level: str = "INFO", *, frame: int | None = None,
                 time_s: float | None = None) -> None:
        """Nothing is logged.

        Args:
            as :meth:`Recorder.log_text`; ignored.
        """
        return None


class Recorder(NullRecorder):
    """A Rerun recording of one run: an explicit ``rr.RecordingStream`` with the sinks
    asked for (``.rrd`` file, live viewer, local web viewer).

    Build it with :meth:`open` or :meth:`from_args`; use it as a context manager, or call
    :meth:`close`. The ``.rrd`` is recorded to a temporary file in the same folder and
    renamed onto ``rrd`` when the recording closes, so ``rrd`` is either the complete
    previous file or the complete new one, never half of one (docs/conventions.md):

    * normal end of the ``with`` block, or :meth:`close`: what was logged is finalised and
      renamed onto ``rrd``;
    * any exception inside the block (an error, Ctrl-C's ``KeyboardInterrupt``, SIGTERM's
      ``SystemExit`` from the CLI), or ``close(discard=True)``: the temporary file is deleted
      and a previous ``rrd`` stays as it was (a partial recording never replaces it).

    While it records, the lock ``.<name>.lock`` beside ``rrd`` (:func:`bevcore.files.output_lock`)
    refuses a second run recording to the same file. A process killed outright (SIGKILL) leaves
    only ``.<name>.*.partial`` next to it (and a lock the next run takes over).

    Grid positions: every method taking metres converts them with the grid of the data
    (``Detections.grid``, the ``grid`` argument, else the recorder's ``grid``).

    Args:
        rrd: the ``.rrd`` to write (through a temporary file beside it), or None.
        spawn_port: the port of a viewer started by :meth:`open` to stream to, or None.
        serve: host the web viewer on 127.0.0.1 (gRPC server + the ``rerun`` binary).
        app_id: the recording's application id (non-empty).
        grid: the BEV grid of data logged without one, and of the blueprint; default
            ``BevGrid()``.
        recording_id: the recording id; None for a new random one.
        web_port: the web viewer's port with ``serve`` (see :func:`plan_serve`).
        grpc_port: the gRPC server's port with ``serve``.
        keep_serving: after a normal :meth:`close`, keep serving until Ctrl-C.
        blueprint: send the default viewer layout (:func:`default_blueprint`).

    Raises:
        BevappsError: an empty ``app_id``, an unwritable ``rrd`` or one another run records to,
            no Rerun SDK, ``serve`` without the ``rerun`` binary, or bad ports.
    """

    enabled = True

    def __init__(self, *, rrd: Path | None, spawn_port: int | None, serve: bool, app_id: str,
                 grid: BevGrid | None = None, recording_id: str | None = None,
                 web_port: int | None = None, grpc_port: int | None = None,
                 keep_serving: bool = True, blueprint: bool = True) -> None:
        if not isinstance(app_id, str) or not app_id:
            raise BevappsError(f"app_id must be a non-empty string, got {app_id!r}")
        self.grid = grid or BevGrid()
        self.app_id = app_id
        self.rrd_path: Path | None = None
        self.serve_plan: ServePlan | None = None
        self.spawned = False
        self.keep_serving = keep_serving
        self._tmp: Path | None = None
        self._locks = contextlib.ExitStack()
        self._web_proc: subprocess.Popen | None = None
        self._closed = False
        self._interrupted = False
        self._time: tuple[int, float] | None = None
        self._last_class_image: dict[str, np.ndarray] = {}  # entity → last logged class image
        self._forecast_ids: set[int] = set()  # targets whose forecast is shown (logged, not cleared)

        if rrd is not None:  # fail before any work starts
            check_rrd_path(Path(rrd))
            self._locks.enter_context(output_lock(Path(rrd), "--rrd"))
            try:
                self.rrd_path, self._tmp = prepare_rrd(Path(rrd))
            except BaseException:
                self._locks.close()
                raise
        try:
            rr = import_rerun("--rrd/--spawn/--serve")
            self._rr = rr
            self._rec = rr.RecordingStream(app_id, recording_id=recording_id)
            self._rec.set_log_time_enabled(False)  # only the two documented timelines
            bp = default_blueprint(self.grid) if blueprint else None
            sinks: list[Any] = []
            if self._tmp is not None:
                sinks.append(rr.FileSink(str(self._tmp)))
            if spawn_port is not None:  # a viewer started by open()
                sinks.append(rr.GrpcSink(f"rerun+http://{LOCALHOST}:{spawn_port}/proxy"))
                self.spawned = True
            if serve:
                binary = rerun_binary()
                if binary is None:
                    raise BevappsError("--serve needs the `rerun` binary of rerun-sdk "
                                       f"(pip install 'rerun-sdk=={RERUN_PIN}.*'); none found")
                plan = plan_serve(web_port, grpc_port)
                sinks.append(rr.GrpcServerSink(plan.bind_ip, plan.grpc_port))
                self.serve_plan = plan
                self._binary = binary
            if sinks:
                self._rec.set_sinks(*sinks, default_blueprint=bp)
            if self.serve_plan is not None:
                self._web_proc = subprocess.Popen(
                    self.serve_plan.web_command(self._binary),
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                    env={**os.environ, "RERUN_APP_ONLY": "true"},
                )
                print(f"bevapps: web viewer on {self.serve_plan.viewer_url}", file=sys.stderr)
            self._rec.log(BEV, rr.AnnotationContext([rr.AnnotationInfo(id=i, label=lab, color=rgba)
                                                      for i, lab, rgba in CLASSES]), static=True)
        except BaseException:
            self._abort()
            raise

    # -- construction ------------------------------------------------------------------

    @classmethod
    def open(cls, rrd: str | Path | None = None, spawn: bool = False, serve: bool = False, *,
             app_id: str = "bevapps", grid: BevGrid | None = None, recording_id: str | None = None,
             web_port: int | None = None, grpc_port: int | None = None,
             keep_serving: bool = True) -> "Recorder | NullRecorder":
        """A :class:`Recorder` with the asked-for sinks, or a :class:`NullRecorder` when none is asked.

        With no sink (or ``spawn`` alone and no display or viewer binary, then with a note on
        stderr) rerun is not even imported.

        Args:
            rrd: replay file (``.rrd``; its folder is created), or None.
            spawn: live native viewer when a display and the ``rerun`` binary exist.
            serve: web viewer on 127.0.0.1 at ``web_port`` fed by a gRPC server on ``grpc_port``.
            app_id: the recording's application id (non-empty).
            grid: the BEV grid of data logged without one, and of the blueprint; default
                ``BevGrid()``.
            recording_id: the recording id; None for a new random one.
            web_port: the web viewer's port; None for 9090 when free, else a free one.
            grpc_port: the gRPC server's port; None for 9876 when free, else a free one.
            keep_serving: after a normal :meth:`close`, keep serving until Ctrl-C.

        Returns:
            The recorder (use it as a context manager, or call :meth:`close`).

        Raises:
            BevappsError: an ``rrd`` that does not end in ``.rrd`` or cannot be written (before
                anything is logged), no Rerun SDK, ``serve`` without the ``rerun`` binary, bad ports,
                or an empty ``app_id``.
        """
        if spawn and not viewer.can_spawn():
            note = " (the --rrd replay is still written)" if rrd is not None else ""
            print("bevapps: --spawn: no display (DISPLAY/WAYLAND_DISPLAY unset) or no `rerun` viewer binary; "
                  f"not opening a viewer{note}", file=sys.stderr)
            spawn = False
        if rrd is None and not spawn and not serve:
            return NullRecorder()
        if rrd is not None:  # an unwritable path fails before a viewer opens
            check_rrd_path(Path(rrd))
        spawn_port = viewer.spawn_viewer() if spawn else None
        if rrd is None and spawn_port is None and not serve:
            return NullRecorder()
        return cls(rrd=None if rrd is None else Path(rrd), spawn_port=spawn_port, serve=serve, app_id=app_id,
                   grid=grid, recording_id=recording_id, web_port=web_port, grpc_port=grpc_port,
                   keep_serving=keep_serving)

    @classmethod
    def from_args(cls, args: argparse.Namespace, app_id: str, *,
                  grid: BevGrid | None = None) -> "Recorder | NullRecorder":
        """:meth:`open` from the options of :func:`add_viz_args` (missing ones count as off).

        Args:
            args: the parsed command line (``rrd``, ``spawn``, ``serve``).
            app_id: the recording's application id.
            grid: as :meth:`open`.

        Returns:
            As :meth:`open`.

        Raises:
            BevappsError: as :meth:`open`.
        """
        return cls.open(getattr(args, "rrd", None), bool(getattr(args, "spawn", False)),
                        bool(getattr(args, "serve", False)), app_id=app_id, grid=grid)

    # -- closing -----------------------------------------------------------------------

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self._interrupted = exc is not None
        self.close(discard=exc is not None)  # a partial recording never replaces an earlier one

    def close(self, *, discard: bool = False) -> None:
        """Flush everything and finish the sinks; idempotent.

        The ``.rrd`` is finalised (footer written) and renamed onto :attr:`rrd_path`, or deleted
        with ``discard=True``. With ``--serve`` (and ``keep_serving``) a normal close then keeps
        the web viewer up until Ctrl-C. A lost live viewer is reported on stderr; the file is
        still written.

        Args:
            discard: delete the temporary ``.rrd`` instead (a previous ``rrd`` stays as it was).
        """
        if self._closed:
            return
        self._closed = True
        try:
            try:
                self._rec.flush()
            except RuntimeError as exc:  # a live viewer went away; the file sink is unaffected
                print(f"bevapps: Rerun viewer connection lost ({exc}); the .rrd is still written",
                      file=sys.stderr)
            if self.serve_plan is not None:  # finish the file, keep the gRPC server for the viewer
                import rerun_bindings

                rerun_bindings.finalize_deferred_sinks(recording=self._rec.to_native())
            else:
                self._rec.disconnect()
            if self._tmp is not None and self.rrd_path is not None:
                if discard:
                    self._tmp.unlink(missing_ok=True)
                else:
                    publish(self._tmp, self.rrd_path)
                self._tmp = None
            if self.serve_plan is not None and self.keep_serving and not discard and not self._interrupted:
                print(f"bevapps: serving the web viewer on {self.serve_plan.viewer_url} - Ctrl-C to stop",
                      file=sys.stderr)
                with contextlib.suppress(KeyboardInterrupt):
                    while self._web_proc is not None and self._web_proc.poll() is None:
                        time.sleep(0.5)
        finally:
            self._abort()

    def _abort(self) -> None:
        """Release everything without finalising (also used when construction fails)."""
        rec = getattr(self, "_rec", None)
        if rec is not None:
            with contextlib.suppress(Exception):
                rec.disconnect()
        if self._web_proc is not None:
            if self._web_proc.poll() is None:
                self._web_proc.terminate()
                try:
                    self._web_proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self._web_proc.kill()
                    self._web_proc.wait(timeout=5)
            self._web_proc = None
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None
        self._locks.close()
        self._closed = True

    # -- logging -----------------------------------------------------------------------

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


def check_rrd_path(path: Path) -> None:
    """``path`` must end in ``.rrd`` and be writable as an output file.

    Args:
        path: the ``--rrd`` file.

    Raises:
        BevappsError: another suffix; a folder, link or special file at ``path``; or a folder
            that cannot be created or written in.
    """
    if path.suffix != ".rrd":
        raise BevappsError(f"--rrd {path}: expected a file name ending in .rrd")
    check_output_file(path, "--rrd")  # not a folder, a link or a special file; its folder writable


def prepare_rrd(path: Path) -> tuple[Path, Path]:
    """Check ``path`` can be written and create the temporary file next to it.

    Args:
        path: the ``--rrd`` file.

    Returns:
        ``(path, temporary file)``, both resolved; the temporary file is
        ``.<name>.<random>.partial`` in ``path``'s folder.

    Raises:
        BevappsError: as :func:`check_rrd_path`, or the temporary file cannot be created.
    """
    check_rrd_path(path)
    try:
        tmp = temp_file_beside(path, suffix=".partial")
    except OSError as exc:
        raise BevappsError(f"--rrd {path}: cannot write in {path.parent} ({exc.strerror or exc})") from exc
    return path.resolve(), tmp.resolve()
