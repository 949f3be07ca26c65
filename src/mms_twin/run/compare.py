"""Run one scenario per controller (and per seed) and write the comparison (``mms-twin compare``).

Runs are independent processes (MuJoCo objects do not pickle, so each worker builds its own
from the resolved scenario), or tasks on a Dask cluster when a scheduler address is given
(:mod:`mms_twin.run.executor`, shared with ``mms-twin sweep``). Every
controller sees the same seeds, hence the same noise and disturbance realisations. With several
seeds (``seed, seed + 1, ...`` from the scenario's master seed) the table shows the mean of each
metric, a second table their spread (std, min, max; ``comparison_spread.json``), and
``comparison_seeds.json`` keeps every run's metrics. :func:`write_report` makes the same files from
existing run folders (``mms-twin report``).

The comparison owns its output folder like a run does (:func:`mms_twin.io.run_dir.claim_output_dir`):
everything is written into a staging folder that replaces the target as a whole. A run that
diverged, was interrupted or raised is marked as such in the table (``errored`` for one that
raised: the others still run), never shown as a plain row of numbers.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mms_twin.exit_codes import InvalidInput
from mms_twin.io.report import format_value, write_comparison
from mms_twin.io.results import read_trace, write_json
from mms_twin.io.run_dir import claim_output_dir
from mms_twin.io.trace import standard_columns
from mms_twin.run.executor import WorkerLost, map_unordered
from mms_twin.run.scenario import Scenario, parse_scenario


REPORT_MODULES = ("pyarrow.parquet", "matplotlib.figure", "matplotlib.backends.backend_agg")
"""What the comparison files need (trace tables, plots): imported while workers run the runs."""


def _run_one(scenario_data: dict[str, Any], controller: str, seed: int, out_dir: str,
             command: str | None = None) -> dict[str, Any]:
    """Worker: rebuild the scenario from its resolved dict, run it, return its summary.

    An exception becomes a summary with ``termination = "errored"`` and the reason as
    ``message`` (no metrics), so one failing run does not cost the others theirs.
    """
    from mms_twin.run.runner import run_scenario  # here: a parent with --jobs > 1 never needs it

    try:
        scenario = parse_scenario({**scenario_data, "seed": seed}).with_controller(controller)
        outcome = run_scenario(scenario, out_dir=out_dir, quiet=True, command=command,
                               warn=lambda _: None)
        return outcome.summary
    except Exception as exc:  # noqa: BLE001 - reported in the table, never silently
        reason = " ".join(str(exc).split())
        return {"controller": controller, "seed": seed, "termination": "errored",
                "message": f"{type(exc).__name__}: {reason}", "metrics": {}, "design": None}


def _mean_metrics(runs: Sequence[dict[str, Any]]) -> dict[str, float | None]:
    """Mean of each metric over the runs; ``None`` where no run has a value (not applicable, e.g.
    step metrics of a sine), NaN (``null`` on disk, ``–`` in tables) where only some have data."""
    keys = dict.fromkeys(k for r in runs for k in r["metrics"])
    out: dict[str, float | None] = {}
    for k in keys:
        values = [r["metrics"].get(k) for r in runs]
        if all(v is None for v in values):
            out[k] = None
        else:
            out[k] = float(np.mean([np.nan if v is None else v for v in values]))
    return out


def spread_metrics(runs: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per metric over runs: ``mean``, ``std`` (population, ddof = 0), ``min``, ``max``; metrics
    missing (``None``) in any run are left out."""
    out: dict[str, dict[str, float]] = {}
    keys = dict.fromkeys(k for r in runs for k in r["metrics"])
    for k in keys:
        values = [r["metrics"].get(k) for r in runs]
        if any(v is None for v in values):
            continue
        a = np.asarray(values, dtype=float)
        out[k] = {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}
    return out


def _status(runs: Sequence[dict[str, Any]]) -> str:
    """``completed``, or the first run's that did not complete (``diverged at t = ...``)."""
    for r in runs:
        if r["termination"] != "completed":
            seed = f" (seed {r['seed']})" if len(runs) > 1 else ""
            return f"{r['termination']}{seed}: {r['message']}"
    return "completed"


def _empty_trace() -> dict[str, np.ndarray]:
    return {name: np.zeros(0) for name in standard_columns([])}


def write_report(
    groups: Mapping[str, Sequence[tuple[dict[str, Any], Path]]],
    *,
    out_dir: str | Path,
    scenario_name: str,
    command: str,
    processes: int = 1,
) -> dict[str, Path]:
    """The comparison files from finished runs, without simulating (``compare`` and ``report``).

    Parameters
    ----------
    groups : mapping label -> [(summary, run directory), ...]
        One row per label (a controller); several runs under one label (seeds) give the mean in
        ``comparison.json`` and the table, their spread (``comparison_spread.json``, a second
        table, whiskers on ``metrics.png``) and every run's metrics in ``comparison_seeds.json``.
        The plots show each label's first run. A label whose runs did not all complete is marked
        in the table (diverged, interrupted, errored) with the first such run's message.
    processes : int
        Processes the plots may be drawn in at once (:func:`mms_twin.io.report.write_comparison`).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    def first_trace(runs: Sequence[tuple[dict[str, Any], Path]]) -> dict[str, np.ndarray]:
        path = Path(runs[0][1]) / "trace.parquet"
        return read_trace(path) if path.is_file() else _empty_trace()

    results = {label: (_mean_metrics([s for s, _ in runs]), first_trace(runs)) for label, runs in groups.items()}
    status = {label: _status([s for s, _ in runs]) for label, runs in groups.items()}
    several = any(len(runs) > 1 for runs in groups.values())
    note, spread = "", None
    if several:
        write_json(
            out_dir / "comparison_seeds.json",
            {label: {str(s["seed"]): s["metrics"] for s, _ in runs} for label, runs in groups.items()},
        )
        spread = {label: spread_metrics([s for s, _ in runs]) for label, runs in groups.items()}
        write_json(out_dir / "comparison_spread.json", spread)
        seeds = sorted({s["seed"] for runs in groups.values() for s, _ in runs})
        counts = sorted({len(runs) for runs in groups.values()})
        first = sorted({runs[0][0]["seed"] for runs in groups.values()})
        note = (f"Metrics are means over seeds {seeds[0]}–{seeds[-1]} "
                f"({'/'.join(map(str, counts))} runs per controller; each run in `comparison_seeds.json`, "
                f"the spread in `comparison_spread.json`); plots show seed {', '.join(map(str, first))}.")
    summaries = [s for runs in groups.values() for s, _ in runs]
    designs = [s["design"] for s in summaries if s.get("design")]
    with_scenario = next((s for s in summaries if s.get("scenario")), {})
    return write_comparison(
        out_dir,
        results,
        scenario_name=scenario_name,
        backlash_half_width=designs[0]["backlash_half_width"] if designs else 0.0,
        command=command,
        note=note,
        spread=spread,
        steady_start=float((with_scenario.get("scenario") or {}).get("check", {}).get("steady_start", 0.0)),
        status=status,
        processes=processes,
    )


def compare(
    scenario: Scenario,
    controllers: Sequence[str],
    *,
    out_dir: str | Path,
    seeds: int = 1,
    jobs: int | None = None,
    scheduler: str | None = None,
    command: str = "",
    log: Callable[[str], None] = print,
    force: bool = False,
    quiet: bool = False,
) -> dict[str, dict[str, Any]]:
    """Run ``scenario`` once per controller and seed; write ``comparison.json`` (controller →
    metrics, averaged over seeds), ``comparison.md``, PNG plots (first seed) and, with several
    seeds, ``comparison_seeds.json`` into ``out_dir``. Returns controller → summary of the first
    seed's run.

    Parameters
    ----------
    seeds : int
        Runs per controller, with seeds ``scenario.seed + k``, k = 0..seeds−1.
    jobs : int, optional
        Local worker processes (default: one per core, at most one per run).
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:8786``) to run on a cluster instead; it must
        answer within ``mms_twin.run.executor.SCHEDULER_TIMEOUT`` s.
    force : bool, optional
        Replace an earlier comparison in ``out_dir`` (default: refuse).
    quiet : bool, optional
        ``log`` only the runs that did not complete (default: a line per finished run).

    Raises
    ------
    mms_twin.io.run_dir.OutputDirError
        Before any run, when ``out_dir`` cannot be used.
    mms_twin.exit_codes.InvalidInput
        When the scheduler cannot be reached or Dask is missing.
    """
    if seeds < 1:
        raise ValueError(f"compare.seeds must be >= 1, got {seeds}")
    target = Path(out_dir)
    with claim_output_dir(target, force=force) as staging:
        summaries = _compare_into(scenario, controllers, staging=staging, target=target, seeds=seeds,
                                  jobs=jobs, scheduler=scheduler, command=command, log=log,
                                  quiet=quiet)
    return summaries


def _compare_into(
    scenario: Scenario,
    controllers: Sequence[str],
    *,
    staging: Path,
    target: Path,
    seeds: int,
    jobs: int | None,
    scheduler: str | None,
    command: str,
    log: Callable[[str], None],
    quiet: bool,
) -> dict[str, dict[str, Any]]:
    out_dir = staging
    data = scenario.resolved()
    seed_list = [scenario.seed + k for k in range(seeds)]
    rel = {
        (name, seed): Path(name) if seeds == 1 else Path(name) / f"seed{seed}"
        for name in controllers
        for seed in seed_list
    }
    runs = {key: str(out_dir / r) for key, r in rel.items()}
    # each run's summary names where it will be, not the staging folder
    commands = {key: f"mms-twin run {target / r / 'summary.json'} --out {target / r} --force"
                for key, r in rel.items()}
    summaries: dict[tuple[str, int], dict[str, Any]] = {}

    def done(key: tuple[str, int], summary: dict[str, Any]) -> None:
        summaries[key] = summary
        name, seed = key
        label = name if seeds == 1 else f"{name} seed {seed}"
        m = summary["metrics"]
        if m.get("steady_rms_error") is not None and np.isfinite(m["steady_rms_error"]):
            figure = (f"steady RMS e {format_value(m['steady_rms_error'], 1e3)} mrad, "
                      f"max |e| {format_value(m.get('steady_max_abs_error'), 1e3)} mrad")
        else:
            figure = summary["message"] or "no steady data"
        if quiet and summary["termination"] == "completed":
            return
        log(f"  {label}: {summary['termination']}, {figure} ({len(summaries)}/{len(runs)})")

    tasks = {key: (data, *key, d, commands[key]) for key, d in runs.items()}
    jobs = jobs or min(len(runs), os.cpu_count() or 1)
    by = None
    try:
        for key, summary in map_unordered(_run_one, tasks, jobs=jobs, scheduler=scheduler,
                                          preload=REPORT_MODULES):
            if isinstance(summary, WorkerLost):
                summary = {"controller": key[0], "seed": key[1], "termination": "errored",
                           "message": summary.message, "metrics": {}, "design": None}
            done(key, summary)
            if summary["termination"] == "interrupted":  # Ctrl-C stopped this run: start no more
                by = "SIGTERM" if "SIGTERM" in (summary.get("message") or "") else "SIGINT"
                break
    except KeyboardInterrupt as exc:  # Ctrl-C/SIGTERM while workers ran: keep what finished
        by = getattr(exc, "signal_name", "SIGINT")
    if by is not None:
        for key in runs:
            summaries.setdefault(key, {"controller": key[0], "seed": key[1], "termination": "interrupted",
                                       "message": f"not run (the comparison was interrupted, {by})",
                                       "metrics": {}, "design": None})

    first = seed_list[0]
    write_report(
        {name: [(summaries[(name, sd)], Path(runs[(name, sd)])) for sd in seed_list] for name in controllers},
        out_dir=out_dir,
        scenario_name=scenario.name,
        command=command,
        processes=1 if scheduler else jobs,  # the cores the runs used are free now
    )
    return {name: summaries[(name, first)] for name in controllers}
