"""Where independent runs execute: in this process, in local worker processes, or on Dask.

``mms-twin compare`` and ``mms-twin sweep`` hand :func:`map_unordered` a picklable function and
one argument tuple per task; results come back as each task finishes. MuJoCo objects do not
pickle, so a task's arguments are plain data (a resolved scenario dict) and each worker builds
its own model; only those dicts and the results (summaries, result rows) travel.

- ``jobs <= 1`` and no scheduler: the tasks run here, one after another.
- ``jobs > 1``: a :class:`concurrent.futures.ProcessPoolExecutor` of ``jobs`` workers, each a
  fork of one *fork server* (:mod:`mms_twin.run.worker`): a fresh, single-threaded process that
  imported the package and loaded the compiled kernels once, so no worker pays that start-up
  again and the parent (which may hold MuJoCo, Rerun or thread state) is never forked. The
  server lives as long as this process; :func:`start_local_workers` starts it early (while the
  caller validates its input). Where ``forkserver`` does not exist, workers are spawned. Workers
  ignore SIGINT, so Ctrl-C reaches only the parent, which then ends them; a worker whose parent
  was killed (SIGKILL) exits at once instead of finishing its run. If a worker dies
  (killed, out of memory) the pool is rebuilt and the unfinished tasks are submitted again, up
  to ``max_restarts`` times; after that each of them is reported as a :class:`WorkerLost`.
- ``scheduler``: tasks on an existing Dask distributed cluster (``pip install
  'mms-twin[cluster]'``), whose workers need mms-twin installed. Dask itself resubmits the task
  of a lost worker; a task that kills workers repeatedly comes back as :class:`WorkerLost`.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import importlib
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Hashable, Iterator, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any

__all__ = ["PRELOAD_THREAD", "SCHEDULER_TIMEOUT", "WorkerLost", "map_unordered", "start_local_workers", "worker_server_pid"]

SCHEDULER_TIMEOUT = 5.0
"""s, how long ``--scheduler`` tries to reach the Dask scheduler before giving up (exit 2)."""


@dataclasses.dataclass(frozen=True)
class WorkerLost:
    """The result of a task whose worker died before it returned; ``message`` says how."""

    message: str


def _init_worker() -> None:
    """In each local worker: ignore SIGINT (the parent handles Ctrl-C and ends the workers), and
    exit as soon as the parent is gone (SIGKILL, out of memory). A worker blocks on its task queue
    otherwise, and since every worker holds the fork server's "alive" pipe, the server would live
    on too. The watch is one thread blocked in ``select`` on the parent's sentinel: no CPU."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with, args=(parent,), name=WATCH_THREAD, daemon=True).start()


WATCH_THREAD = "mms-twin-parent-watch"
"""The name of the one thread a local worker runs besides its main thread."""


def _exit_with(parent: multiprocessing.process.BaseProcess) -> None:
    parent.join()  # returns when the parent's end of the sentinel pipe closes: it has exited
    os._exit(1)


def _end_workers(pool: concurrent.futures.ProcessPoolExecutor) -> None:
    """Terminate the pool's worker processes (shutdown alone waits for running tasks)."""
    for proc in list(getattr(pool, "_processes", {}).values()):  # no public API for this
        if proc.is_alive():
            proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


_SERVER_LOCK = threading.Lock()


def _worker_context() -> multiprocessing.context.BaseContext:
    """The start method of local workers: the warmed fork server, started here if not running
    (non-blocking: the server imports and warms up while the caller goes on; the first worker
    start waits for it). ``spawn`` where there is no ``forkserver`` (not POSIX)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    from multiprocessing import forkserver

    from mms_twin.run.worker import PRELOAD_MODULE, server_environment

    context = multiprocessing.get_context("forkserver")
    with _SERVER_LOCK:
        # The preload and the environment only act when the server (one per process) starts.
        # A server someone else started without them still works: its workers import lazily.
        context.set_forkserver_preload([PRELOAD_MODULE])
        updates = server_environment()
        previous = {k: os.environ.get(k) for k in updates}
        os.environ.update(updates)
        try:
            forkserver.ensure_running()
        finally:
            for key, value in previous.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
    return context


def worker_server_pid() -> int | None:
    """The pid of the fork server local workers are forked from, or ``None`` if none runs."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return None
    from multiprocessing import forkserver

    return getattr(forkserver._forkserver, "_forkserver_pid", None)  # no public API for this


def start_local_workers() -> None:
    """Start the local workers' fork server now, so its start-up (imports, compiled kernels,
    about a second of CPU) overlaps what this process does before :func:`map_unordered` runs
    tasks on ``jobs > 1``. Returns at once; a no-op if it runs already."""
    _worker_context()


def _local_pool(
    fn: Callable[..., Any], tasks: Mapping[Hashable, tuple[Any, ...]], jobs: int, max_restarts: int
) -> Iterator[tuple[Hashable, Any]]:
    pending = dict(tasks)
    restarts = 0
    context = _worker_context()
    while pending:
        pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=min(jobs, len(pending)), mp_context=context, initializer=_init_worker
        )
        broken = False
        try:
            futures = {pool.submit(fn, *args): key for key, args in pending.items()}
            for fut in concurrent.futures.as_completed(futures):
                key = futures[fut]
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                del pending[key]
                yield key, result
        except BaseException:
            _end_workers(pool)
            raise
        pool.shutdown(wait=True, cancel_futures=True)
        if broken and pending:
            restarts += 1
            if restarts > max_restarts:
                for key in list(pending):
                    del pending[key]
                    yield key, WorkerLost(
                        f"a worker process died {restarts} times while this run was pending "
                        "(killed or out of memory)"
                    )


def _dask(
    fn: Callable[..., Any], tasks: Mapping[Hashable, tuple[Any, ...]], scheduler: str
) -> Iterator[tuple[Hashable, Any]]:
    from mms_twin.exit_codes import InvalidInput

    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise InvalidInput("--scheduler needs Dask: pip install 'mms-twin[cluster]'") from None
    try:
        client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
    except (OSError, ValueError, TypeError) as err:
        reason = " ".join(str(err).split())
        raise InvalidInput(f"--scheduler {scheduler}: cannot reach it within {SCHEDULER_TIMEOUT:g} s ({reason})") from None
    with client:
        futures = {client.submit(fn, *args, pure=False): key for key, args in tasks.items()}
        try:
            for fut in as_completed(futures):
                key = futures[fut]
                try:
                    result = fut.result()
                except Exception as err:  # KilledWorker and the like; task errors are results
                    result = WorkerLost(f"the Dask task failed: {type(err).__name__}: {err}")
                yield key, result
        except BaseException:
            client.cancel(list(futures))
            raise


PRELOAD_THREAD = "mms-twin-preload"
"""The name of the thread that imports :func:`map_unordered`'s ``preload`` modules."""


def _import_all(modules: Sequence[str]) -> None:
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - the caller's own import will raise it where it matters
            return


@contextlib.contextmanager
def _preloading(modules: Sequence[str]) -> Iterator[None]:
    """Import ``modules`` on a thread while the body runs (this process only waits on workers
    then, so the GIL is free and the imports take no wall time where a core is idle, e.g. while
    the fork server warms up); the thread is joined on the way out, so no import is left running
    at exit (an interrupt waits for it, about half a second at most)."""
    missing = [name for name in modules if name not in sys.modules]
    thread = threading.Thread(target=_import_all, args=(missing,), name=PRELOAD_THREAD) if missing else None
    if thread is not None:
        thread.start()
    try:
        yield
    finally:
        if thread is not None:
            thread.join()


def map_unordered(
    fn: Callable[..., Any],
    tasks: Mapping[Hashable, tuple[Any, ...]],
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    max_restarts: int = 3,
    preload: Sequence[str] = (),
) -> Iterator[tuple[Hashable, Any]]:
    """Run ``fn(*args)`` for every ``key -> args`` of ``tasks``; yield ``(key, result)`` as each
    finishes (any order), ``result`` a :class:`WorkerLost` when no worker survived the task.

    Parameters
    ----------
    fn : callable
        A module-level (picklable) function; exceptions it raises propagate, so a task that must
        not stop the others catches its own errors and returns them.
    tasks : mapping
        Key -> positional arguments (plain picklable data).
    jobs : int, optional
        Local worker processes; ``None`` or ``<= 1`` runs the tasks in this process.
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:8786``); overrides ``jobs``.
    max_restarts : int
        How often a local pool whose worker died is rebuilt before the pending tasks are given up.
    preload : sequence of str
        Modules the caller needs once the tasks are done (its report: matplotlib, pyarrow). When
        the tasks run elsewhere (workers, Dask), this process imports them on a background thread
        while it waits, instead of after the last task, when nothing else runs. Ignored when the
        tasks run in this process. An import that fails is left for the caller's own import.
    """
    if scheduler:
        with _preloading(preload):
            yield from _dask(fn, tasks, scheduler)
    elif jobs is None or jobs <= 1:
        for key, args in tasks.items():
            yield key, fn(*args)
    else:
        with _preloading(preload):
            yield from _local_pool(fn, tasks, jobs, max_restarts)
