"""The ``mms-twin`` command end to end (docs/contracts.md).

Runs go through :func:`mms_twin.cli.main` in-process on tiny scenarios (≤ 0.5 s simulated) written
into tmp_path, plus a few real subprocesses of the console script, among them the README's first
command exactly as written. Every number checked here is measured from the files a run wrote:
the metrics are recomputed from ``trace.parquet`` with a few lines of docs/method.md §7 arithmetic,
independent of ``io.metrics``.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mms_twin.cli import main
from mms_twin.control.registry import CONTROLLER_NAMES

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))
MOTORS = range(1, 5)
REQUIRED_COLUMNS = [
    "time", "load_angle", "reference", "error", "envelope",
    *(f"motor{i}_{q}" for i in MOTORS for q in ("angle", "torque", "bias")),
    *(f"z{i}" for i in MOTORS),
]
CONTRACT_METRICS = [
    "rms_error", "max_abs_error", "iae", "envelope_violation_fraction",
    "bias_impulse", "control_energy", "reversal_peak_error",
]
SUBCOMMANDS = [["run"], ["validate"], ["compare"], ["model"], ["model", "check"],
               ["model", "export"], ["model", "identify"], ["bench"]]
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}


# --- helpers -------------------------------------------------------------------------------------


def write_scenario(
    directory: Path,
    name: str,
    *,
    plant: str = "lumped",
    duration: float = 0.5,
    seed: int = 3,
    controller: str = "proposed",
    noise: bool = False,
    recording: bool = True,
    extra_plant: str = "",
    extra: str = "",
    quicklook: bool = False,
) -> Path:
    """A tiny scenario TOML: a 1 Hz sine (one reversal of dy_d/dt at 0.25 s) for ``duration``."""
    sensors = "[plant.sensors]\nmotor_noise_std = 2.0e-4\nload_noise_std = 5.0e-5\n" if noise else ""
    text = (
        f'name = "{name}"\nduration = {duration}\nseed = {seed}\ncontroller = "{controller}"\n'
        f'{extra}\n[plant]\nkind = "{plant}"\n{extra_plant}\n{sensors}'
        '[reference]\nkind = "sine"\namplitude = 0.2\nfrequency = 1.0\n'
        f"[outputs]\nrecording = {'true' if recording else 'false'}\n"
        f"quicklook = {'true' if quicklook else 'false'}\n"  # ~1 s of matplotlib per run: on where checked
    )
    path = directory / f"{name}.toml"
    path.write_text(text)
    return path


def cli(*argv: str | Path) -> tuple[int, str, str]:
    """``main(argv)`` in-process; (exit code, stdout, stderr). Usable from module fixtures."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def console_script() -> list[str]:
    """The installed ``mms-twin`` next to this interpreter, else ``python -m mms_twin.cli``."""
    exe = shutil.which("mms-twin", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "mms_twin.cli"]


def read_summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def read_columns(out: Path) -> dict[str, np.ndarray]:
    table = pq.read_table(out / "trace.parquet")
    return {name: table.column(name).to_numpy() for name in table.column_names}


def assert_bit_identical(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        assert a[name].tobytes() == b[name].tobytes(), f"column {name} differs"


def one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{stderr}"
    assert "Traceback" not in stderr
    return lines[0]


# --- one tiny twin run shared by the contract tests ----------------------------------------------


@pytest.fixture(scope="module")
def twin_run(tmp_path_factory):
    """A 0.5 s twin run with encoder noise: (exit code, stdout, out dir, scenario path)."""
    base = tmp_path_factory.mktemp("twin")
    path = write_scenario(base, "tiny_twin", plant="twin", noise=True, quicklook=True)
    out = base / "out"
    code, stdout, _ = cli("run", path, "--out", out, "--quiet")
    return code, stdout, out, path


def test_run_writes_the_three_contract_files_and_says_where(twin_run):
    code, stdout, out, _ = twin_run
    assert code == 0
    for name in ("summary.json", "trace.parquet", "recording.rrd"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        assert name in stdout
    assert f"results in {out}" in stdout
    # nothing half-written is left behind by the atomic writers
    assert sorted(p.name for p in out.iterdir()) == ["quicklook.png", "recording.rrd", "summary.json", "trace.parquet"]


def test_summary_holds_every_contract_key(twin_run):
    _, _, out, path = twin_run
    s = read_summary(out)
    for key in CONTRACT_METRICS:
        assert isinstance(s["metrics"][key], float) and math.isfinite(s["metrics"][key]), key
    for key in ("envelope_ok", "controller", "seed", "sim_time_s", "wall_time_s", "physics_timestep",
                "scenario", "versions"):
        assert key in s, key
    assert isinstance(s["envelope_ok"], bool)
    assert s["controller"] == "proposed" and s["seed"] == 3
    assert s["sim_time_s"] == pytest.approx(0.5)
    assert s["wall_time_s"] > 0
    scenario = s["scenario"]
    assert scenario["name"] == "tiny_twin" and scenario["plant"]["kind"] == "twin"
    assert scenario["duration"] == 0.5 and scenario["seed"] == 3
    assert scenario["plant"]["sensors"]["motor_noise_std"] == 2.0e-4
    assert "proposed" in scenario["controllers"], "the controller's resolved parameters are recorded"
    assert s["physics_timestep"] == scenario["plant"]["geometry"]["physics_timestep"]
    import mujoco
    import rerun

    expected = {
        "mujoco": mujoco.__version__, "numpy": np.__version__, "rerun-sdk": rerun.__version__,
        "mms-twin": metadata.version("mms-twin"),
    }
    for package, version in expected.items():
        assert s["versions"][package] == version, package


def test_trace_has_the_required_columns_one_row_per_control_tick(twin_run):
    _, _, out, _ = twin_run
    s = read_summary(out)
    trace = read_columns(out)
    missing = [c for c in REQUIRED_COLUMNS if c not in trace]
    assert not missing
    period = s["scenario"]["control_period"]
    n_ticks = round(s["scenario"]["duration"] / period)
    assert all(len(col) == n_ticks for col in trace.values())
    np.testing.assert_allclose(trace["time"], np.arange(n_ticks) * period, rtol=0, atol=1e-12)
    # the columns mean what they say: the scenario's sine, e = θ_m − y_d, the scenario's envelope
    t = trace["time"]
    ref, env = s["scenario"]["reference"], s["scenario"]["envelope"]
    np.testing.assert_allclose(
        trace["reference"], ref["amplitude"] * np.sin(2 * np.pi * ref["frequency"] * t), atol=1e-12
    )
    np.testing.assert_allclose(trace["error"], trace["load_angle"] - trace["reference"], atol=1e-12)
    rho = (env["rho0"] - env["rho_inf"]) * np.exp(-env["decay"] * t) + env["rho_inf"]
    np.testing.assert_allclose(trace["envelope"], rho, rtol=1e-12)
    assert np.ptp(trace["load_angle"]) > 0.1, "the load actually followed the 0.2 rad sine"


def test_trace_numbers_reproduce_the_summary_metrics(twin_run):
    _, _, out, _ = twin_run
    s = read_summary(out)
    m = s["metrics"]
    trace = read_columns(out)
    period = s["scenario"]["control_period"]
    e = trace["error"]
    torque = np.stack([trace[f"motor{i}_torque"] for i in MOTORS])
    bias = np.stack([trace[f"motor{i}_bias"] for i in MOTORS])
    # docs/method.md §7, rectangle rule at the control rate (zero-order hold of the torques)
    assert m["rms_error"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
    assert m["max_abs_error"] == pytest.approx(np.max(np.abs(e)), rel=1e-12)
    assert m["iae"] == pytest.approx(np.sum(np.abs(e)) * period, rel=1e-9)
    outside = np.mean(np.abs(e) >= trace["envelope"])
    assert m["envelope_violation_fraction"] == pytest.approx(outside, abs=1e-15)
    assert m["bias_impulse"] == pytest.approx(np.sum(np.abs(bias)) * period, rel=1e-9)
    assert m["control_energy"] == pytest.approx(np.sum(torque**2) * period, rel=1e-9)
    assert s["envelope_ok"] == (m["envelope_violation_fraction"] == 0.0)
    # reversal of dy_d/dt: y_d = A sin(2π f t) turns at t = 1/(4f) = 0.25 s; peak |e| within 0.2 s after
    ref = s["scenario"]["reference"]
    velocity = np.cos(2 * np.pi * ref["frequency"] * trace["time"])
    turn = int(np.flatnonzero(np.sign(velocity[1:]) != np.sign(velocity[:-1]))[0]) + 1
    window = round(0.2 / period)
    peak_lo = np.max(np.abs(e[turn : turn + window]))  # the window's last tick is a rounding matter
    peak_hi = np.max(np.abs(e[turn : turn + window + 1]))
    assert peak_lo > 0
    assert peak_lo <= m["reversal_peak_error"] <= peak_hi


def test_rerun_rrd_verify_accepts_the_recording(twin_run):
    _, _, out, _ = twin_run
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    assert rerun is not None, "no `rerun` executable next to the interpreter or on PATH (it ships with rerun-sdk)"
    proc = subprocess.run(
        [rerun, "rrd", "verify", str(out / "recording.rrd")],
        capture_output=True, text=True, env=ENV, timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_rerunning_a_summary_gives_a_bit_identical_trace(twin_run, tmp_path):
    _, _, out, _ = twin_run
    code, _, _ = cli("run", out / "summary.json", "--out", tmp_path / "again", "--quiet")
    assert code == 0
    assert_bit_identical(read_columns(out), read_columns(tmp_path / "again"))
    again = read_summary(tmp_path / "again")
    assert again["scenario"] == read_summary(out)["scenario"]
    assert again["metrics"] == read_summary(out)["metrics"]


def test_same_seed_twice_is_bit_identical_and_another_seed_is_not(twin_run, tmp_path):
    _, _, out, path = twin_run
    code, _, _ = cli("run", path, "--out", tmp_path / "same", "--quiet")
    assert code == 0
    first = read_columns(out)
    assert_bit_identical(first, read_columns(tmp_path / "same"))

    # same scenario, other seed: the encoder noise (and so the whole closed loop) changes
    text = path.read_text().replace("seed = 3", "seed = 4")
    other = tmp_path / "tiny_twin.toml"
    other.write_text(text)
    code, _, _ = cli("run", other, "--out", tmp_path / "other", "--quiet")
    assert code == 0
    second = read_columns(tmp_path / "other")
    np.testing.assert_array_equal(first["reference"], second["reference"])
    for column in ("motor1_torque", "load_angle"):
        assert not np.array_equal(first[column], second[column]), column


# --- exit codes ----------------------------------------------------------------------------------


def test_check_exits_1_on_a_violated_envelope_and_0_without_check(tmp_path):
    path = write_scenario(
        tmp_path, "tight", duration=0.3, controller="pid", recording=False,
        extra="[envelope]\nrho0 = 1e-6\nrho_inf = 1e-6\n",
    )
    code, stdout, _ = cli("run", path, "--out", tmp_path / "plain", "--quiet")
    assert code == 0
    assert "VIOLATED" in stdout
    s = read_summary(tmp_path / "plain")
    assert s["termination"] == "completed" and s["envelope_ok"] is False
    assert s["metrics"]["envelope_violation_fraction"] > 0.5

    code, _, _ = cli("run", path, "--out", tmp_path / "checked", "--check", "--quiet")
    assert code == 1
    assert read_summary(tmp_path / "checked")["envelope_ok"] is False


def test_check_exits_0_when_the_envelope_holds(tmp_path):
    path = write_scenario(tmp_path, "wide", duration=0.3, recording=False,
                          extra="[envelope]\nrho0 = 1.0\nrho_inf = 1.0\n")
    code, _, _ = cli("run", path, "--out", tmp_path / "out", "--check", "--quiet")
    assert code == 0
    assert read_summary(tmp_path / "out")["envelope_ok"] is True


_BAD_INPUTS = {
    # case: (file text, or None for a missing file; what the message must name)
    "unknown_key": ('name = "x"\nbogus_key = 1\n', "bogus_key"),
    "nested_unknown_key": ('name = "x"\n[plant.geometry]\nbogus_key = 1\n', "plant.geometry.bogus_key"),
    "controller_table_key": (
        'name = "x"\n[controllers.proposed]\nbogus = 1\n', "controllers.proposed.bogus"
    ),
    "bad_value": ('name = "x"\nduration = -1.0\n', "duration"),
    "bad_plant_kind": ('name = "x"\n[plant]\nkind = "rig"\n', "plant.kind"),
    "bad_reference_kind": ('name = "x"\n[reference]\nkind = "square"\n', "reference"),
    "unknown_scenario_controller": ('name = "x"\ncontroller = "lqr"\n', "controller"),
    "bad_toml": ('name = "x\n', "TOML"),
    "missing_file": (None, "no such file"),
}


@pytest.mark.parametrize("case", list(_BAD_INPUTS))
def test_invalid_input_exits_2_with_one_line_naming_file_and_field(case, tmp_path):
    text, field = _BAD_INPUTS[case]
    path = tmp_path / f"{case}.toml"
    if text is not None:
        path.write_text(text)
    code, _, stderr = cli("run", path, "--out", tmp_path / "out")
    assert code == 2
    line = one_error_line(stderr)
    assert str(path) in line
    assert field in line
    assert not (tmp_path / "out" / "summary.json").exists()


def test_an_unknown_controller_option_exits_2_naming_it(tmp_path):
    path = write_scenario(tmp_path, "tiny", duration=0.3, recording=False)
    code, _, stderr = cli("run", path, "--controller", "nope", "--out", tmp_path / "out")
    assert code == 2
    line = one_error_line(stderr)
    assert "--controller" in line and "nope" in line
    assert all(name in line for name in CONTROLLER_NAMES), "says what was expected"


def test_invalid_input_from_the_console_script_has_no_traceback(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text('name = "x"\n[reference]\nkind = "sine"\namplitdue = 0.5\n')
    proc = subprocess.run(
        [*console_script(), "run", str(path)], capture_output=True, text=True, env=ENV,
        cwd=tmp_path, timeout=120,
    )
    assert proc.returncode == 2
    line = one_error_line(proc.stderr)
    assert "typo.toml" in line and "reference.amplitdue" in line and "unknown key" in line


def test_divergence_exits_3_keeps_what_was_recorded_and_says_when_and_where(tmp_path):
    # a tooth-penetration limit far below any real contact: the guard trips at the first contact
    path = write_scenario(tmp_path, "diverge", plant="twin", duration=0.3,
                          extra_plant="penetration_limit = 1e-9\n")
    out = tmp_path / "out"
    code, _, stderr = cli("run", path, "--out", out, "--quiet")
    assert code == 3
    s = read_summary(out)
    assert s["termination"] == "diverged"
    assert s["envelope_ok"] is False
    assert 0 < s["sim_time_s"] < 0.3
    message = s["message"]
    assert message and message in stderr
    when = re.search(r"t = ([0-9.]+) s", message)
    assert when, f"message says when: {message}"
    assert re.search(r"motor[1-4]", message), f"message says where: {message}"
    trace = read_columns(out)
    period = s["scenario"]["control_period"]
    assert len(trace["time"]) == round(s["sim_time_s"] / period) >= 1, "the ticks before it are kept"
    assert trace["time"][-1] <= float(when.group(1)) <= trace["time"][-1] + 2 * period
    assert (out / "recording.rrd").is_file()


# --- controllers ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_registered_controller_runs_via_the_override(name, tmp_path):
    path = write_scenario(tmp_path, "tiny", duration=0.3, recording=False)
    out = tmp_path / "out"
    code, stdout, _ = cli("run", path, "--controller", name, "--out", out, "--quiet")
    assert code == 0
    s = read_summary(out)
    assert s["controller"] == name and s["scenario"]["controller"] == name
    assert s["termination"] == "completed"
    assert name in stdout
    assert len(read_columns(out)["time"]) == 300
    # recording = false is honoured
    assert not (out / "recording.rrd").exists() and s["files"]["recording"] is None


# --- validate ------------------------------------------------------------------------------------


def test_validate_accepts_every_shipped_scenario():
    assert SCENARIOS
    code, stdout, stderr = cli("validate", *SCENARIOS)
    assert code == 0, stderr
    lines = stdout.strip().splitlines()
    assert len(lines) == len(SCENARIOS)
    for path, line in zip(SCENARIOS, lines):
        assert line.startswith(f"{path}: ok")


def test_validate_refuses_a_bad_file_with_exit_2(tmp_path):
    good = write_scenario(tmp_path, "good")
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[envelope]\nrho0 = 1e-3\nrho_inf = 2e-3\n')
    code, _, stderr = cli("validate", good, bad)
    assert code == 2
    line = one_error_line(stderr)
    assert str(bad) in line and "envelope" in line


# --- compare -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_compare_writes_json_markdown_and_plots(tmp_path):
    path = write_scenario(tmp_path, "tiny", duration=0.3, recording=False)
    out = tmp_path / "cmp"
    code, stdout, _ = cli("compare", path, "--controllers", "pid,proposed", "--out", out)
    assert code == 0
    comparison = json.loads((out / "comparison.json").read_text())
    assert list(comparison) == ["pid", "proposed"], "controller -> metrics, in the order asked"
    for name in ("pid", "proposed"):
        assert set(CONTRACT_METRICS) <= set(comparison[name]), name
        # each entry is that controller's own run, written beside it
        assert comparison[name] == read_summary(out / name)["metrics"], name
    assert comparison["pid"]["rms_error"] != comparison["proposed"]["rms_error"]
    markdown = (out / "comparison.md").read_text()
    rows = [line for line in markdown.splitlines() if line.startswith("|")]
    for name in ("pid", "proposed"):
        assert sum(re.search(rf"\|\s*`?{re.escape(name)}`?\s*\|", row) is not None for row in rows) == 1, name
    pngs = sorted(out.glob("*.png"))
    assert pngs
    for referenced in re.findall(r"`([\w.-]+\.png)`", markdown):
        assert (out / referenced).is_file(), referenced
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png.name
    assert "comparison.json" in stdout


@pytest.mark.slow
def test_compare_over_seeds_averages_each_controllers_runs(tmp_path):
    path = write_scenario(tmp_path, "tiny", duration=0.3, recording=False, noise=True)
    out = tmp_path / "cmp"
    code, stdout, _ = cli("compare", path, "--controllers", "pid,proposed", "--seeds", "2", "--out", out)
    assert code == 0
    per_seed = json.loads((out / "comparison_seeds.json").read_text())
    mean = json.loads((out / "comparison.json").read_text())
    for name in ("pid", "proposed"):
        assert set(per_seed[name]) == {"3", "4"}  # the scenario's seed and the next
        runs = [read_summary(out / name / f"seed{s}") for s in (3, 4)]
        assert [r["seed"] for r in runs] == [3, 4]
        assert [r["metrics"] for r in runs] == [per_seed[name]["3"], per_seed[name]["4"]]
        assert runs[0]["metrics"]["rms_error"] != runs[1]["metrics"]["rms_error"]  # noise differs
        assert mean[name]["rms_error"] == pytest.approx(
            (runs[0]["metrics"]["rms_error"] + runs[1]["metrics"]["rms_error"]) / 2, rel=1e-12
        )
    assert "means over seeds 3–4" in (out / "comparison.md").read_text()
    assert cli("compare", path, "--seeds", "0", "--out", out)[0] == 2


def test_compare_refuses_an_unknown_controller_with_exit_2(tmp_path):
    path = write_scenario(tmp_path, "tiny", duration=0.3)
    code, _, stderr = cli("compare", path, "--controllers", "pid,nope", "--out", tmp_path / "cmp")
    assert code == 2
    line = one_error_line(stderr)
    assert "--controllers" in line and "nope" in line
    assert not (tmp_path / "cmp" / "comparison.json").exists()


def test_compare_refuses_an_empty_controller_list_with_exit_2(tmp_path):
    path = write_scenario(tmp_path, "tiny", duration=0.3)
    code, _, stderr = cli("compare", path, "--controllers", ",", "--out", tmp_path / "cmp")
    assert code == 2
    assert "--controllers" in one_error_line(stderr)


# --- model ---------------------------------------------------------------------------------------


def test_model_check_reports_the_model_and_its_ratio(monkeypatch):
    monkeypatch.chdir(ROOT)  # models/mms4.xml is looked up under the working directory
    code, stdout, _ = cli("model", "check")
    assert code == 0
    assert "mms4.xml" in stdout and "matches" in stdout
    ratio = re.search(r"ratio ([0-9.]+)", stdout)
    assert ratio and float(ratio.group(1)) == pytest.approx(5.0, rel=1e-2)


def test_model_export_writes_the_committed_model(tmp_path):
    target = tmp_path / "sub" / "x.xml"
    code, stdout, _ = cli("model", "export", "--out", target)
    assert code == 0
    assert str(target) in stdout
    assert target.read_bytes() == (ROOT / "models" / "mms4.xml").read_bytes()


def test_model_identify_prints_the_gear_ratio():
    code, stdout, _ = cli("model", "identify")
    assert code == 0
    ratio = re.search(r"gear ratio\s+n\s*=\s*([0-9.]+)", stdout)
    assert ratio, stdout
    assert float(ratio.group(1)) == pytest.approx(5.0, rel=1e-3)


# --- help ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", [[], *SUBCOMMANDS], ids=lambda c: " ".join(c) or "top")
def test_help_works_for_every_subcommand(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*command, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: mms-twin")


def test_bench_runs_briefly_and_prints_ratios():
    import os

    import mujoco

    code, stdout, stderr = cli("bench", "--seconds", "0.05")
    assert code == 0, stderr
    assert "closed loop" in stdout
    assert "of which the loop (that run without its recording" in stdout  # goal 2's split
    assert "gear proxies / every tooth a geom" in stdout
    # the figures say what they were measured with: the ratios move with MuJoCo's version
    machine = next(line for line in stdout.splitlines() if line.strip().startswith("machine:"))
    assert f"mujoco {mujoco.__version__}," in machine
    assert f"{os.cpu_count()} logical cores" in machine


def test_bench_refuses_an_unknown_controller_with_exit_2():
    code, _, stderr = cli("bench", "--seconds", "0.05", "--controller", "nope")
    assert code == 2
    assert "nope" in one_error_line(stderr)


# --- the console script as a user runs it --------------------------------------------------------


def test_console_script_runs_with_default_out_dir(tmp_path):
    """`mms-twin run SCENARIO` without --out, from a user's working directory."""
    write_scenario(tmp_path, "tiny", duration=0.3, recording=False)
    proc = subprocess.run(
        [*console_script(), "run", "tiny.toml"], capture_output=True, text=True,
        env={k: v for k, v in ENV.items() if k != "MMS_TWIN_RUNS"}, cwd=tmp_path, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "runs" / "tiny-proposed-seed3"  # the seed is in the name: seeds do not overwrite
    assert (out / "summary.json").is_file() and (out / "trace.parquet").is_file()
    assert "results in runs/tiny-proposed-seed3" in proc.stdout
    assert "Traceback" not in proc.stderr


def _readme_first_command() -> list[str]:
    """The `mms-twin ...` part of the README's first shell block (after the install steps)."""
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"```(?:bash|sh|console)?\n(.*?)```", readme, re.S)
    assert block, "README has a first code block"
    last = block.group(1).strip().splitlines()[0].split("&&")[-1].strip()
    argv = shlex.split(last)
    assert argv[0] == "mms-twin", f"README's first command ends by running mms-twin, got {last!r}"
    return argv


@pytest.mark.slow
def test_readme_first_command_works_as_written(tmp_path):
    argv = _readme_first_command()
    # a fresh clone's layout: the scenario paths the README names, relative to the working dir
    for arg in argv[1:]:
        if arg.endswith(".toml"):
            (tmp_path / arg).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(ROOT / arg, tmp_path / arg)
    proc = subprocess.run(
        [*console_script(), *argv[1:]], capture_output=True, text=True,
        env={k: v for k, v in ENV.items() if k != "MMS_TWIN_RUNS"}, cwd=tmp_path, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    where = re.search(r"results in (\S+?)/?:", proc.stdout)
    assert where, proc.stdout
    out = tmp_path / where.group(1)
    for name in ("summary.json", "trace.parquet", "recording.rrd"):
        assert (out / name).is_file(), name
    s = read_summary(out)
    assert s["termination"] == "completed" and s["scenario"]["name"] == "paper_sine"
