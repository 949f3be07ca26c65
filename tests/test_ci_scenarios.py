"""CI on the tracking-error envelope: every scenario marked ``[check] ci = true`` runs to the end
on its plant and must keep |e(t)| < ρ_env(t) at every tick, and meet its ``[check]`` bounds."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mms_twin.run.runner import run_scenario
from mms_twin.run.scenario import load_scenario, parse_scenario

SCENARIOS = sorted((Path(__file__).parents[1] / "scenarios").glob("*.toml"))
CI_SCENARIOS = [p for p in SCENARIOS if load_scenario(p).check.ci]


def test_the_default_scenario_is_marked_for_ci():
    assert any(p.stem == "paper_sine" for p in CI_SCENARIOS)


@pytest.mark.slow
@pytest.mark.ci_envelope
@pytest.mark.parametrize("path", CI_SCENARIOS, ids=lambda p: p.stem)
def test_ci_scenario_stays_inside_its_envelope(path, tmp_path):
    scenario = load_scenario(path, overrides={"outputs.quicklook": False})  # the picture is not checked here
    outcome = run_scenario(scenario, out_dir=tmp_path, check=True, quiet=True)
    s = outcome.summary
    assert s["termination"] == "completed", s["message"]
    assert s["sim_time_s"] == pytest.approx(scenario.n_ticks * scenario.control_period)
    m = s["metrics"]
    worst = max(abs(e) / r for e, r in zip(outcome.trace["error"], outcome.trace["envelope"]))
    assert s["envelope_ok"], (
        f"{path.name}: {m['envelope_violation_fraction']:.2%} of ticks outside the envelope, "
        f"worst |e|/rho = {worst:.2f}"
    )
    assert worst < 1.0
    for key, check in s["bound_checks"].items():
        assert check["ok"], f"{path.name}: {key} = {check['value']:.3e} exceeds {check['bound']:.3e}"
    assert outcome.exit_code == 0
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    assert rerun is not None, "no `rerun` executable next to the interpreter or on PATH (it ships with rerun-sdk)"
    if scenario.outputs.recording:
        proc = subprocess.run([rerun, "rrd", "verify", str(tmp_path / "recording.rrd")],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr


@pytest.mark.slow
def test_the_envelope_check_catches_a_controller_without_its_disturbance_learning(tmp_path):
    """The CI envelope is not so loose that anything passes: ``proposed`` with its load WESN
    switched off has nothing that learns the 8 N·m load step, and must be caught."""
    path = next(p for p in CI_SCENARIOS if p.stem == "load_disturbance")
    data = load_scenario(path).resolved()
    data["controllers"]["proposed"]["wesn_load"]["enabled"] = False
    outcome = run_scenario(parse_scenario(data), out_dir=tmp_path, check=True, quiet=True)
    assert outcome.summary["termination"] == "completed"
    assert not outcome.summary["envelope_ok"]
    assert outcome.exit_code == 1
