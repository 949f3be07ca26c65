"""Run every point of a sweep (``mms-twin sweep``): resumable, on local processes or Dask.

Layout of the output directory::

    sweep.json             the resolved sweep (:meth:`mms_twin.run.sweep_spec.Sweep.resolved`)
    results.parquet        one row per run (columns below)
    comparison.md, *.png   means per point and controller, plots (mms_twin.io.sweep_report)
    runs/<run_id>/         summary.json of the run (trace.parquet, recording.rrd if asked for)
                           and row.json, its result row, written by this process when it returns

A run is done when its ``row.json`` holds status ``ok`` or ``diverged``; with ``resume`` only the
others run (an ``error`` is retried: it may have been the machine, not the point). Since the id
is a content address (:func:`mms_twin.run.sweep_spec.run_id`), a resumed or edited sweep reuses
exactly the runs whose scenario and package version are unchanged. An interrupted sweep (Ctrl-C,
SIGTERM, SIGKILL, a lost worker) keeps every row returned so far.

``results.parquet`` columns: ``run_id``, ``point``, the swept axes, ``controller``,
``seed_index``, ``seed``, ``status`` (``ok``, ``diverged``, ``error``), every metric of
``summary.json`` (null for an error), ``sim_time_s``, ``wall_time_s`` (the closed loop, as in
``summary.json``), ``task_time_s`` (the whole run in its worker: build, loop, files),
``task_cpu_s`` (CPU seconds of the worker process over the whole run, all its threads: below
``task_time_s`` when the machine was busy with other work), ``message``, ``worker`` (host:pid)
and ``worker_rss_mb`` (its resident memory after the run).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import shlex
import signal
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping
from contextlib import closing, contextmanager
from pathlib import Path
from typing import Any, TextIO

from mms_twin.io.results import write_json
from mms_twin.run.executor import WorkerLost, map_unordered
from mms_twin.run.scenario import parse_scenario
from mms_twin.run.sweep_progress import SweepProgress
from mms_twin.run.sweep_spec import Sweep, SweepError

__all__ = ["SweepOutcome", "read_rows", "run_sweep"]

EXIT_OK, EXIT_DIVERGED, EXIT_ERROR, EXIT_SIGINT, EXIT_SIGTERM = 0, 3, 4, 130, 143
DONE_STATUSES = ("ok", "diverged")
REPORT_MODULES = ("mms_twin.io.sweep_report", "matplotlib.figure", "matplotlib.backends.backend_agg")
"""What ``results.parquet`` and the report need: imported while workers run the sweep's runs."""
_STATUS = {"completed": "ok", "diverged": "diverged", "interrupted": "interrupted"}


@dataclasses.dataclass(frozen=True)
class SweepOutcome:
    """What :func:`run_sweep` did: rows of this sweep's runs, counts, and the exit code."""

    out_dir: Path
    rows: tuple[dict[str, Any], ...]
    reused: int
    ran: int
    exit_code: int

    def count(self, status: str) -> int:
        return sum(1 for r in self.rows if r["status"] == status)


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt is for SIGINT."""


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # not Linux: the peak instead
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _run_task(run_id: str, scenario_data: Mapping[str, Any], run_dir: str) -> dict[str, Any]:
    """Worker: build and run one scenario into ``run_dir``; never raises, returns its result.

    MuJoCo objects are built here from the resolved scenario dict; what returns is plain data.
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    # imported here, not at the top: with --jobs > 1 the parent never runs a scenario, and not
    # importing MuJoCo and the plant leaves its core to the fork server's start-up
    from mms_twin.run.runner import run_scenario

    result: dict[str, Any]
    # The run's folder is the sweep's own (content-addressed); only a run that has no result, or
    # errored, gets here, so what an earlier attempt left there is cleared for run_scenario, which
    # refuses a folder that is not empty.
    shutil.rmtree(run_dir, ignore_errors=True)
    try:
        scenario = parse_scenario(scenario_data, source=f"run {run_id}")
        summary = run_scenario(scenario, out_dir=run_dir, quiet=True).summary
        result = {
            "status": _STATUS[summary["termination"]],
            "message": summary["message"],
            "metrics": summary["metrics"],
            "sim_time_s": summary["sim_time_s"],
            "wall_time_s": summary["wall_time_s"],
        }
    except Exception as err:  # a point that raises is recorded, the sweep goes on
        where = traceback.extract_tb(err.__traceback__)[-1]
        result = {
            "status": "error",
            "message": f"{type(err).__name__}: {err} ({Path(where.filename).name}:{where.lineno})",
            "metrics": {}, "sim_time_s": None, "wall_time_s": None,
        }
    result["run_id"] = run_id
    result["task_time_s"] = time.perf_counter() - start
    result["task_cpu_s"] = time.process_time() - cpu_start
    result["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    result["worker_rss_mb"] = _rss_mb()
    return result


def _lost(run_id: str, lost: WorkerLost) -> dict[str, Any]:
    return {"status": "error", "message": lost.message, "metrics": {}, "sim_time_s": None,
            "wall_time_s": None, "run_id": run_id, "task_time_s": None, "task_cpu_s": None, "worker": None,
            "worker_rss_mb": None}


def _read_result(path: Path) -> dict[str, Any] | None:
    import json

    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


@contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`_Terminated` (main thread only)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise _Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def read_rows(sweep: Sweep, out_dir: Path) -> list[dict[str, Any]]:
    """The result rows of ``sweep``'s runs found under ``out_dir/runs`` (any status)."""
    rows = []
    cache: dict[str, dict[str, Any] | None] = {}
    for spec in sweep.runs:
        if spec.run_id not in cache:
            cache[spec.run_id] = _read_result(out_dir / "runs" / spec.run_id / "row.json")
        result = cache[spec.run_id]
        if result is not None:
            rows.append(_row(spec, result))
    return rows


def _row(spec: Any, result: Mapping[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {"run_id": spec.run_id, "point": spec.point, **spec.values,
                           "controller": spec.controller, "seed_index": spec.seed_index,
                           "seed": spec.seed, "status": result["status"]}
    row.update({f"metric:{k}": v for k, v in result["metrics"].items()})
    for key in ("sim_time_s", "wall_time_s", "task_time_s", "task_cpu_s", "message", "worker", "worker_rss_mb"):
        row[key] = result.get(key)
    return row


def _executor_label(jobs: int, scheduler: str | None) -> str:
    if scheduler:
        return f"the Dask cluster at {scheduler}"
    return "this process" if jobs <= 1 else f"{jobs} local worker processes"


def run_sweep(
    sweep: Sweep,
    *,
    out_dir: str | Path,
    jobs: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    command: str = "",
    log: Callable[[str], None] = print,
    progress_stream: TextIO | None = None,
    report: bool = True,
    quiet: bool = False,
) -> SweepOutcome:
    """Run the runs of ``sweep`` not yet done in ``out_dir`` and write its results there.

    Parameters
    ----------
    out_dir : path-like
        Created if missing. If it already holds a ``sweep.json``, ``resume`` must be true.
    jobs : int, optional
        Local worker processes (default: the core count, at most one per run to do); 1 runs in
        this process.
    scheduler : str, optional
        Dask scheduler address; the workers must see ``out_dir`` (the same path) to write there.
    resume : bool
        Continue a sweep in ``out_dir``: runs whose ``row.json`` says ``ok`` or ``diverged`` are
        kept, only the others run.
    report : bool
        Write ``comparison.md`` and the plots (``results.parquet`` is always written).
    quiet : bool
        No progress bar and no opening line; a run that diverged or failed is still named on
        ``progress_stream``, and an interrupt still logs where to resume.

    Returns
    -------
    SweepOutcome
        ``exit_code``: 0 all ok, 3 some diverged, 4 some raised or lost their worker, 130/143
        interrupted by SIGINT/SIGTERM (every row returned until then is kept).

    Raises
    ------
    SweepError
        ``out_dir`` holds a sweep and ``resume`` is false.
    """
    out = Path(out_dir)
    if (out / "sweep.json").exists() and not resume:
        raise SweepError(str(out), "", "already holds a sweep; pass --resume to continue it "
                         "(only the missing runs are done) or choose another --out")
    (out / "runs").mkdir(parents=True, exist_ok=True)
    write_json(out / "sweep.json", {**sweep.resolved(), "command": command})

    specs_by_id = {}
    for spec in sweep.runs:
        specs_by_id.setdefault(spec.run_id, spec)
    results: dict[str, dict[str, Any]] = {}
    for rid in specs_by_id:
        found = _read_result(out / "runs" / rid / "row.json")
        if found is not None and found.get("status") in DONE_STATUSES:
            results[rid] = found
    todo = {rid: (rid, spec.scenario, str(out / "runs" / rid))
            for rid, spec in specs_by_id.items() if rid not in results}
    reused = len(results)
    requested = jobs or os.cpu_count() or 1
    jobs = min(requested, max(len(todo), 1))
    # the report's plots may use as many processes as the runs could (mms_twin.io.forked)
    report_processes = 1 if scheduler else requested
    if not quiet:
        log(f"{sweep.name}: {len(sweep.points)} points x {len(sweep.controllers)} controllers x "
            f"{len(sweep.seeds)} seeds = {len(sweep.runs)} runs; {reused} already done, "
            f"{len(todo)} to run on {_executor_label(jobs, scheduler)}")

    progress = SweepProgress(len(todo), stream=progress_stream if progress_stream is not None else sys.stderr,
                             bar=not quiet)
    exit_code = EXIT_OK
    try:
        with _sigterm_raises(), closing(map_unordered(
                _run_task, todo, jobs=jobs, scheduler=scheduler,
                preload=REPORT_MODULES if report else REPORT_MODULES[:1])) as done:
            for rid, result in done:  # closing: an interrupt anywhere here ends the workers
                if isinstance(result, WorkerLost):
                    result = _lost(rid, result)
                if result["status"] == "interrupted":  # Ctrl-C reached a run in this process
                    raise KeyboardInterrupt
                (out / "runs" / rid).mkdir(exist_ok=True)  # absent if the run raised early
                write_json(out / "runs" / rid / "row.json", result)
                results[rid] = result
                progress.update(result["status"])
                if result["status"] != "ok":
                    progress.note(f"  {specs_by_id[rid].controller} at point {specs_by_id[rid].point} "
                                  f"{dict(specs_by_id[rid].values)}: {result['status']}: {result['message']}")
    except KeyboardInterrupt:
        exit_code = EXIT_SIGINT
    except _Terminated:
        exit_code = EXIT_SIGTERM
    finally:
        progress.close()
    rows = [_row(spec, results[spec.run_id]) for spec in sweep.runs if spec.run_id in results]
    _write_results(out, sweep, rows, command=command, report=report and exit_code == EXIT_OK,
                   processes=report_processes)
    if exit_code == EXIT_OK:
        statuses = {r["status"] for r in rows}
        exit_code = EXIT_ERROR if "error" in statuses else EXIT_DIVERGED if "diverged" in statuses else EXIT_OK
    else:
        log(f"{sweep.name}: interrupted; {len(rows)} of {len(sweep.runs)} runs kept in {out}; "
            f"continue with --resume")
    return SweepOutcome(out, tuple(rows), reused, len(results) - reused, exit_code)


def _write_results(out: Path, sweep: Sweep, rows: list[dict[str, Any]], *, command: str, report: bool,
                   processes: int = 1) -> None:
    from mms_twin.io.sweep_report import write_results_table, write_sweep_report

    write_results_table(out / "results.parquet", rows, axes=sweep.axes)
    if report and rows:
        write_sweep_report(
            out, rows, axes=sweep.axes, controllers=sweep.controllers, metrics=sweep.metrics,
            title=sweep.name, n_seeds=len(sweep.seeds),
            command=command or f"mms-twin sweep {shlex.quote(str(sweep.path))} --out "
            f"{shlex.quote(str(out))} --resume",
            processes=processes,
        )
