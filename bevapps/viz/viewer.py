"""Rerun viewer processes and ports: native viewer windows (``--spawn``), the local web viewer
(``--serve``, on 127.0.0.1 only) and the lazy, version-checked import of ``rerun``."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import warnings
from dataclasses import dataclass
from pathlib import Path

from bevcore.errors import BevappsError

__all__ = [
    "DEFAULT_GRPC_PORT",
    "DEFAULT_WEB_PORT",
    "LOCALHOST",
    "RERUN_PIN",
    "ServePlan",
    "can_spawn",
    "free_port",
    "has_display",
    "import_rerun",
    "plan_serve",
    "port_free",
    "rerun_binary",
    "spawn_viewer",
]

RERUN_PIN = "0.41"
LOCALHOST = "127.0.0.1"
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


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


def can_spawn() -> bool:
    """Whether ``--spawn`` can open a viewer: a display and the ``rerun`` binary."""
    return has_display() and rerun_binary() is not None


def spawn_viewer(timeout_s: float = 15.0) -> int | None:
    """Start a detached native viewer on 127.0.0.1 (a free port); wait until it accepts connections.

    Args:
        timeout_s: how long to wait for the viewer to accept a connection, seconds.

    Returns:
        Its TCP port; or None when there is no ``rerun`` binary, or (with a note on stderr)
        when it did not start in time.
    """
    binary = rerun_binary()
    if binary is None:
        return None
    port = free_port()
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


def port_free(port: int) -> bool:
    """Whether TCP ``port`` on 127.0.0.1 can be bound now.

    Args:
        port: the TCP port, 1 … 65535.

    Returns:
        True when a bind succeeded (the probe socket is closed again).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOCALHOST, port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A TCP port on 127.0.0.1 that the OS reports free."""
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
        """The ``rerun`` command line hosting the web viewer of ``source``.

        Args:
            binary: the ``rerun`` executable (:func:`rerun_binary`).
            source: None for the gRPC server of :attr:`grpc_url`; or an ``.rrd`` path, then that
                binary also hosts the gRPC server on :attr:`grpc_port`.

        Returns:
            The argument list for ``subprocess.Popen``.
        """
        cmd = [binary, "--serve-web", "--bind", self.bind_ip, "--web-viewer-port", str(self.web_port)]
        if source is None:
            return [*cmd, self.grpc_url]
        return [*cmd, "--port", str(self.grpc_port), source]


def plan_serve(web_port: int | None = None, grpc_port: int | None = None) -> ServePlan:
    """Ports for ``--serve`` on 127.0.0.1. Binds nothing beyond a probe.

    Args:
        web_port: the web viewer's port; None for 9090 when free, else one the OS picks.
        grpc_port: the gRPC server's port; None for 9876 when free, else one the OS picks.

    Returns:
        The :class:`ServePlan`.

    Raises:
        BevappsError: a given port outside 1 … 65535, or both ports the same.
    """

    def pick(port: int | None, default: int, what: str) -> int:
        if port is not None:
            if not (0 < int(port) < 65536):
                raise BevappsError(f"{what} must be a TCP port in 1..65535, got {port}")
            return int(port)
        return default if port_free(default) else free_port()

    web = pick(web_port, DEFAULT_WEB_PORT, "web_port")
    grpc = pick(grpc_port, DEFAULT_GRPC_PORT, "grpc_port")
    if web == grpc:
        raise BevappsError(f"web_port and grpc_port must differ, both are {web}")
    return ServePlan(grpc_port=grpc, web_port=web)


def import_rerun(what: str):
    """``import rerun``: the pinned version; another one warns.

    Args:
        what: names the caller in the error (``"--rrd/--spawn/--serve"``).

    Returns:
        The ``rerun`` module.

    Raises:
        BevappsError: the Rerun SDK is not installed.
    """
    try:
        import rerun as rr
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise BevappsError(f"{what} needs the Rerun SDK: pip install 'rerun-sdk=={RERUN_PIN}.*' "
                           f"({exc})") from exc
    version = getattr(rr, "__version__", "")
    if not version.startswith(RERUN_PIN + "."):
        warnings.warn(f"bevapps.viz is written for rerun-sdk {RERUN_PIN}.*, found {version}", stacklevel=3)
    return rr
