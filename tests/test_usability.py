"""Issue 14: a tool that explains itself (overrides, headline figures, quick look, names, CLI
conventions, plots, step metrics, frequency response).

Runs go through :func:`mms_twin.cli.main` in-process on tiny lumped scenarios (≤ 0.6 s simulated)
unless the twin is the point; every expected number is measured from the files a run wrote.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mms_twin.cli import main
from mms_twin.control.registry import CONTROLLER_NAMES
from test_cli import ENV, cli, console_script, read_columns, read_summary, write_scenario

ROOT = Path(__file__).resolve().parents[1]


def tiny(tmp_path: Path, name: str = "tiny", **kw) -> Path:
    kw.setdefault("recording", False)
    kw.setdefault("duration", 0.6)
    return write_scenario(tmp_path, name, **kw)


# --- 1. change a run without editing a file ---------------------------------------------------


def test_set_duration_and_seed_change_the_run_and_are_recorded(tmp_path):
    path = tiny(tmp_path, extra_plant="")
    out = tmp_path / "out"
    code, stdout, stderr = cli("run", path, "--out", out, "--quiet", "--set", "reference.frequency=0.5",
                               "--set", "plant.torque_limit=4.0", "--duration", "0.4", "--seed", "7")
    assert code == 0, stderr
    s = read_summary(out)
    assert s["scenario"]["reference"]["frequency"] == 0.5
    assert s["scenario"]["plant"]["torque_limit"] == 4.0
    assert s["scenario"]["duration"] == 0.4 and s["seed"] == 7
    trace = read_columns(out)
    assert len(trace["time"]) == 400
    np.testing.assert_allclose(trace["reference"], 0.2 * np.sin(2 * np.pi * 0.5 * trace["time"]), atol=1e-12)


@pytest.mark.parametrize(("assignment", "names"), [
    ("reference.frequency=-1", "reference.frequency"),
    ("plant.bogus=1", "plant.bogus"),
    ("duration.x=1", "duration"),
    ("nonsense", "KEY=VALUE"),
])
def test_a_bad_override_is_one_line_naming_the_key(assignment, names, tmp_path):
    path = tiny(tmp_path)
    code, stdout, stderr = cli("run", path, "--set", assignment, "--out", tmp_path / "o", "--quiet")
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr
    assert names in lines[0] and "--set" in lines[0]
    assert stdout == "" and not (tmp_path / "o" / "summary.json").exists()


def test_validate_resolved_output_runs_as_a_scenario_bit_identically(tmp_path):
    path = tiny(tmp_path)
    code, resolved, _ = cli("validate", path, "--resolved")
    assert code == 0
    as_json = tmp_path / "mine.json"
    as_json.write_text(resolved)
    assert cli("run", path, "--out", tmp_path / "a", "--quiet")[0] == 0
    code, _, stderr = cli("run", as_json, "--out", tmp_path / "b", "--quiet")
    assert code == 0, stderr
    a, b = read_columns(tmp_path / "a"), read_columns(tmp_path / "b")
    assert all(a[k].tobytes() == b[k].tobytes() for k in a)


def test_default_output_folders_of_two_seeds_do_not_overwrite(tmp_path):
    path = tiny(tmp_path, duration=0.3)
    env_runs = os.environ.get("MMS_TWIN_RUNS")
    os.environ["MMS_TWIN_RUNS"] = str(tmp_path / "runs")
    try:
        for seed in ("1", "2"):
            assert cli("run", path, "--seed", seed, "--quiet")[0] == 0
    finally:
        if env_runs is None:
            os.environ.pop("MMS_TWIN_RUNS")
        else:
            os.environ["MMS_TWIN_RUNS"] = env_runs
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert folders == ["tiny-proposed-seed1", "tiny-proposed-seed2"]
    assert [read_summary(tmp_path / "runs" / f)["seed"] for f in folders] == [1, 2]


# --- 2. the numbers that matter first ------------------------------------------------------------


def test_run_prints_the_steady_figures_first_in_mrad(tmp_path):
    path = tiny(tmp_path, duration=0.6, extra="[check]\nsteady_start = 0.2\n")
    code, stdout, _ = cli("run", path, "--out", tmp_path / "o", "--quiet")
    assert code == 0
    lines = stdout.splitlines()
    m = read_summary(tmp_path / "o")["metrics"]
    assert lines[1].startswith("  steady (t >= 0.2 s): RMS e ")
    shown = float(re.search(r"RMS e ([0-9.e+-]+) mrad", lines[1]).group(1))
    assert shown == pytest.approx(m["steady_rms_error"] * 1e3, rel=5e-3)
    for figure in ("max |e|", "reversal peak |e|", "flank changes", "bias impulse"):
        assert figure in lines[1]
    flank = re.search(r"flank changes ([0-9.]+) per motor", lines[1]).group(1)
    assert float(flank) == m["flank_changes"], "a count is printed exactly"
    assert "whole run" in lines[2]


def test_format_value_never_rounds_a_count_away():
    from mms_twin.io.report import format_value, markdown_table

    assert format_value(8.5) == "8.5" and format_value(24.25) == "24.25" and format_value(97.0) == "97"
    assert format_value(8.5e-5, 1e3) == "0.085"
    assert format_value(None) == "–"
    row = markdown_table({"x": {"flank_changes": 8.5}}).splitlines()[-1]
    assert "8.5" in row


def test_compare_over_seeds_shows_the_spread(tmp_path):
    path = tiny(tmp_path, duration=0.3, noise=True, extra="[check]\nsteady_start = 0.1\n")
    out = tmp_path / "cmp"
    code, stdout, _ = cli("compare", path, "--controllers", "pid", "--seeds", "3", "--out", out, "--jobs", "1")
    assert code == 0
    spread = json.loads((out / "comparison_spread.json").read_text())
    runs = [read_summary(out / "pid" / f"seed{s}")["metrics"]["steady_rms_error"] for s in (3, 4, 5)]
    got = spread["pid"]["steady_rms_error"]
    assert got["min"] == min(runs) and got["max"] == max(runs)
    assert got["std"] == pytest.approx(float(np.std(runs)), rel=1e-12) and got["std"] > 0
    md = (out / "comparison.md").read_text()
    assert "±" in md and "Spread over seeds" in md
    header = next(line for line in md.splitlines() if line.startswith("| controller"))
    assert header.startswith("| controller | steady RMS e (mrad) | steady max abs e (mrad) | reversal peak")


# --- 3. a quick look after every run; report from run folders --------------------------------------


def test_run_writes_a_quicklook_png_and_the_switch_turns_it_off(tmp_path):
    path = tiny(tmp_path, duration=0.3, quicklook=True)
    assert cli("run", path, "--out", tmp_path / "on", "--quiet")[0] == 0
    png = tmp_path / "on" / "quicklook.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert read_summary(tmp_path / "on")["files"]["quicklook"] == "quicklook.png"
    assert cli("run", path, "--out", tmp_path / "off", "--quiet", "--set", "outputs.quicklook=false")[0] == 0
    assert not (tmp_path / "off" / "quicklook.png").exists()


def test_quicklook_decimation_keeps_the_peaks_and_the_bound():
    from mms_twin.io.quicklook import MAX_POINTS, decimate

    t = np.arange(100_000) * 1e-3
    x = np.sin(t)
    x[54_321] = 9.0
    tt, xx = decimate(t, x)
    assert tt.size <= MAX_POINTS and xx.max() == 9.0 and xx.min() == pytest.approx(-1.0, abs=1e-4)


def test_report_rebuilds_the_comparison_from_run_folders_without_simulating(tmp_path):
    path = tiny(tmp_path, duration=0.3, noise=True)
    dirs = []
    for controller in ("pid", "proposed"):
        for seed in ("3", "4"):
            d = tmp_path / f"{controller}-{seed}"
            assert cli("run", path, "--controller", controller, "--seed", seed, "--out", d, "--quiet")[0] == 0
            dirs.append(d)
    stamps = {d: (d / "trace.parquet").stat().st_mtime_ns for d in dirs}
    out = tmp_path / "report"
    code, stdout, stderr = cli("report", *dirs, "--out", out)
    assert code == 0, stderr
    assert all((d / "trace.parquet").stat().st_mtime_ns == stamps[d] for d in dirs), "nothing re-run"
    comparison = json.loads((out / "comparison.json").read_text())
    assert list(comparison) == ["pid", "proposed"]
    for name in comparison:
        # (the runs are shorter than the steady window: its metrics are null, the whole run's are not)
        runs = [read_summary(tmp_path / f"{name}-{s}")["metrics"]["rms_error"] for s in (3, 4)]
        assert comparison[name]["rms_error"] == pytest.approx(np.mean(runs), rel=1e-12)
        assert comparison[name]["steady_rms_error"] is None
    for png in ("error.png", "reversal.png", "metrics.png"):
        assert (out / png).is_file()
    assert "nothing re-simulated" in stdout
    code, _, stderr = cli("report", tmp_path / "nope", "--out", out)
    assert code == 2 and "nope" in stderr


# --- 4. names that say what they are -----------------------------------------------------------------


@pytest.fixture(scope="module")
def pid_noisy_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("pid")
    path = write_scenario(base, "pidn", duration=0.4, controller="pid", noise=True, recording=True)
    out = base / "out"
    code, _, stderr = cli("run", path, "--out", out, "--quiet")
    assert code == 0, stderr
    return out


def test_pid_ctrl_error_has_the_sign_of_the_error_column(pid_noisy_run):
    tr = read_columns(pid_noisy_run)
    # the controller sees the encoder: its error is meas.load_angle − reference, like `error`
    np.testing.assert_allclose(tr["ctrl.error"], tr["meas.load_angle"] - tr["reference"], atol=1e-15)
    big = np.abs(tr["error"]) > 1e-4
    assert big.sum() > 10 and np.all(np.sign(tr["ctrl.error"][big]) == np.sign(tr["error"][big]))


def test_trace_holds_what_the_controller_saw_beside_the_truth(pid_noisy_run):
    tr = read_columns(pid_noisy_run)
    for i in range(1, 5):
        sensed, true = tr[f"meas.motor{i}_angle"], tr[f"motor{i}_angle"]
        noise = sensed - true
        assert 0 < np.std(noise) < 1e-3, "encoder noise (2e-4 rad) and quantisation, nothing else"
        assert f"meas.motor{i}_velocity" in tr
    assert np.std(tr["meas.load_angle"] - tr["load_angle"]) > 0


def test_every_parquet_field_carries_a_unit(pid_noisy_run):
    schema = pq.read_schema(pid_noisy_run / "trace.parquet")
    units = {f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in schema}
    assert all(units.values()), [n for n, u in units.items() if not u]
    assert "unspecified" not in units.values()
    assert units["time"] == "s" and units["error"] == "rad" and units["motor1_torque"] == "N·m"
    assert units["z3"] == "rad" and units["meas.load_velocity"] == "rad/s" and units["ctrl.integral"] == "rad·s"


def test_the_recording_carries_scenario_controller_and_metrics(pid_noisy_run):
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    assert rerun is not None, "no `rerun` executable (it ships with rerun-sdk)"
    proc = subprocess.run([rerun, "rrd", "print", "-v", str(pid_noisy_run / "recording.rrd")],
                          capture_output=True, text=True, env=ENV, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for entity in ("/__properties/scenario", "/__properties/controller", "/__properties/metrics"):
        assert entity in proc.stdout, entity
    assert "steady_rms_error" in proc.stdout and "RecordingInfo:name" in proc.stdout


def test_check_and_identify_use_one_wording_for_the_gap():
    from mms_twin.plant.identify import DEFAULT_IDENTIFIED_PATH, load_identified

    code, check_text, _ = cli("model", "check")
    identify_text = load_identified(DEFAULT_IDENTIFIED_PATH).summary()
    for text in (check_text, identify_text):
        assert "free play 2α" in text and "half-width α" in text
        assert "backlash half-width a" not in text and not re.search(r"backlash \d", text)


# --- 5. CLI conventions --------------------------------------------------------------------------


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    from mms_twin.cli import _version

    assert capsys.readouterr().out.strip() == f"mms-twin {_version()}"


@pytest.mark.parametrize("command", [[], ["run"], ["validate"], ["compare"], ["report"], ["list"], ["bench"],
                                     ["model"], ["model", "render"], ["model", "frf"]], ids=" ".join)
def test_every_help_shows_examples_and_exit_codes(command, capsys):
    with pytest.raises(SystemExit):
        main([*command, "--help"])
    out = capsys.readouterr().out
    assert "examples:" in out and "exit codes:" in out and "130" in out


def test_help_lists_allowed_values_and_names_render(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert all(name in out for name in CONTROLLER_NAMES)
    assert all(kind in out for kind in ("sine", "multisine", "scurve", "ramp_hold"))
    with pytest.raises(SystemExit):
        main(["model", "--help"])
    out = capsys.readouterr().out
    assert "render" in out and "frf" in out
    with pytest.raises(SystemExit):
        main(["model", "render", "--help"])
    out = capsys.readouterr().out
    assert re.search(r"--width WIDTH\s+image width", out) and re.search(r"--height HEIGHT\s+image height", out)


def test_list_controllers_and_scenarios():
    code, out, _ = cli("list", "controllers")
    assert code == 0 and out.split() == list(CONTROLLER_NAMES)
    code, out, _ = cli("list", "scenarios")
    assert code == 0
    assert sum("paper_sine.toml" in line for line in out.splitlines()) == 1


def test_arguments_are_checked_before_anything_is_printed(tmp_path):
    path = tiny(tmp_path)
    code, stdout, stderr = cli("compare", path, "--seeds", "0", "--out", tmp_path / "c")
    assert code == 2 and stdout == "" and "--seeds" in stderr


def test_validate_imports_neither_numba_nor_mujoco():
    code = ("import sys; from mms_twin.cli import main; "
            "rc = main(['validate', 'scenarios/paper_sine.toml']); "
            "print(rc, 'numba' in sys.modules, 'mujoco' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          env=ENV, timeout=120)
    assert proc.stdout.strip().splitlines()[-1] == "0 False False", proc.stdout + proc.stderr


def test_deferred_kernels_give_the_compiled_result():
    from mms_twin._jit import DeferredKernel, njit

    @njit(cache=False)
    def inner(x):
        return 2.0 * x

    @njit(cache=False)
    def outer(x):
        return inner(x) + 1.0

    assert isinstance(outer, DeferredKernel)
    assert outer(3.0) == 7.0
    assert hasattr(outer, "signatures") and outer.signatures  # the numba dispatcher behind it


# --- 7. plots that read at a glance ----------------------------------------------------------------


def _synthetic_results():
    t = np.arange(3000) * 1e-3
    ref_v = np.cos(2 * np.pi * 0.5 * t)
    out = {}
    for k, name in enumerate(("a", "b")):
        e = 5e-3 * np.exp(-t / 0.05) + (1 + k) * 1e-5 * np.sin(30 * t)
        tr = {"time": t, "error": e, "envelope": 0.05 * np.exp(-2 * t) + 2e-3, "reference_velocity": ref_v}
        for i in range(1, 5):
            tr[f"motor{i}_torque"] = 0.1 * np.sin(t + i)
            tr[f"motor{i}_bias"] = np.zeros_like(t)
            tr[f"z{i}"] = 1e-3 * np.tanh(np.sin(t))
        out[name] = tr
    return out


def test_error_plot_shares_steady_limits_and_states_the_bin_width():
    from mms_twin.io.report import _error_figure

    fig = _error_figure(_synthetic_results(), "s", steady_start=1.0)
    top, *panels = fig.axes[:3]
    assert re.search(r"per [0-9.]+ ms bin", top.get_ylabel())
    limits = {ax.get_ylim() for ax in panels}
    assert len(limits) == 1
    assert limits.pop()[1] < 3.0, "scaled to the steady part and rho_inf (2 mrad), not the 5 mrad start"


def test_reversal_plot_has_its_legend_off_the_axes_and_distinct_motors():
    from mms_twin.io.report import _reversal_figure

    fig = _reversal_figure(_synthetic_results(), "s", 1e-3)
    assert all(ax.get_legend() is None for ax in fig.axes) and fig.legends
    torque_axes = fig.axes[0::2]
    assert len({ax.get_ylim() for ax in torque_axes}) == 1
    styles = {(line.get_linestyle(), line.get_linewidth()) for line in fig.axes[0].get_lines()[:4]}
    assert len(styles) == 4


def test_metrics_plot_drops_panels_with_nothing_to_show():
    from mms_twin.io.report import _metrics_figure

    metrics = {c: {"steady_rms_error": 1e-4 * (k + 1), "steady_max_abs_error": 3e-4, "reversal_peak_error": 2e-4,
                   "flank_changes": 8.5, "bias_impulse": 0.0, "control_energy": 1.0,
                   "envelope_violation_fraction": 0.0} for k, c in enumerate(("a", "b"))}
    titles = [ax.get_title() for ax in _metrics_figure(metrics, "s").axes if ax.get_visible()]
    assert not any("envelope" in t for t in titles) and not any("bias" in t for t in titles)
    assert titles[0].startswith("steady RMS")


def test_render_shows_the_whole_train(tmp_path):
    from matplotlib.image import imread

    path = tmp_path / "g.png"
    env = {k: v for k, v in ENV.items() if k != "DISPLAY"}  # headless: the command picks EGL itself
    proc = subprocess.run([*console_script(), "model", "render", "--out", str(path)], capture_output=True,
                          text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr  # Mesa's EGL ships with the machine (.ci/run checks it)
    image = imread(path)
    h, w = image.shape[:2]
    strip = image[:, int(0.45 * w):int(0.55 * w), :3].max(axis=(1, 2))  # the column through pinions 2 and 4
    lit = np.flatnonzero(strip > 0.15)
    assert lit[0] > 2 and lit[-1] < h - 3, "the top and bottom pinions are inside the frame"


# --- 8. step metrics and the frequency response ---------------------------------------------------


def _step_trace(zeta: float, wn: float = 20.0, n: int = 4000, size: float = 0.1):
    """A ramp 0 -> size over 0.2 s from t = 0.5, hold; the load a 2nd-order response to it."""
    dt = 1e-3
    t = np.arange(n) * dt
    ref = np.clip((t - 0.5) / 0.2, 0, 1) * size
    ref_v = np.where((t >= 0.5) & (t < 0.7), size / 0.2, 0.0)
    y = np.zeros(n)
    v = 0.0
    for k in range(1, n):  # semi-implicit Euler of y'' = wn^2 (r - y) - 2 zeta wn y'
        v += dt * (wn**2 * (ref[k - 1] - y[k - 1]) - 2 * zeta * wn * v)
        y[k] = y[k - 1] + dt * v
    return {"time": t, "reference": ref, "reference_velocity": ref_v, "load_angle": y, "error": y - ref}


def test_step_metrics_measure_overshoot_settling_and_steady_error():
    from mms_twin.io.metrics import step_responses

    under = step_responses(_step_trace(0.3), settle_band=1e-3)
    assert len(under) == 1
    s = under[0]
    expected = math.exp(-0.3 * math.pi / math.sqrt(1 - 0.3**2))  # of a true step; the ramp softens it
    assert 0.3 * expected < s["overshoot"] < expected
    tr = _step_trace(0.3)
    after = tr["time"] >= s["start"] + s["settling_time"]
    assert np.all(np.abs(tr["load_angle"][after] - 0.1) < 1e-3)
    assert np.abs(tr["load_angle"][tr["time"] >= s["start"] + s["settling_time"] - 0.002] - 0.1).max() >= 1e-3
    damped = step_responses(_step_trace(1.5), settle_band=1e-3)[0]
    assert damped["overshoot"] == 0.0 and damped["settling_time"] > s["settling_time"] * 0.5
    assert damped["steady_error"] < 1e-5


def test_scurve_scenario_has_step_metrics_and_sine_has_none(tmp_path):
    from mms_twin.io.metrics import compute_metrics

    tr = _step_trace(0.5)
    n = tr["time"].size
    full = {**tr, "envelope": np.ones(n), "penetration": np.zeros(n)}
    for i in range(1, 5):
        for q in ("motor{}_torque", "motor{}_bias", "z{}"):
            full[q.format(i)] = np.zeros(n)
    m = compute_metrics(full, backlash_half_width=1e-3, steady_start=0.0, control_period=1e-3)
    assert m["step_count"] == 1.0 and m["step_overshoot"] > 0 and m["step_settling_time"] > 0.2
    sine = tiny(tmp_path, duration=0.3)
    assert cli("run", sine, "--out", tmp_path / "s", "--quiet")[0] == 0
    sm = read_summary(tmp_path / "s")["metrics"]
    assert sm["step_overshoot"] is None and sm["step_settling_time"] is None and sm["step_count"] is None


def test_linear_response_has_the_mesh_mode_of_the_formula():
    from mms_twin.plant.base import LumpedParams
    from mms_twin.run.frf import linear_response

    p = LumpedParams(gear_ratio=5.0, motor_inertia=0.05, load_inertia=1.0, mesh_stiffness=7e5,
                     mesh_damping=0.0, backlash_half_width=1e-3)
    f = np.geomspace(10, 2000, 4000)
    load, motor, mode = linear_response(p, f)
    assert mode == pytest.approx(math.sqrt(4 * 7e5 * (1 / 0.2 + 1 / 1.0)) / (2 * math.pi))
    assert f[np.argmax(np.abs(motor) * f**2)] == pytest.approx(mode, rel=0.01)  # undamped peak
    # low frequency: a rigid train of inertia J_m + 4 J_i under 4 n tau
    assert abs(load[0]) == pytest.approx(4 * 5.0 / (1.2 * (2 * math.pi * 10) ** 2), rel=0.01)


def test_model_frf_writes_a_bode_plot_and_the_twin_matches_the_lumped_plant(tmp_path):
    out = tmp_path / "frf.png"
    code, stdout, stderr = cli("model", "frf", "--seconds", "1.0", "--f-min", "5", "--f-max", "60",
                               "--offset", "1.0", "--out", out)
    assert code == 0, stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(out.with_suffix(".json").read_text())
    f = np.array(data["frequency_hz"])
    twin = np.array(data["twin_load"]["magnitude"], dtype=float)
    lumped = np.array(data["lumped_load"]["magnitude"], dtype=float)
    sel = (f > 8) & (f < 40) & np.isfinite(twin) & np.isfinite(lumped)
    assert sel.sum() >= 5
    # with a flank kept in contact the twin and the identified lumped plant agree
    assert np.median(np.abs(np.log(twin[sel] / lumped[sel]))) < 0.15
    assert "mesh mode" in stdout
    assert cli("model", "frf", "--f-max", "0.5")[0] == 2
