"""Report pieces in forked children (mms_twin.io.forked): only when this process is single-
threaded, every group done exactly once, a failed child's group done again here.

The forking cases run in a fresh interpreter started with the coordinator's environment (the
test process itself has BLAS and allocator threads, so it must never fork)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from mms_twin.io import forked

SRC = str(Path(forked.__file__).resolve().parents[2])


def _python(code: str, tmp_path: Path, env_extra: dict[str, str] | None = None) -> dict:
    caps = {k: v for variables in forked.COORDINATOR_ENV.values() for k, v in variables.items()}
    env = {**os.environ, **caps, **(env_extra or {}), "PYTHONPATH": SRC}
    out = tmp_path / "out.json"
    subprocess.run([sys.executable, "-c", textwrap.dedent(code), str(out)], env=env, check=True,
                   timeout=120)
    return json.loads(out.read_text())


_GROUPS = """
    import json, os, sys
    from pathlib import Path
    from mms_twin.io.forked import run_in_forks, single_threaded
    out, parent = Path(sys.argv[1]), os.getpid()
    tmp = out.parent

    def group(k, fail_in_child=False):
        def draw():
            if fail_in_child and os.getpid() != parent:
                raise RuntimeError("broken in the child")
            with open(tmp / f"g{k}.pid", "a") as fh:  # appended: a group done twice shows
                fh.write(f"{os.getpid()}\\n")
        return draw
"""


def test_groups_run_at_once_in_children_of_a_single_threaded_process(tmp_path):
    result = _python(_GROUPS + """
    alone = single_threaded()
    n = run_in_forks([group(0), group(1), group(2)])
    pids = {k: (tmp / f"g{k}.pid").read_text().split() for k in range(3)}
    json.dump({"alone": alone, "n": n, "parent": parent, "pids": pids}, open(out, "w"))
    """, tmp_path)
    assert result["alone"] is True
    assert result["n"] == 2
    pids = {k: [int(p) for p in v] for k, v in result["pids"].items()}
    assert all(len(v) == 1 for v in pids.values())  # each group exactly once
    assert pids["0"] == [result["parent"]]
    assert len({pids["1"][0], pids["2"][0], result["parent"]}) == 3  # two other processes


def test_a_group_whose_child_fails_is_done_again_here(tmp_path):
    result = _python(_GROUPS + """
    n = run_in_forks([group(0), group(1, fail_in_child=True), group(2)])
    pids = {k: (tmp / f"g{k}.pid").read_text().split() for k in range(3)}
    json.dump({"n": n, "parent": parent, "pids": pids}, open(out, "w"))
    """, tmp_path)
    assert result["n"] == 1
    assert [int(p) for p in result["pids"]["1"]] == [result["parent"]]  # once, by the parent
    assert int(result["pids"]["2"][0]) != result["parent"]


def test_a_native_thread_python_does_not_know_of_keeps_everything_here(tmp_path):
    result = _python(_GROUPS + """
    import threading
    import pyarrow  # with its allocator's background thread, which Python does not see
    threads = (threading.active_count(), len(os.listdir("/proc/self/task")))
    alone = single_threaded()
    n = run_in_forks([group(0), group(1)])
    json.dump({"threads": threads, "alone": alone, "n": n, "parent": parent,
               "pids": [(tmp / f"g{k}.pid").read_text().split() for k in range(2)]}, open(out, "w"))
    """, tmp_path, env_extra={"JE_ARROW_MALLOC_CONF": "background_thread:true"})
    assert result["threads"][0] == 1 and result["threads"][1] > 1  # the case under test
    assert result["alone"] is False and result["n"] == 0
    assert result["pids"] == [[str(result["parent"])]] * 2


def test_a_python_thread_keeps_the_groups_in_this_process(tmp_path):
    release = threading.Event()
    thread = threading.Thread(target=release.wait)
    thread.start()
    try:
        assert not forked.single_threaded()
        done: list[int] = []
        assert forked.run_in_forks([lambda: done.append(os.getpid()), lambda: done.append(os.getpid())]) == 0
        assert done == [os.getpid(), os.getpid()]
    finally:
        release.set()
        thread.join()


def test_an_error_in_a_group_run_here_propagates():
    def broken() -> None:
        raise ValueError("no plot")

    with pytest.raises(ValueError, match="no plot"):
        forked.run_in_forks([broken])


def test_the_sweep_report_draws_the_same_files_in_two_processes(tmp_path):
    """The plots of a 1-D and a 2-D sweep, drawn by two processes (forked) and by one: the same
    bytes, and the forked case really used a child."""
    result = _python("""
    import json, sys
    from pathlib import Path
    from mms_twin.io import sweep_report
    out = Path(sys.argv[1]); tmp = out.parent
    used = []
    run = sweep_report.run_split
    sweep_report.run_split = lambda plots, processes: used.append(run(plots, processes)) or used[-1]
    metrics = ["steady_rms_error", "bias_impulse", "control_energy"]
    def rows(axes):
        out = []
        for i, a in enumerate([0.1, 0.2, 0.4]):
            for j, b in enumerate([1.0, 2.0] if len(axes) == 2 else [None]):
                for c in ["proposed", "dsc-fof"]:
                    values = {"a": a, **({"b": b} if b is not None else {})}
                    out.append({**values, "controller": c, "status": "ok",
                                **{f"metric:{m}": (1 + i + 2 * (j or 0)) * (1.5 if c == "proposed" else 1.0) * (k + 1)
                                   for k, m in enumerate(metrics)}})
        return out
    same = {}
    for axes in (["a"], ["a", "b"]):
        files = {}
        for processes in (1, 2):
            d = tmp / f"{len(axes)}d-{processes}"; d.mkdir()
            paths = sweep_report.write_sweep_report(d, rows(axes), axes=axes, controllers=["proposed", "dsc-fof"],
                                                    metrics=metrics, title="t", n_seeds=1, command="c",
                                                    processes=processes)
            files[processes] = {k: Path(p).read_bytes() for k, p in paths.items()}
        same[len(axes)] = {"names": sorted(files[1]), "equal": files[1] == files[2]}
    json.dump({"used": used, "same": same}, open(out, "w"))
    """, tmp_path)
    assert result["used"] == [0, 1, 0, 1]  # in one process, then one child (two groups)
    for dims, case in result["same"].items():
        assert case["equal"], dims
        assert len([n for n in case["names"] if n != "markdown"]) == 3


def _command_with_spy(argv: list[str], tmp_path: Path) -> dict:
    """``mms-twin ARGV`` in a fresh interpreter without the coordinator caps set from outside;
    returns its exit code and, per report, whether the process was single-threaded, how many
    groups of plots it had and how many ran in children."""
    out = tmp_path / "out.json"
    code = f"""
    import json, sys
    from mms_twin.io import forked  # light: what the command imports later binds the spy
    seen = []
    run = forked.run_in_forks
    def spy(groups):
        seen.append({{"alone": forked.single_threaded(), "groups": len(groups)}})
        seen[-1]["children"] = run(groups)
        return seen[-1]["children"]
    forked.run_in_forks = spy
    from mms_twin.cli import main
    assert "numpy" not in sys.modules
    json.dump({{"code": main({argv!r}), "seen": seen}}, open({str(out)!r}, "w"))
    """
    env = {k: v for k, v in os.environ.items() if not any(k in v_ for v_ in forked.COORDINATOR_ENV.values())}
    subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env={**env, "PYTHONPATH": SRC},
                   check=True, timeout=300)
    return json.loads(out.read_text())


SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper_sine.toml"


def test_a_sweep_with_two_jobs_stays_single_threaded_and_forks_its_plots(tmp_path):
    """End to end: the ``mms-twin sweep --jobs 2`` process, which coordinates, has no thread of
    its own when its report starts, so the plots are drawn in two processes."""
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(f'scenario = "{SCENARIO}"\ncontrollers = ["proposed"]\nseeds = 1\n'
                          '[set]\nduration = 0.05\n[grid]\n"reference.amplitude" = [0.3, 0.5]\n')
    result = _command_with_spy(["sweep", str(sweep_file), "--out", str(tmp_path / "sweep"), "--jobs", "2",
                                "--quiet"], tmp_path)
    assert result["code"] == 0
    assert result["seen"] == [{"alone": True, "groups": 2, "children": 1}]
    assert sorted(p.name for p in (tmp_path / "sweep").glob("*.png")) == sorted(
        f"{m}.png" for m in ("steady_rms_error", "steady_max_abs_error", "bias_impulse", "flank_changes"))


def test_the_comparison_plots_are_the_same_files_drawn_in_three_processes(tmp_path):
    """compare's report: error, reversal and metrics plots, one process against three (forked)."""
    result = _python("""
    import json, sys
    from pathlib import Path
    import numpy as np
    from mms_twin.io import report
    from mms_twin.io.metrics import compute_metrics
    from mms_twin.io.trace import motor_columns, standard_columns
    out = Path(sys.argv[1]); tmp = out.parent
    used = []
    run = report.run_split
    report.run_split = lambda plots, processes: used.append(run(plots, processes)) or used[-1]
    t = np.arange(1500) * 1e-3
    results = {}
    for k, name in enumerate(["pid", "proposed"]):
        tr = {c: np.zeros(t.size) for c in standard_columns([])}
        tr.update(time=t, reference_velocity=np.cos(2 * np.pi * t), envelope=5e-3 * np.exp(-2 * t) + 1e-3,
                  error=(k + 1) * 1e-3 * np.sin(7 * t))
        for i, col in enumerate(motor_columns("motor{i}_torque")):
            tr[col] = np.sin(2 * np.pi * t + i)
        for col in motor_columns("z{i}"):
            tr[col] = 2e-3 * np.sin(2 * np.pi * t)
        results[name] = (compute_metrics(tr, backlash_half_width=1e-3, steady_start=0.5, control_period=1e-3), tr)
    files = {}
    for processes in (1, 3):
        d = tmp / f"p{processes}"
        paths = report.write_comparison(d, results, scenario_name="s", backlash_half_width=1e-3,
                                        command="c", processes=processes)
        files[processes] = {k: Path(p).read_bytes().hex() for k, p in paths.items() if k.endswith("_plot")}
    json.dump({"used": used, "equal": files[1] == files[3], "plots": sorted(files[1])}, open(out, "w"))
    """, tmp_path)
    assert result["used"] == [0, 2]  # in one process, then two children
    assert result["equal"] and result["plots"] == ["error_plot", "metrics_plot", "reversal_plot"]


def test_a_comparison_with_two_jobs_stays_single_threaded_and_forks_its_plots(tmp_path):
    """End to end: ``mms-twin compare --jobs 2`` reads the runs' traces and draws its three plots
    in more than one process (reading a trace starts no pyarrow thread pool)."""
    result = _command_with_spy(["compare", str(SCENARIO), "--controllers", "pid,proposed", "--duration", "0.05",
                                "--out", str(tmp_path / "cmp"), "--jobs", "2", "--quiet"], tmp_path)
    assert result["code"] in (0, 1)  # 1: a --check bound of the short run, not the point here
    assert result["seen"] == [{"alone": True, "groups": 2, "children": 1}]
    assert sorted(p.name for p in (tmp_path / "cmp").glob("*.png")) == ["error.png", "metrics.png", "reversal.png"]


def test_the_coordinator_caps_only_libraries_not_loaded_yet_and_keep_what_the_user_set(monkeypatch):
    environ = {k: v for k, v in os.environ.items()
               if not any(k in variables for variables in forked.COORDINATOR_ENV.values())}
    monkeypatch.setattr(os, "environ", environ)
    monkeypatch.delitem(sys.modules, "pyarrow", raising=False)  # as if not imported yet
    forked.prepare_coordinator()
    assert "OPENBLAS_NUM_THREADS" not in environ  # numpy is loaded here: too late to act
    assert environ["JE_ARROW_MALLOC_CONF"] == "background_thread:false"
    environ["JE_ARROW_MALLOC_CONF"] = "narenas:2"
    forked.prepare_coordinator()
    assert environ["JE_ARROW_MALLOC_CONF"] == "narenas:2"
