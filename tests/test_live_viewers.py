"""Live viewing with the real Rerun viewer from the rerun-sdk wheel: a file opens playing in a
loop, ``--connect`` streams a run into a running viewer, ``--spawn`` opens one on a display (Xvfb)
and gives up at once without one, ``--web`` serves the web viewer and the run's data.

The viewer runs headless (``rerun --headless``: its gRPC server and renderer without a window,
on Mesa's software Vulkan) or under Xvfb; both are installed by ``.ci/run``. What arrived is read
back through the viewer's own control API (``rerun.Viewer``), not assumed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

SYSTEM_PACKAGES = ("xvfb", "xauth", "mesa-vulkan-drivers", "libegl-mesa0")
"""Debian packages the real viewer needs here: a virtual display and a software Vulkan."""


def _system_tools_present() -> bool:
    return shutil.which("Xvfb") is not None and any(Path("/usr/share/vulkan/icd.d").glob("lvp_icd.*.json"))


@pytest.fixture(scope="module", autouse=True)
def system_tools():
    """Xvfb and Mesa's lavapipe, installed once when missing and allowed (root with apt-get), so
    the suite runs on a fresh machine; otherwise these tests fail saying what to install (a
    missing tool never turns into a silent skip)."""
    if _system_tools_present():
        return
    apt = shutil.which("apt-get")
    if apt and os.geteuid() == 0:
        subprocess.run([apt, "update", "-qq"], check=True, capture_output=True, timeout=600)
        subprocess.run([apt, "install", "-y", "-qq", "--no-install-recommends", *SYSTEM_PACKAGES],
                       check=True, capture_output=True, timeout=1200,
                       env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
    assert _system_tools_present(), (
        f"the live-viewer tests need {', '.join(SYSTEM_PACKAGES)}: "
        f"apt-get install {' '.join(SYSTEM_PACKAGES)}"
    )

SCENARIO = Path(__file__).parents[1] / "scenarios" / "paper_sine.toml"
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


def short_scenario(tmp_path: Path, duration: float = 0.5) -> Path:
    """paper_sine cut to ``duration`` s (a scenario file, as a user would write it)."""
    text = re.sub(r"(?m)^duration = .*$", f"duration = {duration}", SCENARIO.read_text())
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def mms_twin(*args: object, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mms_twin.cli", *map(str, args)],
        capture_output=True, text=True, env=env or ENV, timeout=timeout,
    )


@pytest.fixture()
def headless_viewer():
    """A real viewer process, headless, on a free port; quit afterwards."""
    import rerun as rr

    from mms_twin.io.rerun_viewer import free_port

    viewer = rr.Viewer.spawn(headless=True, port=free_port())
    try:
        yield viewer
    finally:
        viewer.quit()


def wait_for_recording(viewer, *, timeout: float = 60.0):
    """The viewer's first recording once it has a timeline (it arrives in pieces)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = viewer.get_state()
        recordings = [r for r in state.recordings if r.current_timeline]
        if recordings and not state.loading:
            return recordings[0]
        time.sleep(0.2)
    raise AssertionError(f"no recording arrived in the viewer within {timeout} s")


def test_the_rerun_executable_ships_with_the_dependency():
    from mms_twin.io.rerun_viewer import rerun_executable

    assert rerun_executable() is not None, "rerun-sdk's CLI must be installed beside the interpreter"


def test_a_recording_opens_playing_in_a_loop_in_the_viewer(tmp_path, headless_viewer):
    run = tmp_path / "run"
    assert mms_twin("run", short_scenario(tmp_path, 1.0), "--out", run, "--quiet").returncode == 0
    headless_viewer.open(str(run / "recording.rrd"))
    recording = wait_for_recording(headless_viewer)
    assert recording.current_timeline == "sim_time"
    times = []
    # The headless viewer draws frames at its own (software-rendered, load-dependent) pace, so
    # the cursor is sampled for long enough to see it move forward and wrap around.
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        times.append(headless_viewer.get_state().recordings[0].current_time)
        if any(b > a for a, b in zip(times, times[1:])) and any(b < a for a, b in zip(times, times[1:])):
            break
        time.sleep(0.3)
    assert any(b > a for a, b in zip(times, times[1:])), f"the time cursor did not move: {times}"
    assert any(b < a for a, b in zip(times, times[1:])), f"playback did not loop back: {times}"


def test_connect_streams_a_run_into_a_running_viewer(tmp_path, headless_viewer):
    proc = mms_twin("run", short_scenario(tmp_path), "--out", tmp_path / "run", "--connect",
                    headless_viewer.url, "--quiet")
    assert proc.returncode == 0, proc.stderr
    recording = wait_for_recording(headless_viewer)
    assert recording.current_timeline == "sim_time"
    # a live source is followed: the cursor sits on the newest tick (0.499 s of a 0.5 s run)
    assert recording.current_time == pytest.approx(0.499e9, abs=2e6)
    paths = {e.entity_path for e in headless_viewer.get_recording_schema().entities}
    assert {"/error", "/load/angle", "/backlash", "/torque/motor1", "/world/load"} <= paths


def test_spawn_opens_the_viewer_on_a_display_and_streams_to_it(tmp_path):
    import rerun as rr

    xvfb = shutil.which("Xvfb")
    assert xvfb is not None, "Xvfb is needed to show a real viewer window (.ci/run installs it)"
    display = f":{90 + os.getpid() % 100}"
    server = subprocess.Popen([xvfb, display, "-screen", "0", "1280x800x24"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        env = {**ENV, "DISPLAY": display, "XDG_RUNTIME_DIR": str(tmp_path)}
        env.pop("WAYLAND_DISPLAY", None)
        proc = mms_twin("run", short_scenario(tmp_path), "--out", tmp_path / "run", "--spawn", "--quiet", env=env)
        assert proc.returncode == 0, proc.stderr
        found = re.search(r"Rerun viewer at (\S+) \(pid (\d+)\)", proc.stderr)
        assert found, proc.stderr
        url, pid = found.group(1), int(found.group(2))
        try:
            viewer = rr.Viewer.connect(url)
            recording = wait_for_recording(viewer)
            assert recording.current_timeline == "sim_time"
        finally:
            os.kill(pid, signal.SIGKILL)
    finally:
        server.kill()
        server.wait(timeout=10)


def test_spawn_without_a_display_gives_up_at_once_and_the_run_goes_on(tmp_path):
    env = {k: v for k, v in ENV.items() if k not in {"DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"}}
    out = tmp_path / "run"
    proc = mms_twin("run", short_scenario(tmp_path), "--out", out, "--spawn", "--quiet", env=env)
    # results complete, a live stream failed: exit 2 (docs/contracts.md), said once, recorded
    assert proc.returncode == 2, proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if "--spawn" in line]
    assert len(warnings) == 1 and "display" in warnings[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert {p.name for p in out.iterdir()} >= {"summary.json", "trace.parquet", "recording.rrd"}
    summary = json.loads((out / "summary.json").read_text())
    assert [e["sink"] for e in summary["sink_errors"]] == ["live stream"]
    assert summary["termination"] == "completed"
    # decided before starting the viewer (it may open its port before it finds no display, a
    # race a loaded machine loses), not by a time-out: the reason is in the line
    assert "no display (DISPLAY and WAYLAND_DISPLAY are unset)" in warnings[0], warnings[0]
    assert "did not open port" not in warnings[0]


def test_web_serves_the_viewer_and_the_run_until_interrupted(tmp_path, headless_viewer):
    proc = subprocess.Popen(
        [sys.executable, "-m", "mms_twin.cli", "run", str(short_scenario(tmp_path)), "--out",
         str(tmp_path / "run"), "--web", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        url = None
        deadline = time.monotonic() + 240
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            found = re.search(r"serving the run at (\S+) until Ctrl-C", line)
            url = found.group(1) if found else None
            assert proc.poll() is None or url, proc.stderr.read()
        assert url, "no URL printed"
        with urllib.request.urlopen(url, timeout=10) as page:  # the web viewer's page
            assert page.status == 200
            assert b"rerun" in page.read().lower()
        grpc_url = urllib.parse.unquote(urllib.parse.urlparse(url).query.removeprefix("url="))
        headless_viewer.open(grpc_url)  # what a browser would load: the run, from the server
        recording = wait_for_recording(headless_viewer)
        assert recording.current_timeline == "sim_time"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
