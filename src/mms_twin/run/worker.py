"""The local worker processes of ``sweep`` and ``compare``: forked from one warmed fork server.

A fresh Python process pays about a second of CPU before its first tick: the imports (numpy,
MuJoCo, pydantic, numba and, through numba's BLAS check, scipy) and loading the compiled kernels
from numba's cache (numba builds its typing registries on first use). With ``spawn`` every worker
paid it, on the same two cores the runs need. Instead :mod:`mms_twin.run.executor` starts one
*fork server* (``multiprocessing`` start method ``forkserver``) that imports
:mod:`mms_twin.run._worker_preload`, which calls :func:`warm_up` once; each worker is then a
``fork`` of that single-threaded, warmed process and starts with everything loaded.

The fork server is started with

- :data:`THREAD_CAPS` in its environment (unless the caller set them): one thread per BLAS/OpenMP
  pool, so the server is single-threaded when it forks (no lock held by another thread), and two
  workers on two cores do not each keep spinning BLAS threads. The runs' linear algebra is 4×4,
  below any library's threading threshold, so their results do not depend on it;
- the folder that holds the parent's ``mms_twin`` package first on ``PYTHONPATH`` unless it is
  a site-packages folder, so the server preloads the same code the parent runs (a source tree,
  not another, installed copy);
- :data:`NO_GL` unless the caller set ``MUJOCO_GL``: a worker never renders, and with OpenGL
  enabled ``import mujoco`` loads GLFW, whose Python package starts a second interpreter to ask
  the library's version (~40 ms of the server's start-up, before any run can begin).

Nothing here imports Rerun, pyarrow or matplotlib: a sweep run without ``trace`` or
``recording`` needs none of them (they are imported in the worker when a run asks for them).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["NO_GL", "PRELOAD_MODULE", "THREAD_CAPS", "server_environment", "warm_up"]

PRELOAD_MODULE = "mms_twin.run._worker_preload"
"""The module the fork server imports before it forks any worker."""

THREAD_CAPS = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}
"""Thread-pool sizes the fork server (hence every worker) starts with, unless already set."""

NO_GL = {"MUJOCO_GL": "disable"}
"""MuJoCo without OpenGL (no renderer, no GLFW) in the fork server, unless already set."""


def server_environment(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The variables to set (on top of ``environ``, default ``os.environ``) while the fork server
    is started: :data:`THREAD_CAPS` and :data:`NO_GL` not already set, and ``PYTHONPATH`` led by
    the folder that holds this ``mms_twin`` package (unless that is a site-packages folder)."""
    import site

    environ = dict(os.environ if environ is None else environ)
    updates = {k: v for k, v in {**THREAD_CAPS, **NO_GL}.items() if k not in environ}
    root = str(Path(__file__).resolve().parents[2])
    installed = {str(Path(p).resolve()) for p in [*site.getsitepackages(), site.getusersitepackages()]}
    path = [p for p in environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    # an installed package is found anyway; a source tree (PYTHONPATH, editable install) is led
    if root not in installed and (not path or os.path.abspath(path[0]) != root):
        updates["PYTHONPATH"] = os.pathsep.join([root, *path])
    return updates


def warm_up() -> None:
    """Import what a run needs and load every compiled kernel: a few ticks of ``proposed`` (the
    controller with the most kernels: CHD, WESN) on the twin and on the lumped plant, in memory
    (no files). Then move every object into the permanent GC generation (``gc.freeze``), so the
    forked workers' collections do not touch, hence copy, the server's pages. No full collection
    first: it finds ~30 unreachable objects among ~140 000 and costs 40–80 ms, all of it before
    the first worker can start.

    Never raises: a warm-up that fails only costs the workers the time it would have saved, and
    the run itself reports what is wrong.
    """
    import gc

    try:
        import mms_twin.run.sweep  # noqa: F401  (the task function of sweep; compare's is light)
        from mms_twin.run.runner import execute
        from mms_twin.run.scenario import parse_scenario

        for kind in ("twin", "lumped"):
            scenario = parse_scenario(
                {"name": "warm-up", "duration": 0.004, "plant": {"kind": kind}, "controller": "proposed"},
                source="worker warm-up",
            )
            execute(scenario, out_dir=None, quiet=True)
    except Exception:  # noqa: BLE001 - see the docstring
        pass
    gc.freeze()
