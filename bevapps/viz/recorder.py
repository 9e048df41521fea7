"""The recorders: :class:`Recorder` logs a run to an ``.rrd`` file and/or a live viewer through
an explicit ``rr.RecordingStream`` (its ``log_*`` methods come from
:class:`~bevapps.viz.log_methods.LogMethods`); :class:`NullRecorder` does nothing (no logging
option given).

Usage and the entity tree: docs/rerun.md. ``rerun`` is imported only when a :class:`Recorder`
is built.
"""

from __future__ import annotations

import argparse
import contextlib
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
from bevapps.viz.entities import BEV, CLASSES
from bevapps.viz.log_methods import LogMethods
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
        """As :meth:`Recorder.close`; nothing is logged."""

    def log_layout(self, frame: int, time_s: float, road: np.ndarray, vehicle: np.ndarray,
                   grid: BevGrid, *, as_probability: bool = False) -> None:
        """As :meth:`LogMethods.log_layout`; nothing is logged."""

    def log_image(self, frame: int, time_s: float, image: np.ndarray, *,
                  jpeg_quality: int | None = 80) -> None:
        """As :meth:`LogMethods.log_image`; nothing is logged."""

    def log_detections(self, frame: int, time_s: float, dets: "Detections") -> None:
        """As :meth:`LogMethods.log_detections`; nothing is logged."""

    def log_truth_boxes(self, frame: int, time_s: float, centre_xz_m: np.ndarray, size_lw_m: np.ndarray,
                        yaw_rad: np.ndarray, grid: BevGrid) -> None:
        """As :meth:`LogMethods.log_truth_boxes`; nothing is logged."""

    def log_tracks(self, frame: int, time_s: float, tracked_dets: "Detections",
                   trails: Mapping[int, np.ndarray] | None = None) -> None:
        """As :meth:`LogMethods.log_tracks`; nothing is logged."""

    def log_forecast(self, frame: int, time_s: float, target_id: int, trajectory_xz_m: np.ndarray,
                     modes: tuple[np.ndarray, np.ndarray] | None = None, truth_xz_m: np.ndarray | None = None,
                     *, grid: BevGrid | None = None) -> None:
        """As :meth:`LogMethods.log_forecast`; nothing is logged."""

    def clear_forecast(self, frame: int, time_s: float, target_id: int) -> None:
        """As :meth:`LogMethods.clear_forecast`; nothing is logged."""

    def clear_forecasts(self, frame: int, time_s: float) -> None:
        """As :meth:`LogMethods.clear_forecasts`; nothing is logged."""

    def log_scalar(self, name: str, frame: int, time_s: float, value: float) -> None:
        """As :meth:`LogMethods.log_scalar`; nothing is logged."""

    def log_text(self, msg: str, level: str = "INFO", *, frame: int | None = None,
                 time_s: float | None = None) -> None:
        """As :meth:`LogMethods.log_text`; nothing is logged."""


class Recorder(LogMethods, NullRecorder):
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
