"""The package stands on its own: built as a wheel and installed outside the checkout, it runs a
scenario and ``mms-twin model check`` from another directory (what a Dask worker or a user's CI
does). Everything it reads at run time must ship inside it (``mms_twin.data``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SHORT_SCENARIO = """\
# a few ticks of the default rig: the packaged identified parameters design the controller
duration = 0.05
seed = 3
controller = "proposed"
"""


def _run(cmd: list[str], *, cwd: Path, env: dict[str, str], timeout: float = 300.0) -> str:
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{' '.join(cmd)} exited {done.returncode}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.mark.slow
def test_the_wheel_installed_outside_the_checkout_runs_a_scenario_and_checks_the_model(tmp_path):
    # Build from a copy of what a source distribution holds, so the checkout stays untouched.
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    shutil.copytree(REPO / "src", source / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "PYTHONHOME"}}
    env.update(RERUN_ANALYTICS="0", PIP_DISABLE_PIP_VERSION_CHECK="1")
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(source)],
         cwd=tmp_path, env=env)
    (wheel,) = dist.glob("mms_twin-*.whl")

    # A fresh venv; its dependencies (mujoco, numpy, ...) come from this test's environment
    # through a .pth file so nothing is downloaded, but mms_twin comes only from the wheel.
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp_path, env=env)
    python = venv / "bin" / "python"
    venv_site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          cwd=tmp_path, env=env).strip())
    deps = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (venv_site / "deps_from_the_test_environment.pth").write_text("\n".join(sorted(deps)) + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
         cwd=tmp_path, env=env)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    probe = ("import mms_twin, mms_twin.data as d; print(mms_twin.__file__); "
             "print(d.IDENTIFIED_PARAMETERS.is_file(), d.DEFAULT_SCENARIO.is_file())")
    where, shipped = _run([str(python), "-c", probe], cwd=elsewhere, env=env).split("\n")[:2]
    assert Path(where).is_relative_to(venv), f"mms_twin imported from {where}, not the wheel"
    assert shipped == "True True", "the wheel lacks its package data (pyproject [tool.setuptools.package-data])"

    (elsewhere / "short.toml").write_text(SHORT_SCENARIO)
    mms_twin = str(venv / "bin" / "mms-twin")
    _run([mms_twin, "run", "short.toml", "--out", "out"], cwd=elsewhere, env=env)
    summary = json.loads((elsewhere / "out" / "summary.json").read_text())
    assert summary["termination"] == "completed" and (elsewhere / "out" / "trace.parquet").is_file()
    packaged = json.loads((REPO / "src" / "mms_twin" / "data" / "mms4.identified.json").read_text())
    assert summary["design"]["mesh_stiffness"] == packaged["lumped"]["mesh_stiffness"]

    text = _run([mms_twin, "model", "check"], cwd=elsewhere, env=env)
    assert "generator used" in text and "ratio 5.0" in text

    bench_scenario = _run(
        [str(python), "-c", "from mms_twin.run.bench import _scenario; print(_scenario(0.01, 'pid').name)"],
        cwd=elsewhere, env=env,
    )
    assert bench_scenario.strip() == "paper_sine"
