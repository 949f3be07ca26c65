"""Plugin controllers (docs/contracts.md, "Python"): ``module:attr`` in a scenario and on
``run``/``compare``, the ``mms_twin.controllers`` entry-point group, and the one open registry
the built-ins go through too. The example under ``examples/`` runs from another directory with
``PYTHONPATH``, as an outside user would; every failure is exit 2 with one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mms_twin.cli import main
from mms_twin.control import registry

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
PLUGIN = "pd_deadzone:DeadZonePD"

SCENARIO = """
name = "plug"
duration = {duration}
seed = 2
controller = "{controller}"
[plant]
kind = "{kind}"
[reference]
kind = "sine"
amplitude = 0.2
frequency = 1.0
[outputs]
recording = false
{extra}
"""


def _scenario(directory: Path, *, controller: str = "pid", kind: str = "lumped",
              duration: float = 0.3, extra: str = "", name: str = "plug") -> Path:
    path = directory / f"{name}.toml"
    path.write_text(SCENARIO.format(controller=controller, kind=kind, duration=duration, extra=extra))
    return path


def _env(*paths: Path) -> dict[str, str]:
    return {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg",
            "PYTHONPATH": os.pathsep.join([*map(str, paths), str(ROOT / "src")])}


def _cli(args, *, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mms_twin.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{stderr}"
    assert "Traceback" not in stderr
    return lines[0]


# --- the example, from outside ------------------------------------------------------------------


@pytest.mark.slow
def test_the_example_plugin_runs_and_compares_from_another_directory(tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    scenario = _scenario(work, kind="twin", duration=0.4)
    env = _env(EXAMPLES)

    proc = _cli(["run", scenario, "--controller", PLUGIN, "--out", "pd", "--quiet"], cwd=work, env=env)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((work / "pd" / "summary.json").read_text())
    assert summary["controller"] == PLUGIN and summary["scenario"]["controller"] == PLUGIN
    assert summary["termination"] == "completed"
    trace = pq.read_table(work / "pd" / "trace.parquet")
    assert {"ctrl.error", "ctrl.command", "ctrl.gap_target"} <= set(trace.column_names)
    # the dead-zone inverse asks for a pinion place in the gap of about ±alpha
    alpha = summary["design"]["backlash_half_width"]
    gap = trace.column("ctrl.gap_target").to_numpy()
    assert 0.5 * alpha < np.max(np.abs(gap)) < 1.5 * alpha
    assert summary["metrics"]["max_abs_error"] < 0.01, "it tracks the 0.2 rad sine"

    proc = _cli(["compare", scenario, "--controllers", f"pid,{PLUGIN}", "--out", "cmp", "--jobs", "1"],
                cwd=work, env=env)
    assert proc.returncode == 0, proc.stderr
    table = json.loads((work / "cmp" / "comparison.json").read_text())
    assert set(table) == {"pid", PLUGIN}
    assert PLUGIN in (work / "cmp" / "comparison.md").read_text()
    assert list((work / "cmp").glob("*.png")), "plots written"
    plugin_run = pq.read_table(work / "cmp" / PLUGIN / "trace.parquet")
    assert plugin_run.equals(trace), "compare runs the same closed loop as run"


def test_a_plugin_named_in_the_scenario_gets_its_table(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    table = f'[controllers."{PLUGIN}"]\nkp = 1500.0\ninner_stiffness = 3000.0\n'
    soft = _scenario(tmp_path, controller=PLUGIN, extra=table, name="soft")
    stock = _scenario(tmp_path, controller=PLUGIN, name="stock")
    assert main(["run", str(soft), "--out", str(tmp_path / "soft"), "--quiet"]) == 0
    assert main(["run", str(stock), "--out", str(tmp_path / "stock"), "--quiet"]) == 0
    s = json.loads((tmp_path / "soft" / "summary.json").read_text())
    params = s["scenario"]["controllers"][PLUGIN]
    assert params["kp"] == 1500.0 and params["inner_stiffness"] == 3000.0 and params["kd"] == 150.0
    a = pq.read_table(tmp_path / "soft" / "trace.parquet").column("ctrl.command").to_numpy()
    b = pq.read_table(tmp_path / "stock" / "trace.parquet").column("ctrl.command").to_numpy()
    assert not np.array_equal(a, b), "the table reached the factory"
    # the recorded summary re-runs it bit for bit
    assert main(["run", str(tmp_path / "soft" / "summary.json"), "--out", str(tmp_path / "again"),
                 "--quiet"]) == 0
    assert pq.read_table(tmp_path / "again" / "trace.parquet").equals(
        pq.read_table(tmp_path / "soft" / "trace.parquet"))


@pytest.mark.slow
def test_an_installed_entry_point_is_a_controller_name(tmp_path):
    site = tmp_path / "site"
    dist = site / "my_pd-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-pd\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{registry.ENTRY_POINT_GROUP}]\nmy-pd = {PLUGIN}\n")
    scenario = _scenario(tmp_path)
    proc = _cli(["run", scenario, "--controller", "my-pd", "--out", "ep", "--quiet"], cwd=tmp_path,
                env=_env(site, EXAMPLES))
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "ep" / "summary.json").read_text())["controller"] == "my-pd"
    proc = _cli(["run", scenario, "--controller", "their-pd", "--out", "x"], cwd=tmp_path,
                env=_env(site, EXAMPLES))
    assert proc.returncode == 2 and "my-pd" in _one_line(proc.stderr), "the unknown-name line lists it"


# --- the one registry -----------------------------------------------------------------------------


def test_the_built_ins_go_through_the_open_registry():
    for name in registry.CONTROLLER_NAMES:
        entry = registry.resolve(name)
        assert ":" in entry.target and entry.target.startswith("mms_twin.control.")
        assert entry.params_type is registry.params_type(name) and entry.params_type is not None
        module, attr = entry.target.split(":")
        assert registry.resolve(entry.target).factory is entry.factory, "the same as by module:attr"
    source = (ROOT / "src" / "mms_twin" / "control" / "registry.py").read_text()
    assert 'name == "pid"' not in source and "_PARAMS_TYPES" not in source


def test_register_controller_adds_a_name_and_refuses_a_conflict(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    # registrations are process-wide: keep this one out of the other tests
    monkeypatch.setattr(registry, "_registered", dict(registry._registered))
    monkeypatch.setattr(registry, "_resolved", dict(registry._resolved))
    registry.register_controller("pd-example-test", PLUGIN)
    assert "pd-example-test" in registry.available_controllers()
    assert registry.resolve("pd-example-test").params_type.__name__ == "PDParams"
    registry.register_controller("pd-example-test", PLUGIN)  # the same again is fine
    with pytest.raises(registry.ControllerError, match="already registered"):
        registry.register_controller("pd-example-test", "pd_deadzone:PDParams")
    with pytest.raises(registry.ControllerError, match="contain no ':'"):
        registry.register_controller("a:b", PLUGIN)


# --- negative cases: exit 2, one line, no traceback -------------------------------------------


BROKEN = {
    "syntax": ("def broken(:\n", "SyntaxError"),
    "raises": ("raise ImportError('needs torch')\n", "ImportError: needs torch"),
    "missing_dep": ("import no_such_dependency_xyz\n", "No module named 'no_such_dependency_xyz'"),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_a_module_that_will_not_import_is_exit_2_in_one_line(case, tmp_path, monkeypatch, capsys):
    module = f"broken_plugin_{case}"
    (tmp_path / f"{module}.py").write_text(BROKEN[case][0])
    monkeypatch.syspath_prepend(str(tmp_path))
    scenario = _scenario(tmp_path)
    assert main(["run", str(scenario), "--controller", f"{module}:Thing", "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--controller" in line and module in line and BROKEN[case][1] in line
    assert not (tmp_path / "o" / "summary.json").exists()


def test_a_missing_class_or_a_non_controller_is_exit_2(tmp_path, monkeypatch, capsys):
    (tmp_path / "half_plugin.py").write_text(textwrap.dedent("""
        class NoStep:
            name = "nostep"
            signal_names = ()
            def __init__(self, **kwargs):
                pass
            def reset(self):
                pass

        def wrong_signature(design):
            return None

        NOT_CALLABLE = 3
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    scenario = _scenario(tmp_path)
    cases = {
        "half_plugin:Missing": "has no attribute 'Missing'",
        "half_plugin:NOT_CALLABLE": "not a callable factory",
        "half_plugin:NoStep": "does not satisfy mms_twin.Controller (missing or not callable: step)",
        "half_plugin:wrong_signature": "failed: TypeError",
        "half_plugin": "unknown controller 'half_plugin'",
    }
    for name, reason in cases.items():
        assert main(["run", str(scenario), "--controller", name, "--out", str(tmp_path / "o")]) == 2, name
        line = _one_line(capsys.readouterr().err)
        assert reason in line and name in line, line
    # compare names the bad one too, before running anything
    assert main(["compare", str(scenario), "--controllers", "pid,half_plugin:Missing",
                 "--out", str(tmp_path / "c")]) == 2
    assert "half_plugin:Missing" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "c" / "pid").exists()


WRONG_PARAMS = {
    "unknown_key": ("kpp = 1.0", f"controllers.{PLUGIN}.kpp: unknown key"),
    "bad_type": ('kp = "stiff"', f"controllers.{PLUGIN}.kp: expected a number, got the string 'stiff'"),
    "range": ("kp = -1.0", "kp must be > 0, got -1.0"),
}


@pytest.mark.parametrize("case", list(WRONG_PARAMS))
def test_a_plugin_with_wrong_parameters_is_exit_2_naming_the_field(case, tmp_path, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    line_in_table, expected = WRONG_PARAMS[case]
    scenario = _scenario(tmp_path, controller=PLUGIN,
                         extra=f'[controllers."{PLUGIN}"]\n{line_in_table}\n')
    assert main(["run", str(scenario), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"mms-twin: error: {scenario}: ") and expected in line, line
    # the Python way in says the same
    with pytest.raises(registry.ControllerError, match="kp"):
        registry.resolve_params(PLUGIN, {"kpp": 1.0} if case == "unknown_key" else {"kp": "stiff"}
                                if case == "bad_type" else {"kp": -1.0})


def test_a_factory_without_params_refuses_a_table(tmp_path, monkeypatch, capsys):
    (tmp_path / "plain_plugin.py").write_text(textwrap.dedent("""
        import numpy as np
        from mms_twin import ControlOutput, N_MOTORS

        class Zero:
            name = "zero"
            signal_names = ()
            def reset(self):
                pass
            def step(self, measurement, reference):
                return ControlOutput(np.zeros(N_MOTORS), np.zeros(N_MOTORS), {})

        def make(*, design, control_period, rng, params):
            assert params is None
            return Zero()
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    ok = _scenario(tmp_path, controller="plain_plugin:make", name="ok")
    assert main(["run", str(ok), "--out", str(tmp_path / "ok"), "--quiet"]) == 0
    torque = pq.read_table(tmp_path / "ok" / "trace.parquet").column("motor1_torque").to_numpy()
    assert np.all(torque == 0.0)
    bad = _scenario(tmp_path, controller="plain_plugin:make", name="bad",
                    extra='[controllers."plain_plugin:make"]\nkp = 1.0\n')
    assert main(["run", str(bad), "--out", str(tmp_path / "bad")]) == 2
    assert "takes no parameters" in _one_line(capsys.readouterr().err)
