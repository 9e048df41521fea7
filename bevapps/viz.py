"""Rerun logging: the one module of the project that imports ``rerun`` (rerun-sdk 0.41).

``rerun`` is imported lazily, inside the functions that need it: ``import bevapps.viz``
imports nothing of Rerun, and with no logging option (:meth:`Recorder.open` with neither
``rrd``, ``spawn`` nor ``serve``) the caller gets a :class:`NullRecorder` whose methods do
nothing, so nothing of Rerun runs.

Usage::

    with Recorder.open(rrd="run.rrd", app_id="bevapps_track", grid=grid) as rec:
        for frame, (layout, dets) in enumerate(...):
            rec.log_layout(frame, t, layout.road, layout.vehicle, grid)
            rec.log_tracks(frame, t, tracked, trails)
    # the .rrd is complete here (written to a temporary file, renamed on close)

Each recording uses its own explicit ``rr.RecordingStream`` (never the global one) and
two timelines: ``frame`` (sequence, the frame index) and ``time`` (duration, seconds).

Entity tree (fixed; every BEV entity is drawn in grid-cell coordinates — x = column,
y = row, so forward is image-up as in MonoLayout's layouts; cell ``(r, c)`` covers
``[c, c+1) × [r, r+1)``, the same pixels as the occupancy images)::

    world/camera/image        camera frame (JPEG-compressed by default)            [Image]
    world/bev                 class colours of the occupancy (static)   [AnnotationContext]
    world/bev/road            road occupancy > 0.5 as class 1              [SegmentationImage]
    world/bev/vehicles        vehicle occupancy > 0.5 as class 2           [SegmentationImage]
                              (uint8 grey probability images instead with as_probability=True)
    world/bev/detections      blob footprints, closed oriented outlines         [LineStrips2D]
    world/tracks              tracked footprints (label = track id, one stable colour per
                              id) and their centres              [LineStrips2D + Points2D]
    world/tracks/trails       each live track's past centres, one strip per id  [LineStrips2D]
    world/forecast/<id>       predicted future centres of target <id>  [LineStrips2D + Points2D]
    world/forecast/<id>/heatmap  heatmap of one step, colour with alpha = heat (optional) [Image]
    world/truth/<id>          ground-truth future centres of <id>     [LineStrips2D + Points2D]
    metrics/<name>            scalars over time (live tracks, per-frame errors …)     [Scalars]
    log                       text messages                                          [TextLog]

Frames with nothing to show log empty batches, so a view never keeps stale boxes.
:func:`default_blueprint` lays out the views (BEV, camera, time series, log).

Reading back: :func:`summarise_rrd` (entities, timelines, frame count) and
:func:`read_component` (one component's values per frame) use ``rerun.chunk.RrdReader``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bevapps.fsutil import check_input_file, check_output_file, publish
from layout.errors import BevappsError, InputFormatError
from layout.grid import BevGrid
from layout.raster import box_corners_xz_m

if TYPE_CHECKING:  # no runtime import: tracking pulls in OpenCV, rerun is lazy
    from tracking.types import Detections

__all__ = [
    "ENTITY_PATHS",
    "LOCALHOST",
    "TIMELINES",
    "NullRecorder",
    "Recorder",
    "RrdSummary",
    "ServePlan",
    "add_viz_args",
    "bench_logging",
    "default_blueprint",
    "format_summary",
    "has_display",
    "plan_serve",
    "read_component",
    "rerun_binary",
    "summarise_rrd",
    "track_colours",
]

RERUN_PIN = "0.41"
LOCALHOST = "127.0.0.1"
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
TIMELINES = ("frame", "time")

CAMERA = "world/camera/image"
BEV = "world/bev"
ROAD = "world/bev/road"
VEHICLES = "world/bev/vehicles"
DETECTIONS = "world/bev/detections"
TRACKS = "world/tracks"
TRAILS = "world/tracks/trails"
FORECAST = "world/forecast"
TRUTH = "world/truth"
TRUTH_BOXES = "world/truth/boxes"
METRICS = "metrics"
LOG = "log"
ENTITY_PATHS = (CAMERA, BEV, ROAD, VEHICLES, DETECTIONS, TRACKS, TRAILS, FORECAST, TRUTH, METRICS, LOG)

ROAD_CLASS, VEHICLE_CLASS = 1, 2
_CLASSES = (  # (id, label, RGBA); class 0 is transparent so vehicles overlay the road
    (0, "free", (0, 0, 0, 0)),
    (ROAD_CLASS, "road", (95, 95, 105, 255)),
    (VEHICLE_CLASS, "vehicle", (255, 150, 40, 255)),
)
_TEXT_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
_DETECTION_RGB = (235, 235, 235)
_FORECAST_RGB = (230, 60, 220)
_TRUTH_RGB = (60, 220, 90)


# -- command-line options --------------------------------------------------------------


def add_viz_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--rrd FILE``, ``--spawn`` and ``--serve`` to a command's parser (no rerun import)."""
    g = parser.add_argument_group("logging (Rerun)")
    g.add_argument("--rrd", type=Path, default=None, metavar="FILE",
                   help="save a replay of the run to FILE.rrd (written atomically when the run ends; "
                   "open it with `bevapps replay FILE.rrd`)")
    g.add_argument("--spawn", action="store_true",
                   help="stream the run live to a Rerun viewer window (when a display exists)")
    g.add_argument("--serve", action="store_true",
                   help=f"serve the web viewer on {LOCALHOST} only (http://{LOCALHOST}:{DEFAULT_WEB_PORT}, "
                   "or a free port when taken) while the run lasts and until Ctrl-C after it")


# -- small helpers (no rerun) ----------------------------------------------------------


def track_colours(track_id: np.ndarray) -> np.ndarray:
    """Stable colours of track ids: (K,) int → (K, 3) uint8 RGB, the same id always the same
    colour (golden-ratio hue steps, so neighbouring ids differ clearly)."""
    ids = np.asarray(track_id, dtype=np.int64).reshape(-1)
    h = (ids * 0.6180339887498949 + 0.11) % 1.0
    s, v = 0.80, 0.95
    i = np.floor(h * 6).astype(np.int64) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    vv = np.full_like(h, v)
    pp, qq, tt = np.full_like(h, p), q, t
    r = np.choose(i, [vv, qq, pp, pp, tt, vv])
    g = np.choose(i, [tt, vv, vv, qq, pp, pp])
    b = np.choose(i, [pp, pp, tt, vv, vv, qq])
    return np.round(np.stack([r, g, b], axis=1) * 255).astype(np.uint8)


def _to_view(grid: BevGrid, xz_m: np.ndarray) -> np.ndarray:
    """(…, 2) ``(x, z)`` metres → (…, 2) float32 ``(col, row)`` view coordinates."""
    return grid.metres_to_continuous(xz_m)[..., ::-1].astype(np.float32)


def _outlines(grid: BevGrid, centre_xz_m: np.ndarray, size_lw_m: np.ndarray,
              yaw_rad: np.ndarray) -> np.ndarray:
    """Closed footprint outlines in view coordinates: (K, 5, 2) float32."""
    corners = box_corners_xz_m(centre_xz_m, size_lw_m, yaw_rad)  # (K, 4, 2)
    closed = np.concatenate([corners, corners[:, :1]], axis=1)
    return _to_view(grid, closed)


def _check_xz(name: str, a: Any) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise BevappsError(f"{name} must have shape (T, 2) of (x, z) metres, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise BevappsError(f"{name} contains non-finite values")
    return arr


def _check_grid_image(name: str, a: Any, grid: BevGrid) -> np.ndarray:
    if not isinstance(a, np.ndarray) or a.shape != grid.shape:
        raise BevappsError(f"{name} must be an array of shape {grid.shape} for {grid}, got "
                           f"{getattr(a, 'shape', type(a).__name__)}")
    return a


def _check_entity_name(kind: str, name: str) -> str:
    if not isinstance(name, str) or not name or not all(ch.isalnum() or ch in "_-./" for ch in name) \
            or name.startswith("/") or name.endswith("/") or "//" in name:
        raise BevappsError(f"{kind} must be a non-empty path of letters, digits, '_', '-', '.' and '/', "
                           f"got {name!r}")
    return name


def has_display() -> bool:
    """Whether a native viewer window can open: always on macOS/Windows, and on other
    systems when ``DISPLAY`` or ``WAYLAND_DISPLAY`` is set."""
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_binary() -> str | None:
    """Path of the ``rerun`` viewer/CLI executable shipped with rerun-sdk, or ``None``.

    Order: ``$RERUN_CLI_PATH``, the ``rerun_cli`` package's bundled binary, ``rerun`` on PATH.
    Nothing is imported or run.
    """
    env = os.environ.get("RERUN_CLI_PATH")
    if env and Path(env).is_file():
        return env
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.submodule_search_locations:
        suffix = ".exe" if sys.platform.startswith("win") else ""
        for folder in spec.submodule_search_locations:
            exe = Path(folder) / f"rerun{suffix}"
            if exe.is_file():
                return str(exe)
    return shutil.which("rerun")


def _can_spawn() -> bool:
    return has_display() and rerun_binary() is not None


def _spawn_viewer(timeout_s: float = 15.0) -> int | None:
    """Start a detached native viewer listening on 127.0.0.1 (a free port) and wait until it
    accepts connections; its port, or None (with a note on stderr) when it did not start."""
    binary = rerun_binary()
    if binary is None:
        return None
    port = _free_port()
    proc = subprocess.Popen([binary, "--port", str(port), "--bind", LOCALHOST, "--expect-data-soon"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env={**os.environ, "RERUN_APP_ONLY": "true"})
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            socket.create_connection((LOCALHOST, port), timeout=0.2).close()
            return port
        except OSError:
            time.sleep(0.1)
    if proc.poll() is None:
        proc.terminate()
    print(f"bevapps: --spawn: the Rerun viewer did not start (exit code {proc.poll()}); not streaming live",
          file=sys.stderr)
    return None


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOCALHOST, port))
        except OSError:
            return False
    return True


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOCALHOST, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class ServePlan:
    """Where ``--serve`` listens: everything on 127.0.0.1.

    grpc_port: the in-process gRPC server (``rr.GrpcServerSink(bind_ip=127.0.0.1)``);
    web_port: the web viewer, hosted by the ``rerun`` binary with ``--bind 127.0.0.1``.
    """

    grpc_port: int
    web_port: int
    bind_ip: str = LOCALHOST

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{self.bind_ip}:{self.grpc_port}/proxy"

    @property
    def viewer_url(self) -> str:
        """The address to open in a browser (the viewer connects to :attr:`grpc_url`)."""
        return f"http://{self.bind_ip}:{self.web_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    def web_command(self, binary: str, source: str | None = None) -> list[str]:
        """The ``rerun`` command line hosting the web viewer of ``source`` (default: the
        gRPC server of :attr:`grpc_url`; or an ``.rrd`` path, then that binary also hosts
        the gRPC server on :attr:`grpc_port`)."""
        cmd = [binary, "--serve-web", "--bind", self.bind_ip, "--web-viewer-port", str(self.web_port)]
        if source is None:
            return [*cmd, self.grpc_url]
        return [*cmd, "--port", str(self.grpc_port), source]


def plan_serve(web_port: int | None = None, grpc_port: int | None = None) -> ServePlan:
    """Ports for ``--serve`` on 127.0.0.1: the given ones, else the defaults (9090 web,
    9876 gRPC) when free, else free ones chosen by the OS. Binds nothing beyond a probe."""

    def pick(port: int | None, default: int, what: str) -> int:
        if port is not None:
            if not (0 < int(port) < 65536):
                raise BevappsError(f"{what} must be a TCP port in 1..65535, got {port}")
            return int(port)
        return default if _port_free(default) else _free_port()

    web = pick(web_port, DEFAULT_WEB_PORT, "web_port")
    grpc = pick(grpc_port, DEFAULT_GRPC_PORT, "grpc_port")
    if web == grpc:
        raise BevappsError(f"web_port and grpc_port must differ, both are {web}")
    return ServePlan(grpc_port=grpc, web_port=web)


def _import_rerun(what: str):
    try:
        import rerun as rr
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise BevappsError(f"{what} needs the Rerun SDK: pip install 'rerun-sdk=={RERUN_PIN}.*' "
                           f"({exc})") from exc
    version = getattr(rr, "__version__", "")
    if not version.startswith(RERUN_PIN + "."):
        warnings.warn(f"bevapps.viz is written for rerun-sdk {RERUN_PIN}.*, found {version}", stacklevel=3)
    return rr


# -- the blueprint ---------------------------------------------------------------------


def default_blueprint(grid: BevGrid | None = None):
    """The default layout of the viewer: the BEV view (layout, detections, tracks,
    forecasts, truth) on the left; the camera view, the metrics time series and the text
    log stacked on the right; the time panel on the ``frame`` timeline."""
    _import_rerun("default_blueprint")
    import rerun.blueprint as rrb

    grid = grid or BevGrid()
    bev = rrb.Spatial2DView(
        name="BEV",
        origin="world",
        contents=["+ $origin/**", "- $origin/camera/**"],
        visual_bounds=rrb.VisualBounds2D(x_range=[0.0, float(grid.size)], y_range=[0.0, float(grid.size)]),
        background=[20, 20, 24],
    )
    right = rrb.Vertical(
        rrb.Spatial2DView(name="Camera", origin="world/camera"),
        rrb.TimeSeriesView(name="Metrics", origin=METRICS),
        rrb.TextLogView(name="Log", origin=LOG),
        row_shares=[2, 2, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(bev, right, column_shares=[3, 2]), rrb.TimePanel(timeline="frame"),
                         collapse_panels=False)


# -- recorders -------------------------------------------------------------------------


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
        return None

    def log_layout(self, frame: int, time_s: float, road: np.ndarray, vehicle: np.ndarray,
                   grid: BevGrid, *, as_probability: bool = False) -> None:
        return None

    def log_image(self, frame: int, time_s: float, image: np.ndarray, *,
                  jpeg_quality: int | None = 80) -> None:
        return None

    def log_detections(self, frame: int, time_s: float, dets: "Detections") -> None:
        return None

    def log_truth_boxes(self, frame: int, time_s: float, centre_xz_m: np.ndarray, size_lw_m: np.ndarray,
                        yaw_rad: np.ndarray, grid: BevGrid) -> None:
        return None

    def log_tracks(self, frame: int, time_s: float, tracked_dets: "Detections",
                   trails: Mapping[int, np.ndarray] | None = None) -> None:
        return None

    def log_forecast(self, frame: int, time_s: float, target_id: int, trajectory_xz_m: np.ndarray,
                     heatmap: np.ndarray | None = None, truth_xz_m: np.ndarray | None = None,
                     *, grid: BevGrid | None = None) -> None:
        return None

    def clear_forecast(self, frame: int, time_s: float, target_id: int) -> None:
        return None

    def log_scalar(self, name: str, frame: int, time_s: float, value: float) -> None:
        return None

    def log_text(self, msg: str, level: str = "INFO", *, frame: int | None = None,
                 time_s: float | None = None) -> None:
        return None


class Recorder(NullRecorder):
    """A Rerun recording of one run: an explicit ``rr.RecordingStream`` with the sinks
    asked for (``.rrd`` file, live viewer, local web viewer).

    Build it with :meth:`open` or :meth:`from_args`; use it as a context manager, or call
    :meth:`close`. The ``.rrd`` is recorded to a temporary file in the same folder and
    renamed onto ``rrd`` when the recording closes, so ``rrd`` is either the complete
    previous file or the complete new one, never half of one:

    * normal end, Ctrl-C (``KeyboardInterrupt``) or ``SystemExit`` inside the ``with``
      block: what was logged is finalised and renamed onto ``rrd`` (a readable replay of
      the interrupted run);
    * an exception (``Exception``) inside the block, or ``close(discard=True)``: the
      temporary file is deleted and a previous ``rrd`` stays as it was.

    A process killed outright (SIGKILL) leaves only ``.<name>.*.partial`` next to it.

    Grid positions: every method taking metres converts them with the grid of the data
    (``Detections.grid``, the ``grid`` argument, else the recorder's ``grid``).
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
        self._web_proc: subprocess.Popen | None = None
        self._closed = False
        self._interrupted = False
        self._time: tuple[int, float] | None = None
        self._last_class_image: dict[str, np.ndarray] = {}  # entity → last logged class image

        if rrd is not None:  # fail before any work starts
            self.rrd_path, self._tmp = _prepare_rrd(Path(rrd))
        try:
            rr = _import_rerun("--rrd/--spawn/--serve")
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
                                                      for i, lab, rgba in _CLASSES]), static=True)
        except BaseException:
            self._abort()
            raise

    # -- construction ------------------------------------------------------------------

    @classmethod
    def open(cls, rrd: str | Path | None = None, spawn: bool = False, serve: bool = False, *,
             app_id: str = "bevapps", grid: BevGrid | None = None, recording_id: str | None = None,
             web_port: int | None = None, grpc_port: int | None = None,
             keep_serving: bool = True) -> "Recorder | NullRecorder":
        """A :class:`Recorder` with the asked-for sinks, or a :class:`NullRecorder` when none
        is asked for (then rerun is not even imported).

        rrd: replay file (``.rrd``; its folder is created); spawn: live native viewer when a
        display exists (otherwise a note on stderr); serve: web viewer on 127.0.0.1 at
        ``web_port`` (default 9090 or a free port) fed by a gRPC server on ``grpc_port``;
        keep_serving: after a normal :meth:`close`, keep serving until Ctrl-C.
        Raises :class:`BevappsError` for an unwritable ``rrd`` before anything is logged.
        """
        if spawn and not _can_spawn():
            note = " (the --rrd replay is still written)" if rrd is not None else ""
            print("bevapps: --spawn: no display (DISPLAY/WAYLAND_DISPLAY unset) or no `rerun` viewer binary; "
                  f"not opening a viewer{note}", file=sys.stderr)
            spawn = False
        if rrd is None and not spawn and not serve:
            return NullRecorder()
        if rrd is not None:  # an unwritable path fails before a viewer opens
            _check_rrd_path(Path(rrd))
        spawn_port = _spawn_viewer() if spawn else None
        if rrd is None and spawn_port is None and not serve:
            return NullRecorder()
        return cls(rrd=None if rrd is None else Path(rrd), spawn_port=spawn_port, serve=serve, app_id=app_id,
                   grid=grid, recording_id=recording_id, web_port=web_port, grpc_port=grpc_port,
                   keep_serving=keep_serving)

    @classmethod
    def from_args(cls, args: argparse.Namespace, app_id: str, *,
                  grid: BevGrid | None = None) -> "Recorder | NullRecorder":
        """:meth:`open` from the options of :func:`add_viz_args` (missing ones count as off)."""
        return cls.open(getattr(args, "rrd", None), bool(getattr(args, "spawn", False)),
                        bool(getattr(args, "serve", False)), app_id=app_id, grid=grid)

    # -- closing -----------------------------------------------------------------------

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self._interrupted = exc is not None
        self.close(discard=isinstance(exc, Exception))

    def close(self, *, discard: bool = False) -> None:
        """Flush everything and finish the sinks; idempotent.

        The ``.rrd`` is finalised (footer written) and renamed onto :attr:`rrd_path`, or
        deleted with ``discard=True``. With ``--serve`` (and ``keep_serving``) a normal close
        then keeps the web viewer up until Ctrl-C.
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
        """road, vehicle: (N, N) occupancy probabilities of ``grid``. Logged as uint8 class
        images (occupied at > 0.5, the project's rule) under the static AnnotationContext of
        ``world/bev``; with ``as_probability`` as uint8 grey images (probability × 255)."""
        rr = self._rr
        road = _check_grid_image("road", road, grid)
        vehicle = _check_grid_image("vehicle", vehicle, grid)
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
        """image: (H, W, 3) RGB or (H, W) grey uint8 camera frame, at ``world/camera/image``;
        JPEG-encoded (OpenCV) unless ``jpeg_quality`` is None."""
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
        """dets: one frame's blobs (``tracking.types.Detections``), as closed footprint
        outlines at ``world/bev/detections`` (an empty batch when there are none)."""
        rr = self._rr
        self._set_time(frame, time_s)
        strips = _outlines(dets.grid, dets.centre_xz_m, dets.size_lw_m, dets.yaw_rad)
        self._rec.log(DETECTIONS, rr.LineStrips2D(strips, colors=_DETECTION_RGB, radii=0.15))

    def log_truth_boxes(self, frame: int, time_s: float, centre_xz_m: np.ndarray, size_lw_m: np.ndarray,
                        yaw_rad: np.ndarray, grid: BevGrid) -> None:
        """Ground-truth footprints of one frame — centre_xz_m (K, 2), size_lw_m (K, 2) metres,
        yaw_rad (K,) KITTI ``rotation_y`` — as green closed outlines at ``world/truth/boxes``
        (an empty batch when K = 0)."""
        rr = self._rr
        centre = _check_xz("centre_xz_m", centre_xz_m)
        size = _check_xz("size_lw_m", size_lw_m)
        yaw = np.asarray(yaw_rad, np.float64).reshape(-1)
        if not (len(centre) == len(size) == len(yaw)):
            raise BevappsError(f"truth boxes: {len(centre)} centres, {len(size)} sizes, {len(yaw)} yaws")
        self._set_time(frame, time_s)
        strips = _outlines(grid, centre, size, yaw)
        self._rec.log(TRUTH_BOXES, rr.LineStrips2D(strips, colors=_TRUTH_RGB, radii=0.12))

    def log_tracks(self, frame: int, time_s: float, tracked_dets: "Detections",
                   trails: Mapping[int, np.ndarray] | None = None) -> None:
        """tracked_dets: the tracker's output (``Detections`` with ``track_id``), as footprint
        outlines labelled with the id and centres at ``world/tracks``; trails: track id →
        (T, 2) past centres ``(x, z)`` m, one strip each at ``world/tracks/trails`` (strips
        of fewer than 2 points are skipped). One colour per id, stable over the run."""
        rr = self._rr
        grid = tracked_dets.grid
        self._set_time(frame, time_s)
        ids = np.asarray(tracked_dets.track_id, dtype=np.int64)
        colours = track_colours(ids)
        strips = _outlines(grid, tracked_dets.centre_xz_m, tracked_dets.size_lw_m, tracked_dets.yaw_rad)
        centres = _to_view(grid, np.asarray(tracked_dets.centre_xz_m, np.float64).reshape(-1, 2))
        labels = [str(i) for i in ids.tolist()]
        self._rec.log(TRACKS, rr.LineStrips2D(strips, colors=colours, labels=labels, radii=0.2),
                      rr.Points2D(centres, colors=colours, radii=0.5))
        if trails is not None:
            keep = [(int(k), _check_xz(f"trails[{k}]", v)) for k, v in trails.items()]
            keep = [(k, v) for k, v in keep if len(v) >= 2]
            trail_colours = track_colours(np.array([k for k, _ in keep], np.int64))
            self._rec.log(TRAILS, rr.LineStrips2D([_to_view(grid, v) for _, v in keep], colors=trail_colours,
                                                  radii=0.15))

    def log_forecast(self, frame: int, time_s: float, target_id: int, trajectory_xz_m: np.ndarray,
                     heatmap: np.ndarray | None = None, truth_xz_m: np.ndarray | None = None,
                     *, grid: BevGrid | None = None) -> None:
        """trajectory_xz_m: (T, 2) predicted future centres of track ``target_id`` →
        ``world/forecast/<id>`` (line strip + points); heatmap: optional (N, N) heat of one
        step (any range, min-max normalised) → ``world/forecast/<id>/heatmap``; truth_xz_m:
        optional (T', 2) ground-truth future → ``world/truth/<id>``."""
        rr = self._rr
        grid = grid or self.grid
        tid = int(target_id)
        traj = _to_view(grid, _check_xz("trajectory_xz_m", trajectory_xz_m))
        self._set_time(frame, time_s)
        self._rec.log(f"{FORECAST}/{tid}", rr.LineStrips2D([traj], colors=_FORECAST_RGB, radii=0.15),
                      rr.Points2D(traj, colors=_FORECAST_RGB, radii=0.35))
        if heatmap is not None:
            h = np.asarray(_check_grid_image("heatmap", heatmap, grid), np.float32)
            if not np.isfinite(h).all():
                raise BevappsError("heatmap contains non-finite values")
            lo, hi = float(h.min()), float(h.max())
            a = np.zeros(h.shape, np.uint8)
            if hi > lo:
                a = np.rint((h - lo) / (hi - lo) * 220).astype(np.uint8)
            rgba = np.empty((*h.shape, 4), np.uint8)
            rgba[..., :3] = _FORECAST_RGB
            rgba[..., 3] = a
            self._rec.log(f"{FORECAST}/{tid}/heatmap", rr.Image(rgba, color_model="RGBA", draw_order=2.0))
        if truth_xz_m is not None:
            truth = _to_view(grid, _check_xz("truth_xz_m", truth_xz_m))
            self._rec.log(f"{TRUTH}/{tid}", rr.LineStrips2D([truth], colors=_TRUTH_RGB, radii=0.15),
                          rr.Points2D(truth, colors=_TRUTH_RGB, radii=0.35))

    def clear_forecast(self, frame: int, time_s: float, target_id: int) -> None:
        """Remove the forecast and truth of ``target_id`` from this frame on (e.g. when the
        target is lost)."""
        rr = self._rr
        self._set_time(frame, time_s)
        self._rec.log(f"{FORECAST}/{int(target_id)}", rr.Clear(recursive=True))
        self._rec.log(f"{TRUTH}/{int(target_id)}", rr.Clear(recursive=True))

    def log_scalar(self, name: str, frame: int, time_s: float, value: float) -> None:
        """One value of the series ``metrics/<name>`` (e.g. ``live_tracks``, ``ade_m``)."""
        name = _check_entity_name("scalar name", name)
        self._set_time(frame, time_s)
        self._rec.log(f"{METRICS}/{name}", self._rr.Scalars(float(value)))

    def log_text(self, msg: str, level: str = "INFO", *, frame: int | None = None,
                 time_s: float | None = None) -> None:
        """A message at ``log`` (level TRACE/DEBUG/INFO/WARN/ERROR/CRITICAL), at the given
        ``frame``/``time_s`` (both or neither), else at the last frame logged."""
        lvl = str(level).upper()
        if lvl not in _TEXT_LEVELS:
            raise BevappsError(f"log level must be one of {', '.join(_TEXT_LEVELS)}, got {level!r}")
        if (frame is None) != (time_s is None):
            raise BevappsError(f"log_text: give frame and time_s together, got frame={frame!r}, "
                               f"time_s={time_s!r}")
        if frame is not None and time_s is not None:
            self._set_time(frame, time_s)
        self._rec.log(LOG, self._rr.TextLog(str(msg), level=lvl))


def _check_rrd_path(path: Path) -> None:
    if path.suffix != ".rrd":
        raise BevappsError(f"--rrd {path}: expected a file name ending in .rrd")
    check_output_file(path, "--rrd")  # not a folder, a link or a special file; its folder writable


def _prepare_rrd(path: Path) -> tuple[Path, Path]:
    """Check ``path`` can be written and create the temporary file next to it."""
    _check_rrd_path(path)
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".partial")
        os.close(fd)
    except OSError as exc:
        raise BevappsError(f"--rrd {path}: cannot write in {parent} ({exc.strerror or exc})") from exc
    return path.resolve(), Path(tmp).resolve()


# -- reading .rrd files back -----------------------------------------------------------


@dataclass
class EntitySummary:
    """One entity of a recording: rows (log calls), component columns, static or not, and
    the frames it has data at."""

    rows: int = 0
    components: set[str] = field(default_factory=set)
    static: bool = False
    frames: set[int] = field(default_factory=set)


@dataclass
class RrdSummary:
    """What an ``.rrd`` file holds (see :func:`summarise_rrd`)."""

    path: Path
    size_bytes: int
    application_id: str
    recording_id: str
    entities: dict[str, EntitySummary]
    timelines: dict[str, tuple[float, float]]  # name → (min, max); ``time`` in seconds
    frames: int  # distinct values of the ``frame`` timeline
    blueprint: bool

    @property
    def bytes_per_frame(self) -> float:
        return self.size_bytes / max(self.frames, 1)


def _open_reader(path: str | Path):
    p = Path(path)
    if not os.path.lexists(p):
        raise InputFormatError("no such .rrd file", p)
    check_input_file(p, ".rrd file", max_bytes=None)  # a regular file: a FIFO or device would hang the reader
    _import_rerun("reading .rrd files")
    import rerun.chunk as rrc

    try:
        reader = rrc.RrdReader(p)
        recordings = reader.recordings()
    except Exception as exc:  # the bindings raise ValueError/OSError/RuntimeError variants
        raise InputFormatError(f"not a readable Rerun .rrd file ({exc})", p) from exc
    if not recordings:
        raise InputFormatError("holds no recording", p)
    return reader, recordings, reader.blueprints()


def _index_values(batch, name: str) -> np.ndarray:
    col = batch.column(name)
    if name == "time":
        return np.asarray(col.cast("int64").to_numpy(zero_copy_only=False), np.float64) / 1e9
    return np.asarray(col.to_numpy(zero_copy_only=False))


def summarise_rrd(path: str | Path) -> RrdSummary:
    """Entities, timelines and frame count of the first recording of an ``.rrd`` file,
    read with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41). Raises :class:`InputFormatError`
    naming the file when it is missing or not a recording."""
    reader, recordings, blueprints = _open_reader(path)
    entities: dict[str, EntitySummary] = {}
    ranges: dict[str, tuple[float, float]] = {}
    frames: set[int] = set()
    for chunk in reader.stream(store=recordings[0]):
        ent = chunk.entity_path
        if ent.startswith("/__"):  # recording properties
            continue
        s = entities.setdefault(ent, EntitySummary())
        s.rows += chunk.num_rows
        batch = chunk.to_record_batch()
        for f in batch.schema:
            if (f.metadata or {}).get(b"rerun:kind") == b"data":
                s.components.add(f.name)
        if chunk.is_static:
            s.static = True
            continue
        for name in chunk.timeline_names:
            v = _index_values(batch, name)
            if len(v) == 0:
                continue
            lo, hi = float(v.min()), float(v.max())
            old = ranges.get(name)
            ranges[name] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
            if name == "frame":
                fr = set(v.astype(np.int64).tolist())
                s.frames |= fr
                frames |= fr
    p = Path(path)
    return RrdSummary(path=p, size_bytes=p.stat().st_size, application_id=recordings[0].application_id,
                      recording_id=recordings[0].recording_id, entities=dict(sorted(entities.items())),
                      timelines=dict(sorted(ranges.items())), frames=len(frames), blueprint=bool(blueprints))


def format_summary(summary: RrdSummary) -> str:
    """A plain-text table of :func:`summarise_rrd`'s result."""
    s = summary
    lines = [
        f"{s.path}: {s.size_bytes / 1e6:.2f} MB, application {s.application_id!r}, "
        f"recording {s.recording_id}",
        f"{s.frames} frames, {s.bytes_per_frame / 1e3:.1f} KB per frame"
        + (", default blueprint included" if s.blueprint else ""),
        "timelines:",
    ]
    for name, (lo, hi) in s.timelines.items():
        unit = " s" if name == "time" else ""
        lines.append(f"  {name:<6} {lo:g} .. {hi:g}{unit}")
    lines.append("entities:")
    width = max([len(e) for e in s.entities] + [10])
    for ent, e in s.entities.items():
        where = "static" if e.static and not e.frames else f"{len(e.frames)} frames"
        archetypes = sorted({c.split(":")[0] for c in e.components})
        lines.append(f"  {ent:<{width}}  {e.rows:>6} rows  {where:<12} {', '.join(archetypes)}")
    return "\n".join(lines)


def read_component(path: str | Path, entity: str, component: str) -> dict[int, Any]:
    """Values of one component of one entity per frame, e.g.
    ``read_component("run.rrd", "world/tracks", "Points2D:positions")`` → ``{frame: value}``
    (numeric lists as numpy arrays; the last row wins when a frame was logged twice;
    static data under key -1)."""
    reader, recordings, _ = _open_reader(path)
    want = "/" + entity.strip("/")
    out: dict[int, Any] = {}
    for chunk in reader.stream(store=recordings[0]):
        if chunk.entity_path != want:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        values = batch.column(component).to_pylist()
        keys = [-1] * len(values) if chunk.is_static else _index_values(batch, "frame").astype(int).tolist()
        for k, v in zip(keys, values):
            try:
                arr = np.asarray(v)
            except ValueError:  # ragged lists (e.g. line strips of different lengths)
                arr = None
            out[int(k)] = arr.astype(np.float64) if arr is not None and arr.dtype.kind in "biuf" else v
    return dict(sorted(out.items()))


# -- benchmark -------------------------------------------------------------------------


def _synthetic_scene(grid: BevGrid, vehicles: int, frames: int, seed: int) -> Iterator[tuple]:
    """A road band and ``vehicles`` cars driving forward: per frame (road, vehicle,
    Detections with track ids, trails)."""
    from layout.raster import rasterise_boxes
    from tracking.types import Detections

    rng = np.random.default_rng(seed)
    road = np.zeros(grid.shape, np.float32)
    centres = grid.cell_centres_m()
    road[np.abs(centres[..., 0]) < 6.0] = 0.9
    x0 = rng.uniform(-5, 5, vehicles)
    z0 = rng.uniform(5, 35, vehicles)
    speed = rng.uniform(-0.3, 0.3, vehicles)
    size = np.tile([4.0, 1.8], (vehicles, 1))
    yaw = np.full(vehicles, -np.pi / 2)
    history: dict[int, list[np.ndarray]] = {i + 1: [] for i in range(vehicles)}
    for f in range(frames):
        z = 2.5 + (z0 + speed * f - 2.5) % 35.0
        centre = np.stack([x0, z], axis=1)
        r = rasterise_boxes(centre, size, yaw, grid=grid)
        vehicle = r.occupancy.astype(np.float32)
        dets = Detections(centre_xz_m=centre, size_lw_m=size.copy(), yaw_rad=yaw.copy(),
                          score=np.full(vehicles, 0.9), area_m2=np.full(vehicles, 7.2),
                          label_image=r.label_image.astype(np.int32), grid=grid,
                          frame=f, track_id=np.arange(1, vehicles + 1, dtype=np.int64))
        for i in range(vehicles):
            history[i + 1] = (history[i + 1] + [centre[i]])[-20:]
        yield road, vehicle, dets, {k: np.array(v) for k, v in history.items()}


def bench_logging(frames: int = 300, grid: BevGrid | None = None, *, vehicles: int = 5, forecasts: int = 1,
                  seed: int = 0, path: str | Path | None = None) -> dict[str, float]:
    """Frames/s of logging a typical frame to an ``.rrd`` file: layout (road + vehicles),
    ``vehicles`` detections and tracks with 20-frame trails, ``forecasts`` 30-step forecast
    (+ truth) and two scalars per frame. The scene is built before the clock starts; the
    time includes closing (flush and rename). Returns frames, vehicles, seconds (wall),
    log_seconds (before closing), frames_per_s, ms_per_frame, cpu_seconds (process CPU
    time, Rerun's writer threads included), frames_per_cpu_s, file_bytes, bytes_per_frame."""
    grid = grid or BevGrid()
    if frames < 1:
        raise BevappsError(f"frames must be >= 1, got {frames}")
    scene = list(_synthetic_scene(grid, vehicles, frames, seed))
    steps = np.linspace(0.5, 15.0, 30)
    with tempfile.TemporaryDirectory(prefix="viz_bench_") as tmpdir:
        out = Path(path) if path is not None else Path(tmpdir) / "bench.rrd"
        t0, c0 = time.perf_counter(), time.process_time()
        with Recorder.open(rrd=out, app_id="bevapps_bench_logging", grid=grid) as rec:
            for f, (road, vehicle, dets, trails) in enumerate(scene):
                t = f * 0.1
                rec.log_layout(f, t, road, vehicle, grid)
                rec.log_detections(f, t, dets)
                rec.log_tracks(f, t, dets, trails)
                for k in range(min(forecasts, len(dets))):
                    c = dets.centre_xz_m[k]
                    traj = np.stack([np.full_like(steps, c[0]), c[1] + steps], axis=1)
                    rec.log_forecast(f, t, int(dets.track_id[k]), traj, truth_xz_m=traj + 0.2)
                rec.log_scalar("live_tracks", f, t, len(dets))
                rec.log_scalar("detections", f, t, len(dets))
            t_log = time.perf_counter() - t0
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        size = out.stat().st_size
    return {
        "frames": float(frames),
        "vehicles": float(vehicles),
        "seconds": total,
        "log_seconds": t_log,
        "frames_per_s": frames / total,
        "ms_per_frame": 1e3 * total / frames,
        "cpu_seconds": cpu,
        "frames_per_cpu_s": frames / max(cpu, 1e-9),
        "file_bytes": float(size),
        "bytes_per_frame": size / frames,
    }
