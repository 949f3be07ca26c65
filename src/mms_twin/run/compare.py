"""Run one scenario per controller and write the comparison (``mms-twin compare``).

Runs are independent processes (MuJoCo objects do not pickle, so each worker builds its own
from the scenario), or tasks on a Dask cluster when a scheduler address is given. Every run uses
the scenario's seed, so the controllers see the same noise and disturbances.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mms_twin.io.report import write_comparison
from mms_twin.io.results import read_trace
from mms_twin.run.runner import run_scenario
from mms_twin.run.scenario import Scenario, parse_scenario


def _run_one(scenario_data: dict[str, Any], controller: str, out_dir: str) -> dict[str, Any]:
    """Worker: rebuild the scenario from its resolved dict, run it, return its summary."""
    scenario = parse_scenario(scenario_data).with_controller(controller)
    outcome = run_scenario(scenario, out_dir=out_dir, quiet=True)
    return outcome.summary


def compare(
    scenario: Scenario,
    controllers: Sequence[str],
    *,
    out_dir: str | Path,
    jobs: int | None = None,
    scheduler: str | None = None,
    command: str = "",
    log=print,
) -> dict[str, dict[str, Any]]:
    """Run ``scenario`` once per controller; write ``comparison.json``, ``comparison.md`` and
    PNG plots into ``out_dir``; return controller → summary.

    ``jobs`` local worker processes (default: one per core, at most one per controller);
    ``scheduler`` a Dask scheduler address (``tcp://host:8786``) to run on a cluster instead.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = scenario.resolved()
    runs = {name: str(out_dir / name) for name in controllers}
    summaries: dict[str, dict[str, Any]] = {}
    if scheduler:
        try:
            from dask.distributed import Client
        except ImportError:
            raise RuntimeError(
                "--scheduler needs Dask: pip install 'dask[distributed]'"
            ) from None
        with Client(scheduler) as client:
            futures = {n: client.submit(_run_one, data, n, d, pure=False) for n, d in runs.items()}
            for name, fut in futures.items():
                summaries[name] = fut.result()
                log(f"  {name}: done")
    else:
        jobs = jobs or min(len(runs), os.cpu_count() or 1)
        if jobs <= 1:
            for name, d in runs.items():
                summaries[name] = _run_one(data, name, d)
                log(f"  {name}: rms {summaries[name]['metrics']['rms_error']:.3g} rad")
        else:
            with concurrent.futures.ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = {pool.submit(_run_one, data, n, d): n for n, d in runs.items()}
                for fut in concurrent.futures.as_completed(futures):
                    name = futures[fut]
                    summaries[name] = fut.result()
                    log(f"  {name}: rms {summaries[name]['metrics']['rms_error']:.3g} rad")
    summaries = {name: summaries[name] for name in controllers}
    results = {
        name: (s["metrics"], read_trace(Path(runs[name]) / "trace.parquet"))
        for name, s in summaries.items()
    }
    write_comparison(
        out_dir,
        results,
        scenario_name=scenario.name,
        backlash_half_width=summaries[controllers[0]]["design"]["backlash_half_width"],
        command=command,
    )
    return summaries
