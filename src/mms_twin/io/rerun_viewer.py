"""Live Rerun viewers for a run: a native viewer process (``--spawn``) and the web viewer (``--web``).

Both are *sinks that may be missing*: a machine without a display cannot show a native viewer,
and a port may be taken. Each function here either returns a working endpoint or raises
:class:`ViewerUnavailable` with one line saying why, quickly, so the run can go on without it
(the recording file and the results never depend on a viewer).

The native viewer is the ``rerun`` executable shipped in the rerun-sdk wheel, started as its own
process with a gRPC server on a free port; the SDK streams to it with a ``GrpcSink``. Starting
it ourselves (rather than ``rr.spawn``) gives us the process handle, so a viewer that exits at
once (no display) is noticed in well under a second instead of after a 30 s flush timeout.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

__all__ = [
    "SPAWN_TIMEOUT",
    "ViewerUnavailable",
    "SpawnedViewer",
    "free_port",
    "rerun_executable",
    "spawn_viewer",
    "wait_for_port",
    "web_viewer_url",
]

SPAWN_TIMEOUT = 5.0
"""s, how long a spawned viewer may take to open its gRPC port before it is given up."""


class ViewerUnavailable(RuntimeError):
    """No viewer could be reached or started; ``str(err)`` is the one line to show."""


@dataclass
class SpawnedViewer:
    """A native viewer process started by :func:`spawn_viewer`.

    Attributes
    ----------
    process : subprocess.Popen
        The viewer; it outlives the run (the user closes its window).
    url : str
        Its gRPC endpoint, ``rerun+http://127.0.0.1:PORT/proxy``.
    """

    process: subprocess.Popen
    url: str


def rerun_executable() -> str | None:
    """The ``rerun`` CLI of the installed rerun-sdk: next to this interpreter first, then PATH."""
    return shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(
    port: int, *, timeout: float, host: str = "127.0.0.1", process: subprocess.Popen | None = None
) -> bool:
    """True once ``host:port`` accepts a TCP connection, False after ``timeout`` s (or at once
    when ``process`` has exited)."""
    deadline = time.monotonic() + timeout
    while True:
        if process is not None and process.poll() is not None:
            return False
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def spawn_viewer(*, port: int | None = None, timeout: float = SPAWN_TIMEOUT) -> SpawnedViewer:
    """Start the native Rerun viewer with a gRPC server on ``port`` (default: a free one).

    Raises
    ------
    ViewerUnavailable
        No ``rerun`` executable, the viewer exited at once (typically: no display), or its port
        did not open within ``timeout`` s. The process is stopped before raising.
    """
    exe = rerun_executable()
    if exe is None:
        raise ViewerUnavailable("no `rerun` executable next to the interpreter or on PATH (it ships with rerun-sdk)")
    if sys.platform.startswith("linux") and not any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")):
        # The viewer opens its gRPC port before its window, so without a display it may
        # accept the connection and only then exit: decided here, not by a race.
        raise ViewerUnavailable("no display (DISPLAY and WAYLAND_DISPLAY are unset); is there a display?")
    port = free_port() if port is None else port
    process = subprocess.Popen(
        [exe, "--port", str(port), "--expect-data-soon"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # Ctrl-C on the run must not close the viewer the user watches
    )
    if wait_for_port(port, timeout=timeout, process=process):
        return SpawnedViewer(process=process, url=f"rerun+http://127.0.0.1:{port}/proxy")
    if process.poll() is None:
        process.kill()
        process.wait(timeout=5)
        raise ViewerUnavailable(f"the Rerun viewer did not open port {port} within {timeout:g} s")
    reason = _last_line(process.stderr.read().decode(errors="replace") if process.stderr else "")
    raise ViewerUnavailable(
        f"the Rerun viewer exited at start (code {process.returncode}"
        f"{': ' + reason if reason else ''}); is there a display?"
    )


def web_viewer_url(*, web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The address to open in a browser: the web viewer, told where the run's gRPC server is."""
    grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{web_port}/?url={quote(grpc_url, safe='')}"


def _last_line(text: str) -> str:
    """The viewer's last stderr line, without colour codes and Rust source locations."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    if not lines:
        return ""
    return re.sub(r" at \S+\.rs:\d+(:\d+)?:?", ":", lines[-1])[:200]
