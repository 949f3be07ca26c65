"""Independent pieces of a report done at once in forked copies of this process, when that is safe.

A report's plots (matplotlib on Agg, ~0.1 s each) do not depend on one another. With
``--jobs N`` the cores that ran the runs are idle once the last run is in, so
:func:`run_in_forks` does the first group of plots here and each other group in a ``fork`` of
this process, which starts with matplotlib loaded and the rows in memory (no import, nothing
pickled). On 2 cores this takes a sweep's four plots from ~0.45 to ~0.25 s.

Forking is safe only in a process with one thread: another thread may hold a lock (the
allocator's, an import lock) that the child would then wait on forever, and Python 3.12+ warns
about it. So a fork happens only when this process has exactly one thread, counted by the
kernel (``/proc/self/task``, so BLAS pools and allocator threads count too). ``mms-twin sweep``
and ``compare`` with ``--jobs`` above 1 only coordinate, and cap their own pools before
importing numpy or pyarrow (:func:`prepare_coordinator`) so that this holds. Elsewhere (``--jobs
1``, a Dask client's threads, not Linux) every group runs here, one after another.

A group whose child fails (an exception, a signal) is done again here, so a plot is never lost
to a child; its error, if it has one, is then raised here as if nothing had been forked.
"""

from __future__ import annotations

import functools
import os
import sys
import threading
from collections.abc import Callable, Sequence

__all__ = ["COORDINATOR_ENV", "prepare_coordinator", "run_in_forks", "run_split", "single_threaded"]

COORDINATOR_ENV = {
    "numpy": {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
    "pyarrow": {"JE_ARROW_MALLOC_CONF": "background_thread:false"},  # jemalloc's own thread
}
"""Per library, the variables that keep a coordinating process single-threaded if they are set
before it is imported: one-thread BLAS/OpenMP pools, no allocator background thread."""


def prepare_coordinator() -> None:
    """Set :data:`COORDINATOR_ENV` in this process's environment, for each library not imported
    yet and each variable not set already (the user's settings win). For a process that hands its
    work to other processes (``--jobs`` above 1): its own linear algebra is small, so one thread
    per pool costs it nothing, and staying single-threaded lets :func:`run_in_forks` fork."""
    for module, variables in COORDINATOR_ENV.items():
        if module not in sys.modules:
            for key, value in variables.items():
                os.environ.setdefault(key, value)


def single_threaded() -> bool:
    """True if this process has exactly one thread, counting the ones Python does not know of
    (Linux only: ``False`` where ``/proc/self/task`` cannot be read)."""
    if threading.active_count() != 1:
        return False
    try:
        return len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False


def run_in_forks(groups: Sequence[Callable[[], object]]) -> int:
    """Call every function of ``groups``: the first here, the others at the same time in forked
    children when this process is :func:`single_threaded`; returns how many ran in children.

    A child's result is not returned (the groups write files); a child that does not exit 0 has
    its group called again here, after the others. Without forking, the groups are called here
    in order. Exceptions of a group called here propagate (the children are reaped first).
    """
    groups = list(groups)
    children: dict[int, Callable[[], object]] = {}
    here = groups
    if len(groups) > 1 and hasattr(os, "fork") and single_threaded():
        here = groups[:1]
        for k, group in enumerate(groups[1:], start=1):
            try:
                pid = os.fork()
            except OSError:  # no process left (ulimit): the rest here
                here = [groups[0], *groups[k:]]
                break
            if pid == 0:  # pragma: no cover - the child; its outcome is checked by the parent
                code = 1
                try:
                    group()
                    code = 0
                finally:
                    os._exit(code)  # no atexit, no flush of buffers copied from the parent
            children[pid] = group
    failed: list[Callable[[], object]] = []
    try:
        for group in here:
            group()
    finally:
        for pid, group in children.items():
            _, status = os.waitpid(pid, 0)
            if os.waitstatus_to_exitcode(status) != 0:
                failed.append(group)
    for group in failed:
        group()
    return len(children) - len(failed)


def run_split(tasks: Sequence[Callable[[], object]], processes: int) -> int:
    """Call every task, split round-robin into up to ``processes`` groups that
    :func:`run_in_forks` runs at once (one group, in order here, for ``processes`` <= 1); returns
    how many groups ran in children."""
    groups = max(1, min(processes, len(tasks)))
    return run_in_forks([functools.partial(_call_all, tasks[k::groups]) for k in range(groups)])


def _call_all(tasks: Sequence[Callable[[], object]]) -> None:
    for task in tasks:
        task()
