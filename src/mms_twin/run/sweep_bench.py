"""Sweep benchmark: parallel speed-up, per-run overhead and worker memory (no test times these).

``python -m mms_twin.run.sweep_bench [--seconds 10] [--memory-runs 100]`` prints:

- **speed-up**: one 8-point sweep (paper_sine, ``proposed``, 8 reference amplitudes, one seed)
  run with ``--jobs 1`` (in this process, warmed by one run first, as a CLI process is after its
  first run) and with ``--jobs 2`` twice, each into a fresh directory: first while the workers'
  fork server starts (its imports and compiled kernels, once per process, are in that wall
  time; ``mms-twin sweep`` starts it while it validates the sweep file), then with the server
  running. The ratios of the wall times.
- **CPU seconds per run**: what the run's own process used (``task_cpu_s`` of each row: build,
  loop, files), per configuration, and the fork server's start-up; equal per-run figures mean
  the workers do the same work as the single process, nothing more.
- **overhead per run**: of the ``--jobs 1`` sweep, (sweep wall time − Σ closed-loop time) / Σ
  closed-loop time: model build, metrics, files and bookkeeping beyond the simulation itself.
  The warm-up also imports what ``results.parquet`` needs (pyarrow, ~0.05–0.2 s once per
  process, printed apart), so a cost paid once per sweep is not spread over its 8 runs.
- **worker memory**: one worker process runs ``--memory-runs`` short runs (0.5 s simulated);
  its resident memory after runs 1, 10, 50, 100, 200, 400 (those there are) and the last. It
  rises by a few MB over the first ~100 (the allocators' arenas filling), then stays.
- with ``--cli``: the same sweep as whole ``mms-twin sweep --jobs 1`` and ``--jobs 2`` commands,
  each a new process, end to end (imports, validation, the runs, ``results.parquet``, the report
  and its plots, drawn in up to ``--jobs`` processes), ``--cli-repeats`` alternating
  pairs (default 3), each pair's ratio and the median. This is the comparison a user makes; the
  in-process one above gives ``--jobs 1`` a process that has already paid its start-up.

Run it on a quiet machine if you can; on a shared one, state the load average it prints.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import statistics
import subprocess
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


def _process_cpu(pid: int) -> float | None:
    """CPU seconds (user + system, all threads) a live process has used, from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _run_cpu(out: Path) -> list[float]:
    """``task_cpu_s`` of every run of a finished sweep in ``out`` (from its row.json files)."""
    return [json.loads(p.read_text())["task_cpu_s"] for p in sorted((out / "runs").glob("*/row.json"))]


def _cli_walls(tmp: Path, sweep_file: Path, *, repeats: int) -> dict[int, list[float]]:
    """Wall times of whole ``mms-twin sweep --jobs 1`` and ``--jobs 2`` commands, ``repeats``
    pairs, alternating (so a change in the machine's load hits both alike)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(Path(__file__).resolve().parents[2]), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))])}
    walls: dict[int, list[float]] = {1: [], 2: []}
    for k in range(repeats):
        for jobs in (1, 2):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "mms_twin.cli", "sweep", str(sweep_file), "--out",
                            str(tmp / f"cli{jobs}-{k}"), "--jobs", str(jobs), "--quiet"],
                           env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            walls[jobs].append(time.perf_counter() - start)
    return walls


def bench(*, seconds: float = 10.0, memory_runs: int = 100, cli: bool = False, cli_repeats: int = 3,
          log=print) -> None:
    with tempfile.TemporaryDirectory(prefix="mms-sweep-bench-") as tmp_name:
        tmp = Path(tmp_name)
        sweep = load_sweep(_sweep_file(tmp, seconds=seconds, points=8))
        quiet = dict(log=lambda _: None, progress_stream=open(os.devnull, "w"), report=False)
        load_before = os.getloadavg()[0]
        # warm this process (imports, numba cache, first model build) as a CLI run would have
        _run_task("warm", sweep.runs[0].scenario, str(tmp / "warm"))
        table_start = time.perf_counter()
        import mms_twin.io.sweep_report  # noqa: F401  (pyarrow: once per process, not per run)
        table_import = time.perf_counter() - table_start
        server_running = executor.worker_server_pid() is not None
        walls, rows, cpu, self_cpu = {}, {}, {}, {}
        server_cpu = None
        for label, jobs in (("1", 1), ("2 cold", 2), ("2 warm", 2)):
            before = resource.getrusage(resource.RUSAGE_SELF)
            start = time.perf_counter()
            out = tmp / f"jobs{label.replace(' ', '-')}"
            outcome = run_sweep(sweep, out_dir=out, jobs=jobs, **quiet)
            walls[label] = time.perf_counter() - start
            after = resource.getrusage(resource.RUSAGE_SELF)
            self_cpu[label] = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
            rows[label], cpu[label] = outcome.rows, _run_cpu(out)
            if label == "2 cold" and executor.worker_server_pid() is not None:
                server_cpu = _process_cpu(executor.worker_server_pid())
        t1, t2c, t2w = walls["1"], walls["2 cold"], walls["2 warm"]
        loop1 = sum(r["wall_time_s"] for r in rows["1"])
        task1 = sum(r["task_time_s"] for r in rows["1"])
        per_run = {k: sum(v) / len(v) for k, v in cpu.items()}
        server = (f"{server_cpu:.2f} s CPU, once per process" if server_cpu is not None and not server_running
                  else "already running before" if server_running else "not measured")
        log(f"mms-twin sweep bench: 8 points x {seconds:g} s simulated (paper_sine, proposed), "
            f"{os.cpu_count()} cores, load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after")
        log(f"  --jobs 1 (this process)              {t1:7.1f} s wall   ({loop1:.1f} s of closed loop)")
        log(f"  --jobs 2, fork server starting       {t2c:7.1f} s wall   (its start-up: {server})")
        log(f"  --jobs 2, fork server running        {t2w:7.1f} s wall")
        log(f"  CPU seconds per run (in its process): --jobs 1 {per_run['1']:.2f}, --jobs 2 "
            f"{per_run['2 cold']:.2f} and {per_run['2 warm']:.2f}; this process itself during --jobs 2: "
            f"{self_cpu['2 cold']:.2f} and {self_cpu['2 warm']:.2f} s")
        if server_cpu is not None and not server_running:
            log(f"  all CPU seconds of --jobs 2 with the server starting, per run: "
                f"{(sum(cpu['2 cold']) + self_cpu['2 cold'] + server_cpu) / len(cpu['2 cold']):.2f} "
                f"(its start-up shared by {len(cpu['2 cold'])} runs)")
        obtained = {k: (sum(cpu[k]) + (self_cpu[k] if k != "1" else 0.0)) / walls[k] for k in walls}
        log(f"  CPU obtained: --jobs 1 {obtained['1']:.2f} cores, --jobs 2 {obtained['2 warm']:.2f} cores "
            f"(CPU seconds / wall seconds; below 1 and 2 the machine was busy with other work)")
        if Path("/proc/sys/kernel/sched_autogroup_enabled").is_file() and Path(
                "/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1":
            log("  note: the kernel schedules by autogroup (one CPU share per session), so on a busy "
                "machine two workers of one sweep share the CPU one process would get")
        log(f"  speed-up 2 jobs / 1 job:     {t1 / t2c:.2f}x with the fork server starting, "
            f"{t1 / t2w:.2f}x with it running")
        log(f"  overhead per run beyond the simulation: {(t1 - loop1) / loop1:.1%} of the closed loop "
            f"(in the worker alone: {(task1 - loop1) / loop1:.1%}); once per sweep process, before: "
            f"importing pyarrow for results.parquet {table_import:.2f} s")
        if cli:
            c = _cli_walls(tmp, sweep.path, repeats=cli_repeats)
            ratios = sorted(a / b for a, b in zip(c[1], c[2], strict=True))
            log(f"  whole commands, {cli_repeats} alternating pairs (each a new process: imports, validation, runs, "
                f"results.parquet, report; load average {os.getloadavg()[0]:.1f} after):")
            log(f"    mms-twin sweep --jobs 1: {', '.join(f'{w:.1f}' for w in c[1])} s; "
                f"--jobs 2: {', '.join(f'{w:.1f}' for w in c[2])} s")
            log(f"    speed-up per pair: {', '.join(f'{r:.2f}' for r in ratios)}; median {statistics.median(ratios):.2f}x, "
                f"medians {statistics.median(c[1]) / statistics.median(c[2]):.2f}x")

        if memory_runs < 1:
            return
        mem = load_sweep(_sweep_file(tmp, seconds=0.5, points=memory_runs))
        tasks = {r.run_id: (r.run_id, r.scenario, str(tmp / "mem" / r.run_id)) for r in mem.runs}
        results = [result for _, result in executor._local_pool(_run_task, tasks, 1, 0)]  # 1 worker
        assert len({r["worker"] for r in results}) == 1 and all(r["status"] == "ok" for r in results)
        rss = [r["worker_rss_mb"] for r in results]
        marks = sorted({k for k in (1, 10, 50, 100, 200, 400) if k <= len(rss)} | {len(rss)})
        log(f"  worker memory over {len(rss)} runs of 0.5 s (one worker process): "
            + ", ".join(f"after run {k}: {rss[k - 1]:.0f} MB" for k in marks)
            + f"; growth from run 10 to {len(rss)}: {rss[-1] - rss[min(9, len(rss) - 1)]:+.1f} MB"
            + (f", from run 100 to {len(rss)}: {rss[-1] - rss[99]:+.1f} MB" if len(rss) > 100 else ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mms_twin.run.sweep_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run of the 8-point sweep")
    parser.add_argument("--memory-runs", type=int, default=100, help="runs for the memory figure (0: skip it)")
    parser.add_argument("--cli", action="store_true", help="also time whole mms-twin sweep commands, end to end")
    parser.add_argument("--cli-repeats", type=int, default=3, help="alternating --jobs 1 / --jobs 2 pairs with --cli")
    args = parser.parse_args(argv)
    print("command: python -m mms_twin.run.sweep_bench " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])))
    bench(seconds=args.seconds, memory_runs=args.memory_runs, cli=args.cli, cli_repeats=args.cli_repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
