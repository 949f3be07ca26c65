"""Start-up (docs/plant.md, "Start-up"): what a run has loaded by its first tick, the recording
made after the loop, numba set up without scipy.linalg, the kernels loaded from the cache.

Nothing here times anything: each test checks which modules, files and cache entries exist at
a point of the run, which a regression (rerun back before the first tick, a kernel compiled
every run) would change.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mms_twin.run.startup import FIRST_TICK_ENV, WATCHED_MODULES, probe_first_tick

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg",
       "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}


def _scenario(directory: Path, *, duration: float, plant: str = "lumped", recording: bool = True) -> Path:
    path = directory / "tiny.toml"
    path.write_text(
        f'name = "tiny"\nduration = {duration}\nseed = 3\ncontroller = "proposed"\n'
        f'[plant]\nkind = "{plant}"\n[reference]\nkind = "sine"\namplitude = 0.2\nfrequency = 1.0\n'
        f"[outputs]\nrecording = {str(recording).lower()}\ntrace = true\n"
    )
    return path


@pytest.mark.slow
def test_the_default_run_reaches_its_first_tick_without_rerun_matplotlib_pyarrow_or_scipy_linalg(tmp_path):
    """The shipped scenario on the twin, recording and quicklook on (every output): at the end
    of the first tick the process has imported numba and mujoco (the probe sees real imports)
    but none of the packages that only the outputs need; the outputs are still all written."""
    record = tmp_path / "first_tick.json"
    out = tmp_path / "run"
    before = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "mms_twin.cli", "run", str(ROOT / "scenarios" / "paper_sine.toml"),
         "--duration", "0.005", "--out", str(out), "--quiet"],
        env={**ENV, FIRST_TICK_ENV: str(record)}, capture_output=True, text=True, timeout=300,
    )
    after = time.monotonic()
    assert proc.returncode == 0, proc.stderr
    first = json.loads(record.read_text())
    assert before < first["monotonic"] < after, "the probe reads the system-wide monotonic clock"
    loaded = set(first["modules"])
    assert {"numpy", "mujoco", "numba", "pydantic"} <= loaded
    assert not loaded & {"rerun", "matplotlib", "pyarrow", "scipy.linalg"}, loaded
    assert sorted(p.name for p in out.iterdir()) == ["quicklook.png", "recording.rrd", "summary.json", "trace.parquet"]
    assert (out / "recording.rrd").stat().st_size > 0


class _RecordingSink:
    """Stands in for RerunSink: notes when it was made (plant ticks so far) and what it got."""

    made_after_ticks: list[int] = []
    chunks: list[dict] = []
    ticks = 0

    def __init__(self, **kwargs):
        type(self).made_after_ticks.append(type(self).ticks)
        self.recording_path = kwargs["recording_path"]
        self.stream_error = None

    def send_chunk(self, columns):
        type(self).chunks.append({k: np.array(v) for k, v in columns.items()})

    def set_properties(self, properties, *, name=None):
        pass

    def close(self):
        Path(self.recording_path).write_bytes(b"rrd")


@pytest.mark.parametrize("live", [False, True], ids=["file_only", "live"])
def test_a_file_recording_is_made_after_the_loop_from_every_row_and_a_live_one_before(live, tmp_path, monkeypatch):
    import mms_twin.io.rerun_sink as rerun_sink
    from mms_twin.plant.lumped import LumpedPlant
    from mms_twin.run.runner import execute
    from mms_twin.run.scenario import load_scenario

    sink = type("Sink", (_RecordingSink,), {"made_after_ticks": [], "chunks": [], "ticks": 0})
    monkeypatch.setattr(rerun_sink, "RerunSink", sink)
    step = LumpedPlant.step

    def counted(self, *args, **kwargs):
        sink.ticks += 1
        return step(self, *args, **kwargs)

    monkeypatch.setattr(LumpedPlant, "step", counted)
    import mms_twin.run.runner as runner

    monkeypatch.setattr(runner, "RECORD_BLOCK_TICKS", 2000)  # several blocks in a short run
    scenario = load_scenario(_scenario(tmp_path, duration=4.5))  # 4500 ticks: blocks of 2000 (file)
    run = execute(scenario, out_dir=tmp_path, recording=True, spawn=live, quiet=True)
    n = len(run.trace["time"])
    assert n == 4500 and sink.ticks == n
    assert sink.made_after_ticks == ([0] if live else [n]), "live: before the first tick; file: after the last"
    assert run.summary["files"]["recording"] == "recording.rrd" and run.summary["sink_errors"] == []
    sent = {name: np.concatenate([c[name] for c in sink.chunks]) for name in sink.chunks[0]}
    assert sent.keys() == run.trace.keys()
    for name, column in run.trace.items():  # every row once, in order, bit for bit
        assert np.array_equal(sent[name], column, equal_nan=True), name
    if not live:
        assert [len(c["time"]) for c in sink.chunks] == [2000, 2000, 500], "blocks of RECORD_BLOCK_TICKS"


def test_the_probe_writes_once_and_leaves_the_plant_and_the_trace_unchanged(tmp_path, monkeypatch):
    from mms_twin.run.build import make_plant
    from mms_twin.run.runner import execute
    from mms_twin.run import fused
    from mms_twin.run.scenario import load_scenario

    blocks = []
    run_blocks = fused.FusedTicks.run
    def run(self, start, stop, measurement):  # blocks that run ticks (not the warm-up's empty one)
        if stop > start:
            blocks.append(start)
        return run_blocks(self, start, stop, measurement)

    monkeypatch.setattr(fused.FusedTicks, "run", run)
    scenario = load_scenario(_scenario(tmp_path, duration=0.05, plant="twin", recording=False))
    plain = execute(scenario, quiet=True).trace
    record = tmp_path / "first_tick.json"
    monkeypatch.setenv(FIRST_TICK_ENV, str(record))
    plain_blocks, blocks[:] = list(blocks), []
    probed = execute(scenario, quiet=True).trace
    assert blocks == plain_blocks == [1], "probed or not, the run takes the compiled blocks from tick 1"
    first = json.loads(record.read_text())
    assert set(first) == {"monotonic", "process_time", "modules"}
    assert set(first["modules"]) <= set(WATCHED_MODULES) and "numpy" in first["modules"]
    assert plain.keys() == probed.keys()
    for name in plain:
        assert np.array_equal(plain[name], probed[name], equal_nan=True), name

    plant = make_plant(scenario)
    probe_first_tick(plant)
    assert "step" in vars(plant)
    plant.reset(np.random.default_rng(0))
    record.unlink()
    plant.step(np.zeros(4))
    assert record.is_file()
    record.unlink()
    plant.step(np.zeros(4))
    assert not record.exists(), "written once"
    monkeypatch.delenv(FIRST_TICK_ENV)
    plant = make_plant(scenario)
    probe_first_tick(plant)
    assert "step" not in vars(plant), "without the variable nothing is wrapped"


_NUMBA_CHILD = """
import importlib.util, sys
import numpy as np
from mms_twin.plant.friction import FrictionSpec, _friction_vector, pack
_friction_vector(pack(FrictionSpec()), np.full(3, 0.1), np.zeros(3), 1e-4, np.zeros(3))
import numba, numba.np.arraymath as arraymath
after_kernel = "scipy.linalg" in sys.modules
have_blas = arraymath._HAVE_BLAS
@numba.njit
def dot(a, b):
    return np.dot(a, b)
a = np.arange(5.0)
print(after_kernel, have_blas == (importlib.util.find_spec("scipy") is not None), dot(a, a) == np.dot(a, a),
      "scipy.linalg" in sys.modules or importlib.util.find_spec("scipy") is None)
"""


def test_numba_is_set_up_without_scipy_linalg_and_still_uses_blas_for_a_later_kernel():
    """The first kernel call does not import scipy.linalg; numba's BLAS flag is what its own
    probe would find, so a kernel compiled afterwards with np.dot takes numba's BLAS path (and
    imports scipy.linalg then)."""
    proc = subprocess.run([sys.executable, "-c", _NUMBA_CHILD], env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["False", "True", "True", "True"], proc.stdout


_CACHE_CHILD = """
import json, sys
from mms_twin.run.runner import execute
from mms_twin.run.scenario import load_scenario
from mms_twin.plant import twin, sensors, friction, period
from mms_twin.control import bias_torque, chd, dsc, wesn
from mms_twin.run import fused
execute(load_scenario(sys.argv[1]), quiet=True)
stats = {}
for module in (twin, sensors, friction, period, bias_torque, chd, dsc, wesn, fused):
    for name, k in vars(module).items():
        d = getattr(k, "_dispatcher", k)  # a kernel never called is still deferred
        if hasattr(d, "stats") and hasattr(d, "py_func"):
            stats[module.__name__.rsplit(".", 1)[-1] + "." + name] = [
                sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values())]
print(json.dumps(stats))
"""


@pytest.mark.slow
def test_a_second_run_loads_every_kernel_from_the_cache(tmp_path):
    """With an empty cache the first run compiles (misses); the next process finds every
    kernel of the twin and of ``proposed`` in the cache (hits, no miss): nothing compiles on
    the path to the first tick of a second run."""
    scenario = _scenario(tmp_path, duration=0.003, plant="twin", recording=False)
    env = {**ENV, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    runs = []
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", _CACHE_CHILD, str(scenario)], env=env,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    cold, warm = runs
    # Called from Python per tick (the twin's compiled period: tests/test_capi.py checks that
    # it is the path taken on this MuJoCo).
    # The loop's compiled blocks (run/fused.py) from tick 1.
    entry = ("period.run_period", "period.read_state", "dsc._dsc_tick", "fused.run_ticks")
    assert all(cold[k][1] > 0 for k in entry if k in cold) and all(k in cold for k in entry), cold
    assert all(warm[k][0] > 0 for k in entry), warm
    assert all(misses == 0 for _, misses in warm.values()), f"compiled again in a second process: {warm}"


_EXIT_CHILD = """
import atexit, gc, sys
import mms_twin.cli as cli
atexit.register(lambda: print("at exit: frozen", gc.get_freeze_count() > 0, flush=True))
sys.argv = ["mms-twin", "list", "controllers"]
cli.console_main()
"""


def test_the_console_script_freezes_the_collector_only_on_its_way_out(capsys):
    """``mms-twin`` exits through console_main, which freezes the garbage collector after the
    command (its shutdown passes over numba's objects cost more than the run's own ending);
    atexit handlers still run; main() itself, called in-process, leaves the collector alone."""
    import tomllib

    from mms_twin.cli import main

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["mms-twin"] == "mms_twin.cli:console_main"
    proc = subprocess.run([sys.executable, "-c", _EXIT_CHILD], env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "at exit: frozen True", proc.stdout
    import gc

    before = gc.get_freeze_count()
    assert main(["list", "controllers"]) == 0
    capsys.readouterr()
    assert gc.get_freeze_count() == before


class _InterruptedSink(_RecordingSink):
    """A file sink that gets SIGTERM while its second chunk is sent (after the loop)."""

    def send_chunk(self, columns):
        from mms_twin.exit_codes import Terminated

        super().send_chunk(columns)
        if len(type(self).chunks) == 2:
            raise Terminated()

    def abort(self):
        type(self).aborted = True


def test_a_signal_while_the_file_is_written_after_the_loop_keeps_the_results(tmp_path, monkeypatch, capsys):
    """The loop completed; SIGTERM comes while the recording is written after it: the summary
    and the whole trace are written, the recording is dropped and listed in sink_errors, and
    the exit code says the run was terminated (143)."""
    import pyarrow.parquet as pq

    import mms_twin.io.rerun_sink as rerun_sink
    from mms_twin.cli import main
    from mms_twin.exit_codes import ExitCode

    import mms_twin.run.runner as runner

    sink = type("Sink", (_InterruptedSink,), {"made_after_ticks": [], "chunks": [], "ticks": 0, "aborted": False})
    monkeypatch.setattr(rerun_sink, "RerunSink", sink)
    monkeypatch.setattr(runner, "RECORD_BLOCK_TICKS", 2000)  # the signal comes in the second block
    out = tmp_path / "out"
    code = main(["run", str(_scenario(tmp_path, duration=4.5)), "--out", str(out), "--quiet"])
    stderr = capsys.readouterr().err
    assert code == ExitCode.TERMINATED
    assert sink.aborted and len(sink.chunks) == 2
    s = json.loads((out / "summary.json").read_text())
    assert s["termination"] == "completed" and s["files"]["recording"] is None
    assert s["sink_errors"] == [{"sink": "recording.rrd", "when": "at t = 4.000 s", "reason": "interrupted (SIGTERM)"}]
    assert "the results are complete without it" in stderr
    assert pq.read_table(out / "trace.parquet").num_rows == 4500
    assert sorted(p.name for p in out.iterdir()) == ["quicklook.png", "summary.json", "trace.parquet"]
