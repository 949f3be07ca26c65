"""Run one scenario per controller (and per seed) and write the comparison (``mms-twin compare``).

Runs are independent processes (MuJoCo objects do not pickle, so each worker builds its own
from the resolved scenario), or tasks on a Dask cluster when a scheduler address is given
(:mod:`mms_twin.run.executor`, shared with ``mms-twin sweep``). Every
controller sees the same seeds, hence the same noise and disturbance realisations. With several
seeds (``seed, seed + 1, ...`` from the scenario's master seed) the table shows the mean of each
metric and ``comparison_seeds.json`` keeps every run's metrics.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mms_twin.io.report import write_comparison
from mms_twin.io.results import read_trace, write_json
from mms_twin.run.executor import WorkerLost, map_unordered
from mms_twin.run.runner import run_scenario
from mms_twin.run.scenario import Scenario, parse_scenario


def _run_one(scenario_data: dict[str, Any], controller: str, seed: int, out_dir: str) -> dict[str, Any]:
    """Worker: rebuild the scenario from its resolved dict, run it, return its summary."""
    scenario = parse_scenario({**scenario_data, "seed": seed}).with_controller(controller)
    outcome = run_scenario(scenario, out_dir=out_dir, quiet=True)
    return outcome.summary


def _mean_metrics(runs: Sequence[dict[str, Any]]) -> dict[str, float]:
    keys = runs[0]["metrics"].keys()
    return {k: float(np.mean([r["metrics"][k] for r in runs])) for k in keys}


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
        log(f"  {label}: {summary['termination']}, rms {summary['metrics']['rms_error']:.3g} rad "
            f"({len(summaries)}/{len(runs)})")

    tasks = {key: (data, *key, d) for key, d in runs.items()}
    jobs = jobs or min(len(runs), os.cpu_count() or 1)
    for key, summary in map_unordered(_run_one, tasks, jobs=jobs, scheduler=scheduler):
        if isinstance(summary, WorkerLost):
            raise RuntimeError(f"{key[0]} seed {key[1]}: {summary.message}")
        done(key, summary)

    first = seed_list[0]
    results = {
        name: (
            _mean_metrics([summaries[(name, s)] for s in seed_list]),
            read_trace(Path(runs[(name, first)]) / "trace.parquet"),
        )
        for name in controllers
    }
    note = ""
    if seeds > 1:
        write_json(
            out_dir / "comparison_seeds.json",
            {name: {str(s): summaries[(name, s)]["metrics"] for s in seed_list} for name in controllers},
        )
        note = (f"Metrics are means over seeds {seed_list[0]}–{seed_list[-1]} ({seeds} runs per "
                f"controller; each run in `comparison_seeds.json`); plots show seed {first}.")
    write_comparison(
        out_dir,
        results,
        scenario_name=scenario.name,
        backlash_half_width=summaries[(controllers[0], first)]["design"]["backlash_half_width"],
        command=command,
        note=note,
    )
    return {name: summaries[(name, first)] for name in controllers}
