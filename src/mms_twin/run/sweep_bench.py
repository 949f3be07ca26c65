"""Sweep benchmark: parallel speed-up, per-run overhead and worker memory (no test times these).

``python -m mms_twin.run.sweep_bench [--seconds 10] [--memory-runs 100]`` prints:

- **speed-up**: one 8-point sweep (paper_sine, ``proposed``, 8 reference amplitudes, one seed)
  run with ``--jobs 1`` (in this process) and ``--jobs 2`` (two spawned workers), each into a
  fresh directory; the ratio of the two wall times, with and without the workers' start-up
  (imports, first model build) which a longer sweep amortises.
- **overhead per run**: of the ``--jobs 1`` sweep, (sweep wall time − Σ closed-loop time) / Σ
  closed-loop time: model build, metrics, files and bookkeeping beyond the simulation itself.
- **worker memory**: one worker process runs ``--memory-runs`` short runs (0.5 s simulated);
  its resident memory after runs 1, 10, 50 and the last.

Run it on a quiet machine if you can; on a shared one, state the load (``uptime``) beside it.
"""

from __future__ import annotations

import argparse
import os
import resource
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

from mms_twin.run import executor
from mms_twin.run.sweep import _run_task, run_sweep
from mms_twin.run.sweep_spec import load_sweep

_ROOT = Path(__file__).resolve().parents[3]


def _sweep_file(tmp: Path, *, seconds: float, points: int) -> Path:
    amplitudes = ", ".join(f"{0.3 + 0.3 * k / max(points - 1, 1):.4f}" for k in range(points))
    path = tmp / f"bench_{points}.toml"
    path.write_text(
        f'scenario = "{_ROOT / "scenarios" / "paper_sine.toml"}"\ncontrollers = ["proposed"]\nseeds = 1\n'
        f"[set]\nduration = {seconds}\n[grid]\n\"reference.amplitude\" = [{amplitudes}]\n",
        encoding="utf-8",
    )
    return path


def bench(*, seconds: float = 10.0, memory_runs: int = 100, log=print) -> None:
    with tempfile.TemporaryDirectory(prefix="mms-sweep-bench-") as tmp_name:
        tmp = Path(tmp_name)
        sweep = load_sweep(_sweep_file(tmp, seconds=seconds, points=8))
        quiet = dict(log=lambda _: None, progress_stream=open(os.devnull, "w"), report=False)
        load_before = os.getloadavg()[0]
        # warm this process (imports, numba cache, first model build) as a CLI run would have
        _run_task("warm", sweep.runs[0].scenario, str(tmp / "warm"))
        walls, cpu = {}, {}
        for jobs in (1, 2):
            before = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
            start = time.perf_counter()
            outcome = run_sweep(sweep, out_dir=tmp / f"jobs{jobs}", jobs=jobs, **quiet)
            walls[jobs] = (time.perf_counter() - start, outcome.rows)
            after = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu[jobs] = sum(a.ru_utime + a.ru_stime - b.ru_utime - b.ru_stime for a, b in zip(after, before))
        (t1, rows1), (t2, rows2) = walls[1], walls[2]
        loop1 = sum(r["wall_time_s"] for r in rows1)
        task1 = sum(r["task_time_s"] for r in rows1)
        tasks2 = sorted(r["task_time_s"] for r in rows2)
        # start-up of a worker: its first task's time beyond the median task
        by_worker: dict[str, list[float]] = {}
        for r in rows2:
            by_worker.setdefault(r["worker"], []).append(r["task_time_s"])
        startup = max(max(v) - statistics.median(tasks2) for v in by_worker.values())
        log(f"mms-twin sweep bench: 8 points x {seconds:g} s simulated (paper_sine, proposed), "
            f"{os.cpu_count()} cores, load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after")
        log(f"  --jobs 1 (this process)      {t1:7.1f} s wall   ({loop1:.1f} s of closed loop)")
        log(f"  --jobs 2 (spawned workers)   {t2:7.1f} s wall   (worker start-up about {startup:.1f} s + process spawn)")
        log(f"  CPU obtained: --jobs 1 {cpu[1] / t1:.2f} cores, --jobs 2 {cpu[2] / t2:.2f} cores "
            f"(CPU seconds / wall seconds; below 1 and 2 the machine was busy with other work)")
        log(f"  CPU seconds per run: --jobs 1 {cpu[1] / len(rows1):.2f}, --jobs 2 {cpu[2] / len(rows2):.2f} "
            "(the difference: the second configuration's worker start-up)")
        if Path("/proc/sys/kernel/sched_autogroup_enabled").is_file() and Path(
                "/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1":
            log("  note: the kernel schedules by autogroup (one CPU share per session), so on a busy "
                "machine two workers of one sweep share the CPU one process would get")
        log(f"  speed-up 2 jobs / 1 job:     {t1 / t2:.2f}x")
        log(f"  speed-up without start-up:   {t1 / max(t2 - startup, 1e-9):.2f}x")
        log(f"  overhead per run beyond the simulation: {(t1 - loop1) / loop1:.1%} of the closed loop "
            f"(in the worker alone: {(task1 - loop1) / loop1:.1%})")

        if memory_runs < 1:
            return
        mem = load_sweep(_sweep_file(tmp, seconds=0.5, points=memory_runs))
        tasks = {r.run_id: (r.run_id, r.scenario, str(tmp / "mem" / r.run_id)) for r in mem.runs}
        results = [result for _, result in executor._local_pool(_run_task, tasks, 1, 0)]  # 1 worker
        assert len({r["worker"] for r in results}) == 1 and all(r["status"] == "ok" for r in results)
        rss = [r["worker_rss_mb"] for r in results]
        marks = [k for k in (1, 10, 50, len(rss)) if k <= len(rss)]
        log(f"  worker memory over {len(rss)} runs of 0.5 s (one worker process): "
            + ", ".join(f"after run {k}: {rss[k - 1]:.0f} MB" for k in marks)
            + f"; growth from run 10 to {len(rss)}: {rss[-1] - rss[min(9, len(rss) - 1)]:+.1f} MB")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mms_twin.run.sweep_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run of the 8-point sweep")
    parser.add_argument("--memory-runs", type=int, default=100, help="runs for the memory figure (0: skip it)")
    args = parser.parse_args(argv)
    print("command: python -m mms_twin.run.sweep_bench " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])))
    bench(seconds=args.seconds, memory_runs=args.memory_runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
