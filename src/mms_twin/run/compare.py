"""Run one scenario per controller (and per seed) and write the comparison (``mms-twin compare``).

Runs are independent processes (MuJoCo objects do not pickle, so each worker builds its own
from the resolved scenario), or tasks on a Dask cluster when a scheduler address is given. Every
controller sees the same seeds, hence the same noise and disturbance realisations. With several
seeds (``seed, seed + 1, ...`` from the scenario's master seed) the table shows the mean of each
metric, a second table their spread (std, min, max; ``comparison_spread.json``), and
``comparison_seeds.json`` keeps every run's metrics. :func:`write_report` makes the same files from
existing run folders (``mms-twin report``).
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mms_twin.io.report import format_value, write_comparison
from mms_twin.io.results import read_trace, write_json
from mms_twin.run.runner import run_scenario
from mms_twin.run.scenario import Scenario, parse_scenario


def _run_one(scenario_data: dict[str, Any], controller: str, seed: int, out_dir: str) -> dict[str, Any]:
    """Worker: rebuild the scenario from its resolved dict, run it, return its summary."""
    scenario = parse_scenario({**scenario_data, "seed": seed}).with_controller(controller)
    outcome = run_scenario(scenario, out_dir=out_dir, quiet=True)
    return outcome.summary


def _mean_metrics(runs: Sequence[dict[str, Any]]) -> dict[str, float | None]:
    """Mean of each metric over runs; ``None`` where any run has none (docs/contracts.md)."""
    keys = runs[0]["metrics"].keys()
    out: dict[str, float | None] = {}
    for k in keys:
        values = [r["metrics"].get(k) for r in runs]
        out[k] = None if any(v is None for v in values) else float(np.mean(values))
    return out


def spread_metrics(runs: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per metric over runs: ``mean``, ``std`` (population, ddof = 0), ``min``, ``max``; metrics
    missing (``None``) in any run are left out."""
    out: dict[str, dict[str, float]] = {}
    for k in runs[0]["metrics"]:
        values = [r["metrics"].get(k) for r in runs]
        if any(v is None for v in values):
            continue
        a = np.asarray(values, dtype=float)
        out[k] = {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}
    return out


def write_report(
    groups: Mapping[str, Sequence[tuple[dict[str, Any], Path]]],
    *,
    out_dir: str | Path,
    scenario_name: str,
    command: str,
) -> dict[str, Path]:
    """The comparison files from finished runs, without simulating (``compare`` and ``report``).

    Parameters
    ----------
    groups : mapping label -> [(summary, run directory), ...]
        One row per label (a controller); several runs under one label (seeds) give the mean in
        ``comparison.json`` and the table, their spread (``comparison_spread.json``, a second
        table, whiskers on ``metrics.png``) and every run's metrics in ``comparison_seeds.json``.
        The plots show each label's first run.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {
        label: (_mean_metrics([s for s, _ in runs]), read_trace(runs[0][1] / "trace.parquet"))
        for label, runs in groups.items()
    }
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
    first_summary = next(iter(groups.values()))[0][0]
    return write_comparison(
        out_dir,
        results,
        scenario_name=scenario_name,
        backlash_half_width=first_summary["design"]["backlash_half_width"],
        command=command,
        note=note,
        spread=spread,
        steady_start=float((first_summary.get("scenario") or {}).get("check", {}).get("steady_start", 0.0)),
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
        A Dask scheduler address (``tcp://host:8786``) to run on a cluster instead.
    """
    if seeds < 1:
        raise ValueError(f"compare.seeds must be >= 1, got {seeds}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = scenario.resolved()
    seed_list = [scenario.seed + k for k in range(seeds)]
    runs = {
        (name, seed): str(out_dir / name if seeds == 1 else out_dir / name / f"seed{seed}")
        for name in controllers
        for seed in seed_list
    }
    summaries: dict[tuple[str, int], dict[str, Any]] = {}

    def done(key: tuple[str, int], summary: dict[str, Any]) -> None:
        summaries[key] = summary
        name, seed = key
        label = name if seeds == 1 else f"{name} seed {seed}"
        m = summary["metrics"]
        log(f"  {label}: {summary['termination']}, steady RMS e {format_value(m['steady_rms_error'], 1e3)} mrad, "
            f"max |e| {format_value(m['steady_max_abs_error'], 1e3)} mrad ({len(summaries)}/{len(runs)})")

    if scheduler:
        try:
            from dask.distributed import Client
        except ImportError:
            raise RuntimeError("--scheduler needs Dask: pip install 'dask[distributed]'") from None
        with Client(scheduler) as client:
            futures = {key: client.submit(_run_one, data, *key, d, pure=False) for key, d in runs.items()}
            for key, fut in futures.items():
                done(key, fut.result())
    else:
        jobs = jobs or min(len(runs), os.cpu_count() or 1)
        if jobs <= 1:
            for key, d in runs.items():
                done(key, _run_one(data, *key, d))
        else:
            with concurrent.futures.ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = {pool.submit(_run_one, data, *key, d): key for key, d in runs.items()}
                for fut in concurrent.futures.as_completed(futures):
                    done(futures[fut], fut.result())

    first = seed_list[0]
    write_report(
        {name: [(summaries[(name, s)], Path(runs[(name, s)])) for s in seed_list] for name in controllers},
        out_dir=out_dir,
        scenario_name=scenario.name,
        command=command,
    )
    return {name: summaries[(name, first)] for name in controllers}
