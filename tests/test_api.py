"""The Python API (docs/contracts.md, "Python"): ``mms_twin.load_scenario``, ``mms_twin.simulate``
and ``Result``. A built-in controller through :func:`simulate` and through ``mms-twin run`` gives
the same trace bit for bit (they share :func:`mms_twin.run.runner.execute`)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import mms_twin
from mms_twin.cli import main
from mms_twin.control.registry import ControllerError
from mms_twin.run.scenario import ScenarioError

TINY = """
name = "tiny"
duration = 0.3
seed = 4
controller = "proposed"
[plant]
kind = "{kind}"
[reference]
kind = "sine"
amplitude = 0.2
frequency = 1.0
[outputs]
recording = false
"""


def _tiny(tmp_path, kind="lumped"):
    path = tmp_path / f"tiny_{kind}.toml"
    path.write_text(TINY.format(kind=kind))
    return path


def test_the_contract_names_are_importable_from_the_package():
    from mms_twin import (  # noqa: F401
        ControlOutput,
        Controller,
        DesignModel,
        Measurement,
        Reference,
        Result,
        load_scenario,
        simulate,
    )
    from mms_twin.control.base import Controller as BaseController
    from mms_twin.interface import Measurement as InterfaceMeasurement

    assert Controller is BaseController and Measurement is InterfaceMeasurement
    assert set(mms_twin.__all__) >= {"load_scenario", "simulate", "Measurement", "Reference",
                                     "ControlOutput", "DesignModel", "Controller"}
    with pytest.raises(AttributeError):
        mms_twin.no_such_name  # noqa: B018


@pytest.mark.parametrize(("kind", "controller"), [("twin", "proposed"), ("lumped", "pid")])
def test_simulate_and_the_cli_give_bit_identical_traces(tmp_path, kind, controller):
    path = _tiny(tmp_path, kind)
    out = tmp_path / "cli"
    assert main(["run", str(path), "--controller", controller, "--out", str(out), "--quiet"]) == 0
    on_disk = pq.read_table(out / "trace.parquet")

    result = mms_twin.simulate(mms_twin.load_scenario(path), controller)
    assert isinstance(result.trace, pa.Table)
    assert result.trace.column_names == on_disk.column_names
    assert result.trace.equals(on_disk)
    for name in on_disk.column_names:
        assert result.trace.column(name).to_numpy().tobytes() == on_disk.column(name).to_numpy().tobytes()
    summary = json.loads((out / "summary.json").read_text())
    assert result.metrics == summary["metrics"]  # exact; a metric over no data is None in both
    assert result.summary["controller"] == summary["controller"] == controller
    assert result.termination == "completed" and result.envelope_ok is summary["envelope_ok"]
    assert result.summary["scenario"] == summary["scenario"]
    assert result.out_dir is None and result.summary["files"]["trace"] is None


def test_simulate_with_out_dir_writes_what_run_writes(tmp_path):
    scenario = mms_twin.load_scenario(_tiny(tmp_path), outputs__recording=True)
    out = tmp_path / "api"
    result = mms_twin.simulate(scenario, "pid", out_dir=out)
    assert sorted(p.name for p in out.iterdir()) == ["quicklook.png", "recording.rrd", "summary.json", "trace.parquet"]
    assert pq.read_table(out / "trace.parquet").equals(result.trace)
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["metrics"] == json.loads(json.dumps(result.metrics))
    assert on_disk["files"] == {"summary": "summary.json", "trace": "trace.parquet",
                                "recording": "recording.rrd", "quicklook": "quicklook.png"}
    # and it re-runs from the summary through the CLI, bit for bit
    again = tmp_path / "again"
    assert main(["run", str(out / "summary.json"), "--out", str(again), "--quiet"]) == 0
    assert pq.read_table(again / "trace.parquet").equals(result.trace)


def test_record_forces_a_recording_and_needs_out_dir(tmp_path):
    scenario = mms_twin.load_scenario(_tiny(tmp_path))  # recording = false in the file
    out = tmp_path / "rec"
    mms_twin.simulate(scenario, "pid", out_dir=out, record=True)
    assert (out / "recording.rrd").stat().st_size > 0
    with pytest.raises(ValueError, match="record=True needs out_dir"):
        mms_twin.simulate(scenario, "pid", record=True)


def test_load_scenario_overrides_with_dots_or_double_underscores(tmp_path):
    path = _tiny(tmp_path)
    base = mms_twin.load_scenario(path)
    a = mms_twin.load_scenario(path, duration=0.2, plant__geometry__circular_backlash=1e-3)
    b = mms_twin.load_scenario(path, **{"duration": 0.2, "plant.geometry.circular_backlash": 1e-3})
    assert a == b
    assert a.duration == 0.2 and a.plant.geometry.circular_backlash == 1e-3
    assert base.plant.geometry.circular_backlash != 1e-3 and base.duration == 0.3
    # a mapping, a summary dict and a Scenario are accepted too
    assert mms_twin.load_scenario(base.resolved()).resolved() == base.resolved()
    summary = {"metrics": {}, "scenario": base.resolved()}
    assert mms_twin.load_scenario(summary).resolved() == base.resolved()
    assert mms_twin.load_scenario(base, seed=9).seed == 9
    assert mms_twin.load_scenario({"duration": 1.0}).name == "scenario"


def test_load_scenario_overrides_are_validated_like_the_file(tmp_path):
    path = _tiny(tmp_path)
    with pytest.raises(ScenarioError) as err:
        mms_twin.load_scenario(path, plant__geometry__circular_backlashh=1e-3)
    assert str(err.value).startswith(str(path)) and "plant.geometry.circular_backlashh" in str(err.value)
    with pytest.raises(ScenarioError, match=r"duration: must be > 0, got -1.0"):
        mms_twin.load_scenario(path, duration=-1.0)
    with pytest.raises(ScenarioError, match=r"duration\.x: duration is a value, not a table"):
        mms_twin.load_scenario(path, duration__x=1)
    with pytest.raises(ScenarioError, match="no such file"):
        mms_twin.load_scenario(tmp_path / "missing.toml")


class _HoldStill:
    """A controller object of one's own: a stiff PD on every motor towards the load reference."""

    name = "hold"
    signal_names = ("e",)

    def __init__(self, gain=2.0):
        self.gain = gain
        self.resets = 0

    def reset(self):
        self.resets += 1

    def step(self, measurement, reference):
        e = reference.angle - measurement.load_angle
        torque = np.full(mms_twin.N_MOTORS, self.gain * e * 100.0)
        return mms_twin.ControlOutput(motor_torque=torque, bias_torque=np.zeros(mms_twin.N_MOTORS),
                                      signals={"e": e})


def test_simulate_takes_a_controller_object(tmp_path):
    scenario = mms_twin.load_scenario(_tiny(tmp_path))
    ctrl = _HoldStill()
    result = mms_twin.simulate(scenario, ctrl)
    assert ctrl.resets == 1, "the loop resets the controller"
    assert result.summary["controller"] == "hold"
    e = result.trace.column("ctrl.e").to_numpy()
    torque = result.trace.column("motor1_torque").to_numpy()
    limit = scenario.plant.torque_limit
    np.testing.assert_array_equal(torque, np.clip(200.0 * e, -limit, limit))  # its torques were applied
    true_error = result.trace.column("reference").to_numpy() - result.trace.column("load_angle").to_numpy()
    np.testing.assert_allclose(e, true_error, atol=1e-4)  # it saw the (quantised) load encoder
    assert result.trace.num_rows == scenario.n_ticks


@dataclasses.dataclass(frozen=True)
class GainParams:
    """Params of :class:`_GainFactory`.

    Attributes
    ----------
    gain : float
        Torque per rad.
    """

    gain: float = 2.0


class _GainFactory:
    """A factory class with ``Params``, importable by module:qualname."""

    Params = GainParams
    calls: list = []

    def __new__(cls, *, design, control_period, rng, params):
        cls.calls.append((design, control_period, params))
        return _HoldStill(gain=params.gain)


def test_simulate_takes_a_factory_with_params_from_its_table(tmp_path):
    name = f"{__name__}:_GainFactory"
    scenario = mms_twin.load_scenario(_tiny(tmp_path), **{f"controllers.{name}.gain": 5.0})
    _GainFactory.calls.clear()
    result = mms_twin.simulate(scenario, _GainFactory)
    design, period, params = _GainFactory.calls[-1]
    assert isinstance(design, mms_twin.DesignModel) and period == scenario.control_period
    assert params == GainParams(gain=5.0)
    assert result.summary["controller"] == name  # re-runnable: the plugin name is recorded
    default = mms_twin.simulate(scenario.model_copy(update={"controllers": {}}), _GainFactory)
    assert _GainFactory.calls[-1][2] == GainParams()
    assert not result.trace.column("motor1_torque").equals(default.trace.column("motor1_torque"))


def test_a_local_factory_runs_with_its_params_defaults(tmp_path):
    seen = []

    def factory(*, design, control_period, rng, params):
        seen.append(params)
        return _HoldStill()

    result = mms_twin.simulate(mms_twin.load_scenario(_tiny(tmp_path)), factory)
    assert seen == [None] and result.termination == "completed"


def test_simulate_refuses_what_is_not_a_controller(tmp_path):
    scenario = mms_twin.load_scenario(_tiny(tmp_path))

    class NoStep:
        name = "x"
        signal_names = ()
        step = None

        def reset(self):
            pass

    with pytest.raises(ControllerError, match=r"does not satisfy mms_twin.Controller .*step"):
        mms_twin.simulate(scenario, NoStep())
    with pytest.raises(ControllerError, match="unknown controller 'lqr'"):
        mms_twin.simulate(scenario, "lqr")
    with pytest.raises(ControllerError, match="must be a name, an object"):
        mms_twin.simulate(scenario, 42)


def test_check_raises_with_the_result_when_the_envelope_is_left(tmp_path):
    # an envelope far inside what any controller reaches in 0.3 s
    scenario = mms_twin.load_scenario(_tiny(tmp_path), envelope__rho0=1e-6, envelope__rho_inf=1e-6)
    unchecked = mms_twin.simulate(scenario, "pid")
    assert unchecked.envelope_ok is False and unchecked.metrics["envelope_violation_fraction"] > 0
    with pytest.raises(mms_twin.CheckFailed, match="envelope violated") as err:
        mms_twin.simulate(scenario, "pid", check=True)
    assert err.value.result.trace.equals(unchecked.trace)
    loose = mms_twin.simulate(mms_twin.load_scenario(_tiny(tmp_path)), "pid", check=True)
    assert loose.envelope_ok and math.isfinite(loose.metrics["rms_error"])


def _readme_snippet() -> str:
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text.split("## Your own controller", 1)[1].split("\n## ", 1)[0]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


@pytest.mark.slow
def test_the_readme_example_runs_as_written(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = _readme_snippet()
    assert "mms_twin.simulate(" in code and len([ln for ln in code.splitlines() if ln.strip()]) <= 25
    (tmp_path / "scenarios").symlink_to(root / "scenarios")  # the README runs from the checkout
    env = {**os.environ, "PYTHONPATH": str(root / "src"), "RERUN_ANALYTICS": "0"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    termination, envelope_ok, rms, unit = proc.stdout.split()
    assert (termination, envelope_ok, unit) == ("completed", "True", "rad")
    out = tmp_path / "runs" / "my-pd"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "MyPD" and summary["sim_time_s"] == pytest.approx(2.0)
    assert float(rms) == pytest.approx(summary["metrics"]["steady_rms_error"], rel=1e-2)
    assert 0 < float(rms) < 2e-3, "a PD tracks the sine to within the free play"
    assert "ctrl.error" in pq.read_table(out / "trace.parquet").column_names
    assert (out / "recording.rrd").is_file()
