"""Regenerate the viewer screenshots in docs/img/ from a fresh run (needs the test extra, Xvfb is
not needed; the native viewer runs headless on Mesa's software Vulkan, the web viewer in
headless Chromium):

    python tools/screenshots.py                # both
    python tools/screenshots.py --only native  # docs/img/rerun_viewer.png
    python tools/screenshots.py --only web     # docs/img/rerun_web_viewer.png

System packages: mesa-vulkan-drivers (native), chromium (web); the web one also needs
``pip install playwright`` (it drives the system Chromium; it downloads no browser).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMG = ROOT / "docs" / "img"
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
CURSOR_S = 4.7
"""Where the native screenshot puts the time cursor: the load passing a torque reversal."""


def _run(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "mms_twin.cli", *args], check=True, env=ENV)


def native(work: Path) -> Path:
    """paper_sine's recording in the real viewer (headless), cursor at CURSOR_S, paused."""
    import rerun as rr

    from mms_twin.io.rerun_viewer import free_port

    run = work / "paper_sine"
    _run("run", str(ROOT / "scenarios" / "paper_sine.toml"), "--out", str(run), "--quiet")
    viewer = rr.Viewer.spawn(headless=True, port=free_port(), extra_args=["--window-size", "1920x1080"])
    try:
        viewer.open(str(run / "recording.rrd"))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            state = viewer.get_state()
            if state.recordings and state.recordings[0].current_timeline and not state.loading:
                break
            time.sleep(0.3)
        viewer.set_time("sim_time", duration=CURSOR_S, play_state="paused")
        time.sleep(8.0)  # let the software renderer draw the paused frame and the start-up toast fade
        out = IMG / "rerun_viewer.png"
        viewer.save_screenshot(str(out))
        return out
    finally:
        viewer.quit()


def web(work: Path) -> Path:
    """``mms-twin run --web`` served to headless Chromium; the page after the run arrived."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("the web screenshot needs Chromium: apt-get install chromium")
    scenario = work / "short.toml"
    text = (ROOT / "scenarios" / "paper_sine.toml").read_text()
    scenario.write_text(re.sub(r"(?m)^duration = .*$", "duration = 3.0", text))
    proc = subprocess.Popen(
        [sys.executable, "-m", "mms_twin.cli", "run", str(scenario), "--out", str(work / "web"), "--web", "--quiet"],
        stdout=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        url = None
        while url is None:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                raise SystemExit("mms-twin run --web ended without serving")
            found = re.search(r"serving the run at (\S+) until Ctrl-C", line)
            url = found.group(1) if found else None
        out = IMG / "rerun_web_viewer.png"
        from playwright.sync_api import sync_playwright  # pip install playwright; uses the system Chromium

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=[
                "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-quic",
            ])
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(url + "&renderer=webgl")
            time.sleep(40.0)  # the wasm viewer compiles its shaders in software: give it time
            page.screenshot(path=str(out))
            browser.close()
        return out
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("native", "web"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name, make in (("native", native), ("web", web)):
            if args.only in (None, name):
                print(f"wrote {make(Path(tmp))}")


if __name__ == "__main__":
    main()
