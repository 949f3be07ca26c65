"""Result integrity (issue 11): nothing lost, nothing silent.

One test (at least) per defect class of the issue, each failing on the code before it: a run owns
its output folder; metrics over no data are null; validation covers the whole input space; one
exit-code policy, driven path by path; sinks never hold a run hostage; a short soak. Runs are tiny
(≤ 0.5 s simulated, mostly the lumped plant) and go through :func:`mms_twin.cli.main` in-process.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mms_twin.cli import main
from mms_twin.exit_codes import ExitCode
from mms_twin.io.run_dir import OutputDirError, claim_output_dir
from mms_twin.plant.base import PlantDivergedError
from mms_twin.run.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}


def write_scenario(directory: Path, name: str = "tiny", *, duration: float = 0.3, plant: str = "lumped",
                   controller: str = "proposed", recording: bool = False, trace: bool = True,
                   extra: str = "", reference: str = 'kind = "sine"\namplitude = 0.2\nfrequency = 1.0\n') -> Path:
    text = (
        f'name = "{name}"\nduration = {duration}\nseed = 3\ncontroller = "{controller}"\n{extra}\n'
        f'[plant]\nkind = "{plant}"\n[reference]\n{reference}'
        f"[outputs]\nrecording = {str(recording).lower()}\ntrace = {str(trace).lower()}\n"
    )
    path = directory / f"{name}.toml"
    path.write_text(text)
    return path


def cli(*argv: str | Path) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{stderr}"
    assert "Traceback" not in stderr
    return lines[0]


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def hidden_leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail the test if a run gets as far as its first tick."""
    def refuse(*args, **kwargs):
        raise AssertionError("the run simulated although its output folder was unusable")

    monkeypatch.setattr("mms_twin.run.runner.run_loop", refuse)


# --- a run owns its output folder ----------------------------------------------------------------


def test_an_earlier_run_is_refused_without_force_and_replaced_whole_with_it(tmp_path):
    out = tmp_path / "out"
    first = write_scenario(tmp_path, "first", recording=True)
    assert cli("run", first, "--out", out, "--quiet")[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert "recording.rrd" in before

    second = write_scenario(tmp_path, "second", controller="pid", recording=False, trace=False)
    code, _, stderr = cli("run", second, "--out", out, "--quiet")
    assert code == 2
    line = one_line(stderr)
    assert str(out) in line and "--force" in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before, "the earlier run is untouched"

    code, _, _ = cli("run", second, "--out", out, "--quiet", "--force")
    assert code == 0
    # nothing of the earlier run survives: no trace, no recording next to the new summary
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert summary(out)["controller"] == "pid"
    assert hidden_leftovers(tmp_path) == []


def test_a_run_that_fails_half_way_leaves_the_earlier_run_whole(tmp_path, monkeypatch):
    out = tmp_path / "out"
    path = write_scenario(tmp_path, recording=True)
    assert cli("run", path, "--out", out, "--quiet")[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # stopped between the trace and the summary

    monkeypatch.setattr("mms_twin.io.results.write_json", killed)
    monkeypatch.setattr("mms_twin.run.runner.write_json", killed)
    monkeypatch.setattr("mms_twin.run.runner.write_trace",
                        lambda path, trace: (Path(path).write_bytes(b"x"), killed()))
    code, _, stderr = cli("run", path, "--out", out, "--quiet", "--force")
    assert code == ExitCode.INTERRUPTED
    assert "nothing of this run was written" in one_line(stderr)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert hidden_leftovers(tmp_path) == [], "no staging folder or lock is left behind"


def test_two_runs_into_one_folder_never_mix(tmp_path, no_simulation):
    out = tmp_path / "out"
    path = write_scenario(tmp_path)
    with claim_output_dir(out) as staging:  # a first run, still writing
        assert staging.parent == out.parent and staging.name.startswith(".out.")
        code, _, stderr = cli("run", path, "--out", out, "--quiet")
        assert code == 2
        line = one_line(stderr)
        assert f"pid {os.getpid()}" in line and "another run" in line
        (staging / "summary.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert hidden_leftovers(tmp_path) == []


def test_a_lock_whose_run_is_gone_is_taken_over(tmp_path):
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(proc.stdout)
    (tmp_path / ".out.lock").write_text(f"{dead}\n")
    with claim_output_dir(tmp_path / "out") as staging:
        (staging / "summary.json").write_text("{}")
    assert (tmp_path / "out" / "summary.json").is_file()


@pytest.mark.parametrize("kind", ["parent_is_a_file", "target_is_a_file", "foreign_folder"])
def test_an_unusable_out_fails_before_the_first_tick(kind, tmp_path, no_simulation):
    path = write_scenario(tmp_path)
    if kind == "parent_is_a_file":
        (tmp_path / "f").write_text("x")
        out = tmp_path / "f" / "out"
    elif kind == "target_is_a_file":
        out = tmp_path / "out"
        out.write_text("x")
    else:  # a folder of the user's own files is never replaced, not even with --force
        out = tmp_path / "mine"
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
    code, _, stderr = cli("run", path, "--out", out, "--quiet", "--force")
    assert code == 2
    assert "--out" in one_line(stderr)
    if kind == "foreign_folder":
        assert (out / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("name", ["../../../../tmp/escape", "/tmp/escape", ".hidden", "a/b", "a\\b", ""])
def test_a_scenario_name_never_leaves_the_output_root(name, tmp_path, monkeypatch, no_simulation):
    monkeypatch.setenv("MMS_TWIN_RUNS", str(tmp_path / "runs"))
    path = tmp_path / "x.toml"
    path.write_text(f"name = {json.dumps(name)}\nduration = 0.3\n[plant]\nkind = \"lumped\"\n")
    code, _, stderr = cli("run", path, "--quiet")
    assert code == 2
    assert "name" in one_line(stderr)
    assert not (tmp_path / "runs").exists()


# --- metrics say when they have no data ----------------------------------------------------------


class _DivergesAtOnce:
    """Wraps a plant so that its first step diverges: a run with 0 rows."""

    def __init__(self, plant):
        self._plant = plant

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def step(self, *args, **kwargs):
        raise PlantDivergedError("teeth through each other", time=0.0, where="motor2 mesh")


def test_a_run_that_diverges_at_t0_reports_null_metrics_not_zero(tmp_path, monkeypatch):
    from mms_twin.run import runner

    make = runner.make_plant
    monkeypatch.setattr(runner, "make_plant", lambda scenario: _DivergesAtOnce(make(scenario)))
    path = write_scenario(tmp_path)
    code, stdout, _ = cli("run", path, "--out", tmp_path / "out", "--quiet")
    assert code == ExitCode.DIVERGED
    s = summary(tmp_path / "out")
    assert s["termination"] == "diverged" and s["sim_time_s"] == 0
    for key in ("rms_error", "max_abs_error", "iae", "steady_rms_error", "envelope_violation_fraction",
                "reversal_peak_error", "control_energy"):
        assert s["metrics"][key] is None, key
    assert pq.read_table(tmp_path / "out" / "trace.parquet").num_rows == 0
    assert "RMS e – mrad" in stdout and "envelope not judged" in stdout  # no number from no data


def test_a_bound_over_no_data_fails_the_check_and_says_why(tmp_path):
    # 0.2 s of a 1 Hz sine: the reference velocity never reverses (its reversal is at 0.25 s)
    path = write_scenario(tmp_path, duration=0.2, extra="[check]\nmax_reversal_peak_error = 1.0\n"
                          "[envelope]\nrho0 = 10.0\nrho_inf = 10.0\n")
    code, stdout, _ = cli("run", path, "--out", tmp_path / "checked", "--quiet", "--check")
    assert code == ExitCode.CHECK_FAILED
    check = summary(tmp_path / "checked")["bound_checks"]["reversal_peak_error"]
    assert check["ok"] is False and check["value"] is None and "no reversal" in check["reason"]
    assert "FAILED, no data (no reversal" in stdout
    # the same bound over data passes
    path = write_scenario(tmp_path, "longer", duration=0.4, extra="[check]\nmax_reversal_peak_error = 1.0\n"
                          "[envelope]\nrho0 = 10.0\nrho_inf = 10.0\n")
    assert cli("run", path, "--out", tmp_path / "data", "--quiet", "--check")[0] == 0


def test_an_interrupted_run_does_not_judge_its_envelope(tmp_path, monkeypatch):
    from mms_twin.run import runner

    make = runner.make_plant

    class Interrupted(_DivergesAtOnce):
        calls = 0

        def step(self, *args, **kwargs):
            Interrupted.calls += 1
            if Interrupted.calls > 50:
                raise KeyboardInterrupt
            return self._plant.step(*args, **kwargs)

    monkeypatch.setattr(runner, "make_plant", lambda scenario: Interrupted(make(scenario)))
    path = write_scenario(tmp_path)
    code, stdout, stderr = cli("run", path, "--out", tmp_path / "out", "--quiet")
    assert code == ExitCode.INTERRUPTED
    assert "VIOLATED" not in stdout and "envelope not judged (run interrupted)" in stdout
    s = summary(tmp_path / "out")
    assert s["termination"] == "interrupted" and "SIGINT" in s["message"]
    assert len(pq.read_table(tmp_path / "out" / "trace.parquet")) == 50


def test_compare_marks_a_diverged_run_in_its_table(tmp_path):
    path = write_scenario(tmp_path, "div", plant="twin", duration=0.2,
                          extra="[plant]\n" if False else "")
    text = path.read_text().replace('kind = "twin"\n', 'kind = "twin"\npenetration_limit = 1e-9\n')
    path.write_text(text)
    code, stdout, _ = cli("compare", path, "--controllers", "pid", "--out", tmp_path / "cmp", "--jobs", "1")
    assert code == ExitCode.DIVERGED
    table = (tmp_path / "cmp" / "comparison.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| `pid`"))
    assert "**DIVERGED**" in row and "t = " in row
    assert "**DIVERGED**" in stdout


def test_compare_marks_an_errored_run_and_keeps_the_others(tmp_path, monkeypatch):
    from mms_twin.run import runner as runner_module

    real = runner_module.run_scenario

    def flaky(scenario, **kwargs):
        if scenario.controller == "pid":
            raise RuntimeError("boom in the worker")
        return real(scenario, **kwargs)

    monkeypatch.setattr(runner_module, "run_scenario", flaky)  # imported by each run
    path = write_scenario(tmp_path, duration=0.2)
    code, _, _ = cli("compare", path, "--controllers", "pid,proposed", "--out", tmp_path / "cmp", "--jobs", "1")
    assert code == ExitCode.INTERNAL
    table = (tmp_path / "cmp" / "comparison.md").read_text()
    assert "`pid` **ERRORED** (RuntimeError: boom in the worker)" in table
    proposed = next(line for line in table.splitlines() if line.startswith("| `proposed`"))
    assert "**" not in proposed and "–" not in proposed.split("|")[2]
    assert (tmp_path / "cmp" / "proposed" / "summary.json").is_file()


# --- validation covers the whole input space ------------------------------------------------------

_NON_FINITE = {
    "plant.torque_limit": "[plant]\ntorque_limit = inf\n",
    "envelope.rho0": "[envelope]\nrho0 = inf\n",
    "outputs.display_rate": "[outputs]\ndisplay_rate = inf\n",
    "check.steady_start": "[check]\nsteady_start = inf\n",
    "faults[0].start": '[[faults]]\nkind = "load_torque"\nstart = nan\ntorque = 1.0\n',
    "controllers.proposed.chd.epsilon": "[controllers.proposed.chd]\nepsilon = inf\n",
    "duration": "duration = inf\n",
    "control_period": "control_period = inf\n",
    "reference.amplitude": '[reference]\nkind = "sine"\namplitude = -inf\n',
}
_TOO_BIG = {
    "duration": "duration = 1e7\n",
    "plant.geometry.n_profile_points": "[plant.geometry]\nn_profile_points = 100000\n",
    "plant.geometry.load_teeth": "[plant.geometry]\nload_teeth = 100000000\n",
    "control_period": "control_period = 1.0\n",  # 2000 physics steps per tick
    "plant.geometry.pinion_teeth": "[plant.geometry]\npinion_teeth = 1000000\n",
    "controllers.proposed.wesn_load.n_reservoir": "[controllers.proposed.wesn_load]\nn_reservoir = 1000000000\n",
    "controllers.proposed.chd.n_substeps": "[controllers.proposed.chd]\nn_substeps = 1000000000\n",
    "reference.amplitudes": '[reference]\nkind = "multisine"\namplitudes = [' + ", ".join(["0.001"] * 1001)
    + "]\nfrequencies = [" + ", ".join(["0.1"] * 1001) + "]\n",
    "controllers.proposed.wesn_load.learning_rate": "[controllers.proposed.wesn_load]\nlearning_rate = 1e7\n",
}
_WRONG_TYPE = {
    "reference.frequency": '[reference]\nkind = "sine"\nfrequency = "0.125"\n',
    "plant.geometry.load_teeth": "[plant.geometry]\nload_teeth = 100.0\n",
    "seed": "seed = true\n",
    "controller": "controller = 3\n",
    "plant.geometry.contact_solimp": "[plant.geometry]\ncontact_solimp = [0.9, 0.95]\n",
    "description": "description = 1979-05-27\n",
}


def _bad(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\n' + body)
    return path


@pytest.mark.parametrize(("field", "body"), [*_NON_FINITE.items(), *_TOO_BIG.items(), *_WRONG_TYPE.items()],
                         ids=[*(f"nonfinite-{k}" for k in _NON_FINITE), *(f"big-{k}" for k in _TOO_BIG),
                              *(f"type-{k}" for k in _WRONG_TYPE)])
def test_validate_refuses_what_run_cannot_run_with_one_line_naming_the_field(field, body, tmp_path):
    path = _bad(tmp_path, body)
    for command in (["validate", path], ["run", path, "--out", tmp_path / "out", "--quiet"]):
        code, _, stderr = cli(*command)
        assert code == 2, command
        line = one_line(stderr)
        assert f"{path}: {field}:" in line, line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("body", "expected"), [
    ("[plant]\nload_inertia = 2.0\n", "plant.load_inertia: unknown key; did you mean plant.geometry.load_inertia?"),
    ('[reference]\nkind = "sinus"\n', "reference: unknown kind 'sinus'; expected one of sine, multisine"),
    ('[reference]\nkind = "sine"\nfrequency = -1.0\n', "reference.frequency: must be > 0, got -1.0"),
    ('[reference]\nkind = "sine"\nfrequncy = 1.0\n', "did you mean reference.frequency?"),
    ("[controllers.proposed.chd]\nepsilon = 0.0\n", "controllers.proposed.chd.epsilon: must be > 0, got 0.0"),
])
def test_error_lines_speak_the_files_language(body, expected, tmp_path):
    path = _bad(tmp_path, body)
    code, _, stderr = cli("validate", path)
    assert code == 2
    line = one_line(stderr)
    assert expected in line, line
    for leak in ("Input tag", "Input should", "pydantic", "docs/scenarios.md"):
        assert leak not in line
    if "unknown key" in line:
        assert "mms-twin validate --reference" in line


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.stem)
def test_every_resolved_scenario_round_trips_through_strict_json(path):
    scenario = load_scenario(path)
    text = json.dumps(scenario.resolved(), allow_nan=False)
    again = parse_scenario(json.loads(text), source="summary.json")
    assert again.resolved() == scenario.resolved()
    # and once resolved, a fixed point: the same object again
    assert parse_scenario(json.loads(json.dumps(again.resolved(), allow_nan=False))) == again


# --- one exit-code policy ------------------------------------------------------------------------


def test_exit_codes_have_one_source():
    from mms_twin import cli as cli_module
    from mms_twin.run import runner

    assert [int(c) for c in ExitCode] == [0, 1, 2, 3, 4, 130, 143]
    assert not hasattr(runner, "EXIT_OK"), "the runner uses ExitCode, not its own constants"
    assert cli_module.EXIT_DIVERGED is ExitCode.DIVERGED
    contracts = (ROOT / "docs" / "contracts.md").read_text()
    for code in ExitCode:
        assert f"| {int(code)} |" in contracts or f"{int(code)}," in contracts, code


@pytest.mark.parametrize("case", ["binary_file", "folder", "summary_scenario_not_a_table", "summary_not_a_table",
                                  "connect_not_a_url", "empty_controller", "render_width", "compare_out_is_a_file",
                                  "seeds_zero"])
def test_bad_input_and_environment_exit_2_with_one_line(case, tmp_path, no_simulation):
    path = write_scenario(tmp_path)
    argv: list = ["run", path, "--out", tmp_path / "out", "--quiet"]
    named = str(path)
    if case == "binary_file":
        bad = tmp_path / "bin.toml"
        bad.write_bytes(b"\xff\xfe\x00\x81binary")
        argv[1], named = bad, "not a text file"
    elif case == "folder":
        argv[1], named = tmp_path, "is a folder"
    elif case == "summary_scenario_not_a_table":
        bad = tmp_path / "summary.json"
        bad.write_text('{"scenario": [1, 2]}')
        argv[1], named = bad, "scenario: expected a table"
    elif case == "summary_not_a_table":
        bad = tmp_path / "summary.json"
        bad.write_text("[1, 2]")
        argv[1], named = bad, "summary.json"
    elif case == "connect_not_a_url":
        argv += ["--connect", "notaurl"]
        named = "--connect"
    elif case == "empty_controller":
        argv += ["--controller", ""]
        named = "--controller"
    elif case == "render_width":
        argv, named = ["model", "render", "--width", "-1", "--out", tmp_path / "x.png"], "--width"
    elif case == "compare_out_is_a_file":
        (tmp_path / "file").write_text("x")
        argv, named = ["compare", path, "--controllers", "pid", "--out", tmp_path / "file"], "--out"
    elif case == "seeds_zero":
        argv, named = ["compare", path, "--seeds", "0"], "--seeds"
    code, stdout, stderr = cli(*argv)
    assert code == 2
    assert named in one_line(stderr)
    if case == "seeds_zero":
        assert stdout == "", "arguments are checked before anything is printed"


@pytest.mark.slow
def test_an_unreachable_scheduler_is_exit_2_with_one_line(tmp_path):
    path = write_scenario(tmp_path, duration=0.2)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed once the block ends: nobody listens there
    code, _, stderr = cli("compare", path, "--controllers", "pid", "--out", tmp_path / "cmp",
                          "--scheduler", f"tcp://127.0.0.1:{port}")
    assert code == 2
    assert "--scheduler" in one_line(stderr)
    assert not (tmp_path / "cmp").exists()


def test_an_unexpected_exception_is_one_line_and_exit_4_traceback_only_with_debug(tmp_path, monkeypatch):
    def bug(*args, **kwargs):
        raise ZeroDivisionError("a bug in the code")

    monkeypatch.setattr("mms_twin.run.runner.compute_metrics", bug)
    path = write_scenario(tmp_path)
    code, _, stderr = cli("run", path, "--out", tmp_path / "out", "--quiet")
    assert code == ExitCode.INTERNAL == 4
    line = one_line(stderr)
    assert "internal error, please report it" in line and "ZeroDivisionError" in line and "--debug" in line
    assert not (tmp_path / "out").exists() and hidden_leftovers(tmp_path) == []

    code, _, stderr = cli("run", path, "--out", tmp_path / "out", "--quiet", "--debug")
    assert code == 4
    assert "Traceback" in stderr and "ZeroDivisionError: a bug in the code" in stderr


def test_ctrl_c_during_start_up_is_130_with_one_line(tmp_path, monkeypatch):
    def interrupted(scenario):
        raise KeyboardInterrupt

    monkeypatch.setattr("mms_twin.run.runner.make_plant", interrupted)
    path = write_scenario(tmp_path)
    code, _, stderr = cli("run", path, "--out", tmp_path / "out", "--quiet")
    assert code == 130
    assert "SIGINT" in one_line(stderr)
    assert not (tmp_path / "out").exists() and hidden_leftovers(tmp_path) == []


def test_sigterm_in_the_loop_is_143_and_keeps_partial_results_like_sigint(tmp_path, monkeypatch):
    from mms_twin.run import runner

    make = runner.make_plant

    class Killed(_DivergesAtOnce):
        calls = 0

        def step(self, *args, **kwargs):
            Killed.calls += 1
            if Killed.calls == 40:
                os.kill(os.getpid(), signal.SIGTERM)  # as `kill PID` would
            return self._plant.step(*args, **kwargs)

    monkeypatch.setattr(runner, "make_plant", lambda scenario: Killed(make(scenario)))
    before = signal.getsignal(signal.SIGTERM)
    path = write_scenario(tmp_path, recording=True)
    code, _, stderr = cli("run", path, "--out", tmp_path / "out", "--quiet")
    assert signal.getsignal(signal.SIGTERM) is before, "main restores the handler"
    assert code == ExitCode.TERMINATED == 143
    s = summary(tmp_path / "out")
    assert s["termination"] == "interrupted" and "SIGTERM" in s["message"]
    assert pq.read_table(tmp_path / "out" / "trace.parquet").num_rows == 39
    assert (tmp_path / "out" / "recording.rrd").is_file()
    assert hidden_leftovers(tmp_path / "out") == [] and hidden_leftovers(tmp_path) == []


@pytest.mark.slow
def test_sigterm_to_the_console_script_gives_143_and_the_partial_files(tmp_path):
    path = write_scenario(tmp_path, duration=300.0, recording=True)
    out = tmp_path / "out"
    first_tick = tmp_path / "first_tick.json"
    proc = subprocess.Popen([sys.executable, "-m", "mms_twin.cli", "run", str(path), "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            env={**ENV, "MMS_TWIN_FIRST_TICK_FILE": str(first_tick)})
    try:
        # the run writes this file once its first tick is done: from then on the loop is running
        # (a file-only recording is written after the loop, so its file cannot tell)
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if first_tick.is_file():
                break
            time.sleep(0.05)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    s = summary(out)
    assert s["termination"] == "interrupted" and "SIGTERM" in s["message"]
    assert 0 < s["sim_time_s"] < 300
    assert "Traceback" not in stderr
    assert (out / "recording.rrd").is_file(), "the partial recording is kept, under its real name"
    assert hidden_leftovers(out) == [] and hidden_leftovers(tmp_path) == []


def test_every_exit_path_is_driven():
    """The tests above reach each code; this keeps the list honest when a code is added."""
    driven = {
        ExitCode.OK: "test_an_earlier_run_is_refused_without_force_and_replaced_whole_with_it",
        ExitCode.CHECK_FAILED: "test_a_bound_over_no_data_fails_the_check_and_says_why",
        ExitCode.INVALID: "test_bad_input_and_environment_exit_2_with_one_line",
        ExitCode.DIVERGED: "test_a_run_that_diverges_at_t0_reports_null_metrics_not_zero",
        ExitCode.INTERNAL: "test_an_unexpected_exception_is_one_line_and_exit_4_traceback_only_with_debug",
        ExitCode.INTERRUPTED: "test_ctrl_c_during_start_up_is_130_with_one_line",
        ExitCode.TERMINATED: "test_sigterm_in_the_loop_is_143_and_keeps_partial_results_like_sigint",
    }
    assert set(driven) == set(ExitCode)
    assert all(name in globals() for name in driven.values())


# --- sinks never hold a run hostage ---------------------------------------------------------------


class _FailingSink:
    """Stands in for RerunSink: fails in the constructor or at chunk ``fail_at``."""

    fail_at: int | None = None
    instances: list = []

    def __init__(self, **kwargs):
        if self.fail_at is None:
            raise RuntimeError("Rerun API error: no space left on device")
        self.chunks = 0
        self.aborted = False
        self.stream_error = None
        _FailingSink.instances.append(self)

    def send_chunk(self, columns):
        self.chunks += 1
        if self.chunks >= self.fail_at:
            raise OSError(28, "No space left on device")

    def abort(self):
        self.aborted = True

    def close(self):
        raise AssertionError("a failed sink is not closed again")


@pytest.mark.parametrize("fail_at", [None, 2], ids=["at_start", "mid_run"])
def test_a_failing_recording_never_stops_the_run_and_loses_no_result(fail_at, tmp_path, monkeypatch):
    import mms_twin.io.rerun_sink as rerun_sink

    import mms_twin.run.runner as runner

    monkeypatch.setattr(rerun_sink, "RerunSink", type("Sink", (_FailingSink,), {"fail_at": fail_at}))
    monkeypatch.setattr(runner, "RECORD_BLOCK_TICKS", 2000)  # a file gets 10 s blocks: fail mid-run
    path = write_scenario(tmp_path, duration=4.5, recording=True)  # chunks end at 2, 4 and 4.5 s
    code, _, stderr = cli("run", path, "--out", tmp_path / "out", "--quiet")
    out = tmp_path / "out"
    assert code == ExitCode.INVALID  # results complete, recording failed (docs/contracts.md)
    line = one_line(stderr)
    assert "recording.rrd" in line and ("no space left on device" in line.lower())
    s = summary(out)
    assert s["termination"] == "completed" and s["sim_time_s"] == pytest.approx(4.5)
    assert s["files"]["recording"] is None and not (out / "recording.rrd").exists()
    assert s["sink_errors"] and s["sink_errors"][0]["sink"] == "recording.rrd"
    assert s["sink_errors"][0]["when"] == ("at start" if fail_at is None else "at t = 4.000 s")
    assert pq.read_table(out / "trace.parquet").num_rows == 4500, "every tick is kept"
    if fail_at is not None:
        assert _FailingSink.instances[-1].aborted, "the failed sink was closed and its partial file dropped"


def test_an_unreachable_viewer_is_given_up_at_start_and_the_file_still_written(tmp_path):
    from mms_twin.io import rerun_sink

    assert rerun_sink.CONNECT_TIMEOUT <= 2.0 and rerun_sink.FLUSH_TIMEOUT <= 2.0
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = write_scenario(tmp_path, recording=True)
    code, _, stderr = cli("run", path, "--out", tmp_path / "out", "--quiet",
                          "--connect", f"rerun+http://127.0.0.1:{port}/proxy")
    assert code == ExitCode.INVALID
    line = one_line(stderr)
    assert "live stream" in line and "unreachable" in line and "at start" in line
    s = summary(tmp_path / "out")
    assert s["termination"] == "completed" and s["files"]["recording"] == "recording.rrd"
    assert (tmp_path / "out" / "recording.rrd").stat().st_size > 0
    assert s["sink_errors"][0]["sink"] == "live stream"


# --- the soak, short form ---------------------------------------------------------------------------


def test_soak_short_form_memory_flat_weights_bounded_no_sample_lost(tmp_path):
    """In a process of its own: the claim is about the loop, and inside the test process the RSS
    also moves with whatever earlier tests left running (Rerun's threads, pools), which put a
    1 MiB limit within noise of a ~500 MiB process."""
    import pickle

    out = tmp_path / "report.pickle"
    code = ("import pickle, sys; from mms_twin.run.soak import soak; "
            f"report = soak(seconds=8.0, scenario_path={str(ROOT / 'scenarios' / 'paper_sine.toml')!r}); "
            f"pickle.dump(report, open({str(out)!r}, 'wb'))")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "RERUN_ANALYTICS": "0"}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    report = pickle.loads(out.read_bytes())
    assert report.ticks == report.expected_ticks == 8000
    assert report.grid_ok and report.finite_ok
    assert report.rss_growth_limit <= 1024 * 1024
    assert report.wesn_norm_max, "proposed logs its WESN weight norms"
    for key, value in report.wesn_norm_max.items():
        assert 0 < value <= report.wesn_norm_bound[key] < math.inf, key
    assert len(report.rss_samples) == 4
    assert report.memory_flat, report.summary()


def test_a_viewer_that_goes_away_mid_run_costs_the_file_nothing(tmp_path):
    from mms_twin.io.rerun_sink import RerunSink
    from mms_twin.io.trace import standard_columns

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen(
        [sys.executable, "-c", "import rerun as rr, time; r = rr.RecordingStream('viewer'); "
         f"print(r.serve_relay(grpc_port={port}), flush=True); time.sleep(600)"],
        stdout=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        url = server.stdout.readline().strip()
        sink = RerunSink(recording_path=tmp_path / "recording.rrd", connect_url=url, backlash_half_width=1e-3)
        assert sink.stream_error is None, "reachable at start"

        def chunk(k: int) -> dict:
            n = 200
            cols = {name: np.zeros(n) for name in standard_columns([])}
            cols["time"] = (np.arange(n) + k * n) * 1e-3
            return cols

        sink.send_chunk(chunk(0))
        time.sleep(0.3)
    finally:
        server.kill()
        server.wait()
    for k in range(1, 6):
        sink.send_chunk(chunk(k))  # never raises: the viewer's loss shows at close
    path = sink.close()
    assert sink.stream_error and "127.0.0.1" in sink.stream_error
    # the file holds every tick sent, before and after the viewer went away
    proc = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(path)],
                          capture_output=True, text=True, env=ENV, timeout=120)
    assert proc.returncode == 0, proc.stderr
    from rerun.chunk import RrdReader

    rows = sum(chunk.to_record_batch().num_rows for chunk in RrdReader(str(path)).store().stream()
               if chunk.entity_path == "/error" and not chunk.is_static)
    assert rows == 1200


def test_waiting_for_a_spawned_viewer_gives_up_and_sees_one_that_listens():
    from mms_twin.io.rerun_viewer import wait_for_port

    with socket.socket() as listening:
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        port = listening.getsockname()[1]
        assert wait_for_port(port, timeout=1.0)
    assert not wait_for_port(port, timeout=0.3)  # closed now: given up after the timeout


@pytest.mark.parametrize("argv", [["run"], ["bogus"], ["run", "x.toml", "--seeds", "2"], ["compare", "x", "--seeds", "two"],
                                  ["run", "x.toml", "--spawn", "--connect", "rerun+http://h:1/proxy"]])
def test_argument_errors_are_one_line_and_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("mms-twin: error: mms-twin") and "--help" in line


def test_a_full_disk_mid_run_drops_the_recording_whole_not_half(tmp_path):
    """The file sink's writes fail part way (a file-size limit stands in for a full disk)."""
    import resource

    from mms_twin.io.rerun_sink import RerunSink
    from mms_twin.io.trace import standard_columns

    def chunk(k: int, n: int = 500) -> dict:
        rng = np.random.default_rng(k)
        cols = {name: rng.random(n) for name in standard_columns([])}
        cols["time"] = (np.arange(n) + k * n) * 1e-3
        return cols

    sink = RerunSink(recording_path=tmp_path / "recording.rrd", backlash_half_width=1e-3)
    sink.send_chunk(chunk(0))  # the file starts fine
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, hard))
    try:
        for k in range(1, 30):
            sink.send_chunk(chunk(k))  # never raises: the loss shows at close
        with pytest.raises(OSError, match="recording file could not be written"):
            sink.close()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)
    assert list(tmp_path.iterdir()) == [], "neither a truncated recording.rrd nor its partial file"


def test_an_interrupted_comparison_keeps_what_ran_and_marks_the_rest(tmp_path, monkeypatch):
    from mms_twin.run import runner

    make = runner.make_plant

    class Interrupted(_DivergesAtOnce):
        calls = 0

        def step(self, *args, **kwargs):
            Interrupted.calls += 1
            if Interrupted.calls == 50:
                raise KeyboardInterrupt
            return self._plant.step(*args, **kwargs)

    monkeypatch.setattr(runner, "make_plant", lambda scenario: Interrupted(make(scenario)))
    path = write_scenario(tmp_path, duration=0.2)
    code, _, _ = cli("compare", path, "--controllers", "pid,proposed", "--out", tmp_path / "cmp", "--jobs", "1")
    assert code == ExitCode.INTERRUPTED
    table = (tmp_path / "cmp" / "comparison.md").read_text()
    assert "`pid` **INTERRUPTED** (interrupted at t = 0.0490 s (SIGINT))" in table
    assert "`proposed` **INTERRUPTED** (not run" in table
    assert summary(tmp_path / "cmp" / "pid")["termination"] == "interrupted"
    assert not (tmp_path / "cmp" / "proposed").exists()


def test_a_file_stem_that_is_no_plain_name_still_gives_a_safe_default_name(tmp_path):
    path = tmp_path / "my run (v2).toml"
    path.write_text('duration = 0.3\n[plant]\nkind = "lumped"\n')
    assert load_scenario(path).name == "my_run__v2_"
