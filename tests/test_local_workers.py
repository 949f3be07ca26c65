"""Local workers of sweep and compare: forks of one warmed, single-threaded fork server.

The functions the workers run are in this module, which imports nothing heavy at its top, so
what a worker has imported is what the fork server and the run gave it, not this test.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mms_twin.run import executor
from mms_twin.run.worker import THREAD_CAPS, server_environment

_HEAVY = ("rerun", "pyarrow", "matplotlib")
ONLY_THE_WATCH = {"os": 2, "python": sorted(["MainThread", executor.WATCH_THREAD])}


def _threads() -> dict:
    """The OS threads of this process (native ones included) and the Python threads' names."""
    import threading

    return {"os": len(os.listdir("/proc/self/task")), "python": sorted(t.name for t in threading.enumerate())}


def _state() -> dict:
    """What a worker process looks like before it runs anything of its own."""
    import mms_twin
    from mms_twin._jit import DeferredKernel
    from mms_twin.plant import period

    return {
        "pid": os.getpid(),
        "ppid": os.getppid(),
        "threads": _threads(),
        "heavy": sorted(m for m in _HEAVY if m in sys.modules),
        "kernel_loaded": not isinstance(vars(period)["run_period"], DeferredKernel),
        "package": mms_twin.__file__,
    }


def _state_after_run(run_id: str, scenario: dict, run_dir: str) -> dict:
    from mms_twin.run.sweep import _run_task

    result = _run_task(run_id, scenario, run_dir)
    return {"status": result["status"], "threads": _threads(),
            "heavy": sorted(m for m in _HEAVY if m in sys.modules)}


@pytest.mark.slow
def test_local_workers_are_forks_of_one_warmed_single_threaded_server():
    states = dict(executor.map_unordered(_state, {k: () for k in range(6)}, jobs=2))
    server = executor.worker_server_pid()
    assert server is not None and server != os.getpid()
    import mms_twin

    for state in states.values():
        assert state["ppid"] == server  # forked by the server, not spawned by this process
        assert state["kernel_loaded"]  # the server loaded the compiled kernels: no worker does
        assert state["threads"] == ONLY_THE_WATCH  # no BLAS, OpenMP or allocator threads
        assert state["heavy"] == []
        assert state["package"] == mms_twin.__file__  # the same code as this process
    assert len({s["pid"] for s in states.values()}) <= 2  # one pool of two workers did all six
    # a second pool forks from the same server (started once per process)
    again = dict(executor.map_unordered(_state, {0: (), 1: ()}, jobs=2))
    assert {s["ppid"] for s in again.values()} == {server}


@pytest.mark.slow
def test_a_sweep_run_without_trace_or_recording_loads_no_rerun_pyarrow_or_matplotlib(tmp_path):
    from mms_twin.run.scenario import parse_scenario

    scenario = parse_scenario({"name": "probe", "duration": 0.05, "plant": {"kind": "lumped"},
                               "outputs": {"trace": False, "recording": False, "quicklook": False}})
    tasks = {k: (f"r{k}", scenario.resolved(), str(tmp_path / f"r{k}")) for k in range(2)}
    for state in dict(executor.map_unordered(_state_after_run, tasks, jobs=2)).values():
        assert state["status"] == "ok"
        assert state["heavy"] == [] and state["threads"] == ONLY_THE_WATCH


def test_the_fork_server_gets_thread_caps_unless_set_and_this_package_first_on_its_path():
    root = str(Path(executor.__file__).resolve().parents[2])
    updates = server_environment({"OMP_NUM_THREADS": "3", "PYTHONPATH": "/elsewhere"})
    assert "OMP_NUM_THREADS" not in updates  # what the user set stays
    assert all(updates[k] == "1" for k in THREAD_CAPS if k != "OMP_NUM_THREADS")
    assert updates["PYTHONPATH"].split(os.pathsep) == [root, "/elsewhere"]
    assert "PYTHONPATH" not in server_environment({"PYTHONPATH": root})


@pytest.mark.parametrize("jobs, started", [("2", True), ("1", False)])
def test_the_sweep_command_starts_the_workers_before_it_validates_the_sweep(tmp_path, monkeypatch,
                                                                            jobs, started):
    from mms_twin.cli import main
    from mms_twin.run import sweep_spec

    calls = []
    monkeypatch.setattr(executor, "start_local_workers", lambda: calls.append("start"))

    def load_sweep(path):
        calls.append("validate")
        raise sweep_spec.SweepError(str(path), "scenario", "stop here")

    monkeypatch.setattr(sweep_spec, "load_sweep", load_sweep)
    assert main(["sweep", str(tmp_path / "s.toml"), "--jobs", jobs]) == 2
    assert calls == (["start", "validate"] if started else ["validate"])


def _park(pid_dir: str) -> None:
    """A task that announces its worker and then would run for a minute."""
    Path(pid_dir, str(os.getpid())).touch()
    time.sleep(60)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.slow
def test_workers_and_their_server_exit_when_the_sweep_process_is_killed(tmp_path):
    code = ("import sys; sys.path.insert(0, sys.argv[2]); from mms_twin.run import executor; "
            "import test_local_workers as t; "
            "print(executor.worker_server_pid() if executor.start_local_workers() is None else '', flush=True); "
            "list(executor.map_unordered(t._park, {k: (sys.argv[1],) for k in range(2)}, jobs=2))")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path), str(Path(__file__).parent)],
                            stdout=subprocess.PIPE, text=True)
    server = int(proc.stdout.readline())
    deadline = time.monotonic() + 60
    while len(list(tmp_path.iterdir())) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    workers = [int(p.name) for p in tmp_path.iterdir()]
    assert len(workers) == 2 and all(map(_alive, workers)), "the workers did not start"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 30  # a bound on waiting, not a timing claim: parked for 60 s
    while any(map(_alive, [*workers, server])) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(map(_alive, workers)), "orphaned workers still run their tasks"
    assert not _alive(server), "the fork server outlived its parent"



_PRELOAD_PROBE = """
import sys, threading
from mms_twin.run import executor

done = list(executor.map_unordered(abs, {{k: (-k,) for k in range(2)}}, jobs={jobs},
                                   preload=("matplotlib.figure",)))
left = [t.name for t in threading.enumerate()].count(executor.PRELOAD_THREAD)
print(len(done), "matplotlib.figure" in sys.modules, left)
"""


@pytest.mark.slow
@pytest.mark.parametrize("jobs", [1, 2])
def test_the_caller_imports_its_report_modules_while_the_workers_run(jobs):
    # a fresh interpreter: this one may have imported matplotlib already
    env = {**os.environ, "PYTHONPATH": str(Path(executor.__file__).parents[2])}
    out = subprocess.run([sys.executable, "-c", _PRELOAD_PROBE.format(jobs=jobs)], capture_output=True,
                         text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    # with workers, imported on a thread meanwhile and the thread joined when the map ends; in
    # this process (jobs 1) there is no waiting to fill, so nothing is imported
    assert out.stdout.split() == ["2", str(jobs > 1), "0"]
