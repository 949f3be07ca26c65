"""Start-up of a run: when its first tick ends, and what the process had loaded by then.

A run's fixed cost (interpreter, imports, scenario validation, model build, loading the
compiled kernels from numba's cache) is paid before its first control tick; docs/plant.md
("Start-up") gives the figures and what was taken off that path. Two tools measure it without
timing anything in tests:

- :func:`probe_first_tick`: with the environment variable :data:`FIRST_TICK_ENV` naming a file,
  a run writes to it, once its first tick has completed, one JSON object: ``monotonic``
  (``time.monotonic()``, s: the system-wide monotonic clock, so a parent process can subtract
  its own reading taken before it started the run), ``process_time`` (CPU s of the process so
  far) and ``modules`` (which of :data:`WATCHED_MODULES` were imported by then). Unset (the
  default), nothing is wrapped and nothing is written.
- :func:`measure_startup`: runs ``mms-twin run`` of a scenario in a child process with the
  probe and returns the seconds from just before the child was started to the end of its first
  tick, and to its exit; :func:`startup_rows` are ``mms-twin bench``'s rows (cached kernels,
  and an empty numba cache).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["FIRST_TICK_ENV", "WATCHED_MODULES", "measure_startup", "probe_first_tick", "startup_rows"]

FIRST_TICK_ENV = "MMS_TWIN_FIRST_TICK_FILE"
"""Environment variable: the file a run writes its first-tick record into (unset: none)."""

WATCHED_MODULES = ("matplotlib", "mujoco", "numba", "numpy", "pyarrow", "pydantic", "rerun", "scipy.linalg")
"""Modules whose presence at the first tick the probe reports (the heavy imports; plain
``scipy`` is imported by numba itself for its version check, cheaply)."""


def probe_first_tick(plant: Any) -> None:
    """If :data:`FIRST_TICK_ENV` is set, record the end of ``plant``'s first ``step`` there.

    The plant's bound ``step`` is shadowed by an instance attribute that writes the record
    once and then only forwards (the loop may hold the bound attribute for the whole run), so
    the plant, its results and the trace are untouched. It is marked ``first_tick_only``: the
    loop's compiled blocks (run/fused.py), which start after tick 0, may still be used, so the
    run takes the path it takes unprobed. Without the variable this returns at
    once and nothing is wrapped.
    """
    path = os.environ.get(FIRST_TICK_ENV)
    if not path:
        return
    step = plant.step
    written = False

    def first_step(*args: Any, **kwargs: Any) -> Any:
        nonlocal written
        out = step(*args, **kwargs)
        if written:
            return out
        written = True
        record = {
            "monotonic": time.monotonic(),
            "process_time": time.process_time(),
            "modules": sorted(m for m in WATCHED_MODULES if m in sys.modules),
        }
        Path(path).write_text(json.dumps(record) + "\n", encoding="utf-8")
        return out

    first_step.first_tick_only = True  # type: ignore[attr-defined]  # run/fused.py: blocks may bypass it after tick 0
    try:
        plant.step = first_step
    except AttributeError:  # a plant with __slots__: no probe (measurement only, never an error)
        pass


def measure_startup(
    scenario: str | os.PathLike[str],
    *,
    duration: float = 0.01,
    controller: str | None = None,
    env: dict[str, str] | None = None,
    extra_args: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Run ``mms-twin run SCENARIO --duration DURATION`` in a child process and time it.

    Parameters
    ----------
    scenario : path-like
        The scenario file.
    duration : float
        Simulated seconds, s (short: the run is start-up plus a few ticks).
    controller : str, optional
        Overrides the scenario's controller.
    env : dict, optional
        Extra environment variables for the child (e.g. ``NUMBA_CACHE_DIR`` for a cold cache).
    extra_args : tuple of str
        More ``mms-twin run`` arguments.

    Returns
    -------
    dict
        ``first_tick_s`` (wall s from just before the child was started to the end of its first
        tick), ``first_tick_cpu_s`` (the child's CPU s by then), ``exit_s`` (wall s to the
        child's exit), ``modules`` (:data:`WATCHED_MODULES` loaded at the first tick) and
        ``returncode``.

    Raises
    ------
    RuntimeError
        If the child wrote no first-tick record (it failed before its first tick); the message
        holds the last line of its stderr.
    """
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="mms-twin-startup-") as tmp:
        record_path = Path(tmp) / "first_tick.json"
        child_env = {**os.environ, **(env or {}), FIRST_TICK_ENV: str(record_path)}
        args = [sys.executable, "-m", "mms_twin.cli", "run", str(scenario), "--duration", repr(duration),
                "--out", str(Path(tmp) / "run"), "--quiet", *extra_args]
        if controller is not None:
            args += ["--controller", controller]
        start = time.monotonic()
        proc = subprocess.run(args, env=child_env, capture_output=True, text=True, check=False)
        end = time.monotonic()
        if not record_path.is_file():
            last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise RuntimeError(f"mms-twin run exited {proc.returncode} before its first tick: {last}")
        record = json.loads(record_path.read_text(encoding="utf-8"))
    return {
        "first_tick_s": record["monotonic"] - start,
        "first_tick_cpu_s": record["process_time"],
        "exit_s": end - start,
        "modules": record["modules"],
        "returncode": proc.returncode,
    }


def startup_rows(scenario: str | os.PathLike[str], *, repeats: int = 3) -> list[tuple[str, str, str]]:
    """``mms-twin bench``'s start-up rows: :func:`measure_startup` of ``scenario`` (best of
    ``repeats``, the least disturbed by other load) with numba's cache as it is, then once with
    an empty cache (the first run of an install, which compiles every kernel once).

    Each row is ``(what, wall seconds to the first tick, CPU seconds by then and wall seconds
    to exit)``.
    """
    import tempfile

    warm = [measure_startup(scenario) for _ in range(repeats)]
    best = min(warm, key=lambda r: r["first_tick_s"])
    with tempfile.TemporaryDirectory(prefix="mms-twin-numba-") as cache:
        cold = measure_startup(scenario, env={"NUMBA_CACHE_DIR": cache})

    def row(label: str, r: dict[str, Any]) -> tuple[str, str, str]:
        return (label, f"{r['first_tick_s']:.2f} s to 1st tick",
                f"{r['first_tick_cpu_s']:.2f} s CPU by then, exit at {r['exit_s']:.2f} s")

    label, first, rest = row("mms-twin run start-up, empty numba cache", cold)
    rest += f" ({cold['first_tick_s'] / best['first_tick_s']:.1f}x the cached start-up)"
    return [row("mms-twin run start-up, kernels cached", best), (label, first, rest)]
