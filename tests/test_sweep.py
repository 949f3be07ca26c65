"""mms-twin sweep: sweep files, validation, content-addressed resumable runs, executors, results."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from unittest import mock

import pyarrow.parquet as pq
import pytest

from mms_twin.cli import main
from mms_twin.io.sweep_report import read_results_table
from mms_twin.plant.base import PlantDivergedError
from mms_twin.plant.lumped import LumpedPlant
from mms_twin.run import runner as runner_module
from mms_twin.run.executor import WorkerLost, map_unordered
from mms_twin.run.sweep import run_sweep
from mms_twin.run.sweep_progress import SweepProgress
from mms_twin.run.sweep_spec import SweepError, load_sweep

BASE = """
duration = 0.3
seed = 5
[plant]
kind = "lumped"
[plant.sensors]
motor_noise_std = 2e-4
load_noise_std = 5e-5
[plant.friction_load]
model = "stribeck"
coulomb = 0.8
static = 1.2
viscous = 0.5
[reference]
kind = "sine"
amplitude = 0.2
frequency = 1.0
"""

SWEEP = """
scenario = "base.toml"
controllers = ["pid", "proposed"]
seeds = 2
seed = 3
metrics = ["rms_error", "control_energy"]
[grid]
"reference.amplitude" = [0.1, 0.2]
"""


def write_sweep(tmp_path: Path, text: str = SWEEP, base: str = BASE, name: str = "s.toml") -> Path:
    (tmp_path / "base.toml").write_text(base)
    path = tmp_path / name
    path.write_text(text)
    return path


def quiet_run(sweep, out, **kw):
    return run_sweep(sweep, out_dir=out, log=lambda _: None, progress_stream=io.StringIO(), **kw)


def metric_rows(path: Path) -> dict[str, dict]:
    rows = read_results_table(path / "results.parquet")
    keys = ("rms_error", "max_abs_error", "control_energy", "bias_impulse", "flank_changes", "status")
    return {r["run_id"]: {k: r[k] for k in keys} for r in rows}


# -- the sweep file ------------------------------------------------------------------------------


def test_a_sweep_file_expands_into_points_controllers_and_child_seeds(tmp_path):
    text = SWEEP + 'friction = { scale = ["plant.friction_load.coulomb", "plant.friction_load.static"], values = [0.5, 2.0] }\n'
    sweep = load_sweep(write_sweep(tmp_path, text))
    assert sweep.axes == ("reference.amplitude", "friction")
    assert len(sweep.points) == 4 and len(sweep.runs) == 4 * 2 * 2
    # child seeds: from the master seed, distinct, the same for every point and controller
    assert len(set(sweep.seeds)) == 2 and 3 not in sweep.seeds
    assert load_sweep(tmp_path / "s.toml").seeds == sweep.seeds
    assert {r.seed for r in sweep.runs} == set(sweep.seeds)
    other = load_sweep(write_sweep(tmp_path, text.replace("seed = 3", "seed = 4"), name="t.toml"))
    assert set(other.seeds).isdisjoint(sweep.seeds)
    # the overrides reach the resolved scenario; scale multiplies the base value
    run = next(r for r in sweep.runs if r.values == {"reference.amplitude": 0.2, "friction": 2.0})
    assert run.scenario["reference"]["amplitude"] == 0.2
    assert run.scenario["plant"]["friction_load"]["coulomb"] == pytest.approx(1.6)
    assert run.scenario["plant"]["friction_load"]["static"] == pytest.approx(2.4)
    assert run.scenario["plant"]["friction_load"]["viscous"] == 0.5
    assert run.scenario["seed"] in sweep.seeds and run.scenario["controller"] in ("pid", "proposed")
    # content addresses: one per distinct run, stable across loads, blind to outputs
    assert len({r.run_id for r in sweep.runs}) == len(sweep.runs)
    assert [r.run_id for r in load_sweep(tmp_path / "s.toml").runs] == [r.run_id for r in sweep.runs]
    recorded = load_sweep(write_sweep(tmp_path, text + "[outputs]\ntrace = true\n", name="u.toml"))
    assert [r.run_id for r in recorded.runs] == [r.run_id for r in sweep.runs]
    assert recorded.runs[0].scenario["outputs"]["trace"] is True


def test_monte_carlo_samples_lie_in_their_ranges_and_repeat_for_the_same_master_seed(tmp_path):
    text = SWEEP + '[random]\ncount = 6\n"reference.frequency" = [0.5, 2.0]\nteeth = { set = ["plant.geometry.pinion_teeth"], range = [18, 22] }\n'
    sweep = load_sweep(write_sweep(tmp_path, text))
    assert len(sweep.points) == 2 * 6
    freqs = [p["reference.frequency"] for p in sweep.points]
    assert all(0.5 <= f <= 2.0 for f in freqs) and len(set(freqs)) == 6
    assert all(isinstance(p["teeth"], int) and 18 <= p["teeth"] <= 22 for p in sweep.points)
    assert [p["reference.frequency"] for p in load_sweep(tmp_path / "s.toml").points] == freqs


@pytest.mark.parametrize(
    ("grid", "named"),
    [
        ('"plant.geometry.circular_backlsh" = [1e-3]', "plant.geometry.circular_backlsh"),
        ('"plant.geometry.circular_backlash" = [1e-3, -1e-3]', "plant.geometry.circular_backlash"),
        ('"reference.amplitude" = []', "grid.reference.amplitude"),
        ('x = { scale = ["reference.kind"], values = [2.0] }', "grid.x"),
    ],
)
def test_a_bad_key_or_value_is_exit_2_naming_the_sweep_file_and_the_key(tmp_path, capsys, grid, named):
    path = write_sweep(tmp_path, SWEEP.replace('"reference.amplitude" = [0.1, 0.2]', grid))
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert str(path) in err and named in err
    assert not (tmp_path / "out").exists()  # nothing ran


# -- running -------------------------------------------------------------------------------------


def test_the_sweep_writes_one_row_per_run_with_axes_status_metrics_and_times(tmp_path):
    sweep = load_sweep(write_sweep(tmp_path))
    outcome = quiet_run(sweep, tmp_path / "out", jobs=1)
    assert outcome.exit_code == 0 and outcome.ran == 8
    table = pq.read_table(tmp_path / "out" / "results.parquet")
    for col in ("run_id", "reference.amplitude", "controller", "seed", "status", "rms_error",
                "steady_rms_error", "bias_impulse", "control_energy", "wall_time_s", "message"):
        assert col in table.column_names, col
    rows = table.to_pylist()
    assert len(rows) == 8 and {r["status"] for r in rows} == {"ok"}
    assert {r["run_id"] for r in rows} == {r.run_id for r in sweep.runs}
    assert all(r["wall_time_s"] > 0 and r["task_time_s"] >= r["wall_time_s"] for r in rows)
    # the amplitude matters: the error grows with it for both controllers
    for c in ("pid", "proposed"):
        by_amp = {r["reference.amplitude"]: r["control_energy"] for r in rows if r["controller"] == c and r["seed_index"] == 0}
        assert by_amp[0.2] > by_amp[0.1]
    resolved = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert [r["run_id"] for r in resolved["runs"]] == [r.run_id for r in sweep.runs]
    assert (tmp_path / "out" / "comparison.md").read_text().count("| 0.1 |") == 2  # two metric tables
    assert (tmp_path / "out" / "rms_error.png").stat().st_size > 0
    assert not any((tmp_path / "out" / "runs").glob("*/recording.rrd"))  # recording off by default


def test_a_points_metrics_equal_mms_twin_run_of_its_resolved_scenario(tmp_path):
    base = BASE.replace('kind = "lumped"', 'kind = "twin"').replace("duration = 0.3", "duration = 0.2")
    text = SWEEP.replace("seeds = 2", "seeds = 1").replace('["pid", "proposed"]', '["proposed"]')
    text = text.replace("[0.1, 0.2]", "[0.15]")
    sweep = load_sweep(write_sweep(tmp_path, text, base=base))
    quiet_run(sweep, tmp_path / "out", jobs=1)
    (row,) = read_results_table(tmp_path / "out" / "results.parquet")
    summary = tmp_path / "out" / "runs" / row["run_id"] / "summary.json"
    assert main(["run", str(summary), "--out", str(tmp_path / "again"), "--quiet"]) == 0
    again = json.loads((tmp_path / "again" / "summary.json").read_text())
    assert again["scenario"]["reference"]["amplitude"] == 0.15 and again["plant"] == "twin"
    for key, value in again["metrics"].items():
        if value is None:
            assert row[key] is None, key
        else:
            assert row[key] == value, key  # bit for bit


def test_a_diverging_or_raising_point_is_recorded_and_the_sweep_goes_on(tmp_path, monkeypatch):
    text = SWEEP.replace("seeds = 2", "seeds = 1").replace(
        '"reference.amplitude" = [0.1, 0.2]', '"plant.torque_limit" = [5.0, 6.0]')
    sweep = load_sweep(write_sweep(tmp_path, text))
    real = runner_module.run_scenario

    def flaky(scenario, **kw):
        if scenario.plant.torque_limit == 6.0 and scenario.controller == "pid":
            raise ValueError("synthetic failure")
        if scenario.plant.torque_limit == 6.0:  # the plant blows up on its first step
            blow_up = PlantDivergedError("synthetic blow-up", time=0.0, where="load")
            with mock.patch.object(LumpedPlant, "step", side_effect=blow_up):
                return real(scenario, **kw)
        return real(scenario, **kw)

    monkeypatch.setattr(runner_module, "run_scenario", flaky)  # imported by each run
    outcome = quiet_run(sweep, tmp_path / "out", jobs=1)
    status = {(r["plant.torque_limit"], r["controller"]): (r["status"], r["message"]) for r in outcome.rows}
    assert status[(5.0, "pid")][0] == "ok" and status[(5.0, "proposed")][0] == "ok"
    assert status[(6.0, "pid")][0] == "error" and "synthetic failure" in status[(6.0, "pid")][1]
    assert status[(6.0, "proposed")][0] == "diverged" and "synthetic" in status[(6.0, "proposed")][1]
    assert outcome.exit_code == 4
    # resume keeps ok and diverged, retries the error (now healthy)
    monkeypatch.undo()
    again = quiet_run(sweep, tmp_path / "out", jobs=1, resume=True)
    assert again.ran == 1 and again.reused == 3
    assert {r["status"] for r in again.rows} == {"ok", "diverged"}


def test_an_existing_sweep_directory_needs_resume(tmp_path):
    sweep = load_sweep(write_sweep(tmp_path, SWEEP.replace("[0.1, 0.2]", "[0.1]").replace("seeds = 2", "seeds = 1")))
    quiet_run(sweep, tmp_path / "out", jobs=1)
    with pytest.raises(SweepError, match="--resume"):
        quiet_run(sweep, tmp_path / "out", jobs=1)
    again = quiet_run(sweep, tmp_path / "out", jobs=1, resume=True)
    assert again.ran == 0 and again.reused == 2 and again.exit_code == 0


def _sweep_process(path: Path, out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src"), "RERUN_ANALYTICS": "0"}
    return subprocess.Popen([sys.executable, "-m", "mms_twin.cli", "sweep", str(path), "--out", str(out), *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_rows(out: Path, n: int, proc: subprocess.Popen, timeout: float = 120.0) -> list[Path]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = list((out / "runs").glob("*/row.json")) if (out / "runs").exists() else []
        if len(rows) >= n or proc.poll() is not None:
            return rows
        time.sleep(0.05)
    return rows


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT, signal.SIGTERM])
@pytest.mark.slow
def test_an_interrupted_sweep_resumes_with_only_the_missing_runs(tmp_path, sig):
    text = SWEEP.replace("[0.1, 0.2]", "[0.1, 0.15, 0.2]")
    # 12 twin runs of 2 s (~0.25 s each in the compiled loop): the signal lands mid-sweep even
    # when the machine is loaded and the row poll lags (0.5 s runs could all end before it)
    base = BASE.replace('kind = "lumped"', 'kind = "twin"').replace("duration = 0.3", "duration = 2.0")
    path = write_sweep(tmp_path, text, base=base)
    out = tmp_path / "out"
    proc = _sweep_process(path, out, "--jobs", "1")
    first = _wait_rows(out, 1, proc)
    assert first and proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == {signal.SIGKILL: -9, signal.SIGINT: 130, signal.SIGTERM: 143}[sig], err
    kept = {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/row.json")}
    assert 1 <= len(kept) < 12
    if sig != signal.SIGKILL:  # the partial table is written on the way out
        assert len(pq.read_table(out / "results.parquet")) == len(kept)
    outcome = quiet_run(load_sweep(path), out, jobs=1, resume=True)
    assert outcome.reused == len(kept) and outcome.ran == 12 - len(kept) and len(outcome.rows) == 12
    assert {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/row.json") if p.parent.name in kept} == kept


# -- executors -----------------------------------------------------------------------------------


def _die_once(marker: str, value: int) -> int:
    """Kills its worker process the first time (marker file absent), returns value after."""
    if not os.path.exists(marker):
        Path(marker).write_text("died")
        os._exit(9)
    return value * 2


def _always_die() -> None:
    os._exit(9)


@pytest.mark.slow
def test_a_lost_local_worker_is_replaced_and_its_runs_done(tmp_path):
    marker = str(tmp_path / "marker")
    tasks = {k: (marker, k) for k in range(4)}
    results = dict(map_unordered(_die_once, tasks, jobs=2))
    assert results == {k: 2 * k for k in range(4)}
    lost = dict(map_unordered(_always_die, {"a": ()}, jobs=2, max_restarts=1))
    assert isinstance(lost["a"], WorkerLost) and "died" in lost["a"].message


@pytest.mark.slow
def test_local_processes_and_a_dask_cluster_give_bit_identical_metrics(tmp_path):
    import distributed  # in the test extra: missing, it must fail, not skip
    sweep = load_sweep(write_sweep(tmp_path, SWEEP.replace("seeds = 2", "seeds = 1")))
    quiet_run(sweep, tmp_path / "inline", jobs=1)
    quiet_run(sweep, tmp_path / "pool", jobs=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=":0") as cluster:
        outcome = quiet_run(sweep, tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert outcome.exit_code == 0
    inline = metric_rows(tmp_path / "inline")
    assert len(inline) == 4 and all(r["status"] == "ok" for r in inline.values())
    assert metric_rows(tmp_path / "pool") == inline
    assert metric_rows(tmp_path / "dask") == inline


# -- progress ------------------------------------------------------------------------------------


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_bar_counts_runs_and_estimates_the_time_left():
    now = [0.0]
    stream = _Tty()
    bar = SweepProgress(4, stream=stream, clock=lambda: now[0])
    now[0] = 10.0
    bar.update("ok")
    assert "1/4 runs" in stream.getvalue() and "ETA 0:30" in stream.getvalue()
    now[0] = 20.0
    bar.update("diverged")
    assert bar.line().endswith("2/4 runs  1 failed  elapsed 0:20  ETA 0:20")
    plain = io.StringIO()
    quiet = SweepProgress(20, stream=plain, clock=lambda: now[0])
    for _ in range(20):
        quiet.update("ok")
    assert len(plain.getvalue().splitlines()) == 10 and "\r" not in plain.getvalue()


def test_a_two_axis_sweep_gets_heatmaps_per_controller_and_a_one_axis_sweep_lines(tmp_path):
    from mms_twin.io.sweep_report import write_sweep_report

    rows = [{"run_id": f"{a}{b}{c}{k}", "a": a, "b": b, "controller": c, "seed": k,
             "status": "ok" if (a, b) != (2, 20) else "diverged", "metric:rms_error": a * b * 1e-5 * (1 + k)}
            for a in (1, 2) for b in (10, 20) for c in ("pid", "proposed") for k in (0, 1)]
    (tmp_path / "two").mkdir()
    paths = write_sweep_report(tmp_path / "two", rows, axes=["a", "b"], controllers=["pid", "proposed"],
                               metrics=["rms_error"], title="t", n_seeds=2, command="CMD")
    assert paths["rms_error_heatmap"].stat().st_size > 0
    md = (tmp_path / "two" / "comparison.md").read_text()
    assert "| 1 | 10 | 0.15 | 0.15 |" in md  # mean over two seeds, in mrad
    assert "| 2 | 20 | div | div |" in md and "CMD" in md
    one = [r for r in rows if r["b"] == 10]
    (tmp_path / "one").mkdir()
    paths = write_sweep_report(tmp_path / "one", one, axes=["a"], controllers=["pid", "proposed"],
                               metrics=["rms_error"], title="t", n_seeds=2, command="CMD")
    assert paths["rms_error"].stat().st_size > 0


@pytest.mark.slow
def test_an_unreachable_scheduler_is_exit_2_in_one_line(tmp_path, capsys):
    import distributed  # noqa: F401 - in the test extra: missing, it must fail, not skip
    path = write_sweep(tmp_path, SWEEP.replace("seeds = 2", "seeds = 1").replace("[0.1, 0.2]", "[0.1]"))
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        code = main(["sweep", str(path), "--out", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert code == 2 and "--scheduler tcp://127.0.0.1:9" in err and len(err.strip().splitlines()) == 1


def test_sweep_quiet_prints_no_progress_but_names_failed_runs_and_the_result(tmp_path, capsys, monkeypatch):
    text = SWEEP.replace("seeds = 2", "seeds = 1")
    path = write_sweep(tmp_path, text)
    real = runner_module.run_scenario

    def flaky(scenario, **kw):
        if scenario.reference.amplitude == 0.2 and scenario.controller == "pid":
            raise ValueError("synthetic failure")
        return real(scenario, **kw)

    monkeypatch.setattr(runner_module, "run_scenario", flaky)  # imported by each run
    code = main(["sweep", str(path), "--out", str(tmp_path / "q"), "--jobs", "1", "--quiet"])
    out, err = capsys.readouterr()
    assert code == 4
    assert "runs;" not in out and "/3 runs" not in err and "/4 runs" not in err  # no opening line, no bar
    assert "synthetic failure" in err and "pid" in err  # the failed run is still named
    assert "4 runs" in out and "3 ok" in out and "1 failed" in out  # and the result
    code = main(["sweep", str(path), "--out", str(tmp_path / "loud"), "--jobs", "1"])
    out, err = capsys.readouterr()
    assert "runs;" in out and "4/4 runs" in err  # without --quiet: both
