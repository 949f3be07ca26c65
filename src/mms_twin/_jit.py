"""A deferred ``numba.njit``: numba is imported and the kernel compiled at its first call.

Importing numba costs about a third of a second, which ``mms-twin validate`` (schema only, no
simulation) must not pay. Modules that define kernels write ``from mms_twin._jit import njit``
instead of ``from numba import njit``; the decorated function is a :class:`DeferredKernel` until
first called. Then it

1. replaces every deferred kernel it references by name (``co_names``) in its module's globals
   with the compiled dispatcher, so numba types them as ordinary compiled functions (a kernel
   called from another kernel, also across modules: ``from friction import friction_kernel``);
2. compiles itself with exactly the options given (same ``cache=True`` entries as before),
3. with ``cache=True``, makes its cache entry depend on the source files of the kernels it calls
   as well as its own (:func:`_stamp_sources`): numba checks only the caller's file, so after an
   edit of a callee in another file (a ``git pull`` into an editable install) it would load the
   caller with the old callee compiled in, and
4. rebinds its own name in its module's globals to the dispatcher.

After that, calls from its own module go straight to numba's dispatcher; a name imported into
another module (``from chd import chd_advance``) keeps the wrapper and pays one Python call
more. The compiled code is the one ``numba.njit`` would have made at import, so results are
bit-identical.

The first kernel of a process also sets up numba's CPU target (:func:`numba_module`), once:
importing numba's typing and lowering registries, which is what a kernel loaded from the cache
costs on first use. numba probes for BLAS there by importing ``scipy.linalg`` (0.15–0.3 s, most
of it scipy's array-API layer importing ``numpy.f2py``), only to know whether ``np.dot`` may call
BLAS; none of our kernels does. That probe is skipped, and numba's flag then set to what the
probe finds whenever scipy is installed, so a kernel compiled later (a plugin's ``np.dot``) is
typed and lowered as numba would, importing ``scipy.linalg`` at that point (docs/plant.md,
"Start-up").
"""

from __future__ import annotations

import functools
import importlib.util
import os
import sys
from collections.abc import Callable
from typing import Any

__all__ = ["DeferredKernel", "checked_cfunc", "njit", "numba_module", "register_sources"]

_BLAS_PROBE = "scipy.linalg.cython_blas"
"""The module numba imports at its CPU-target set-up to learn whether BLAS is there."""
_target_ready = False


def numba_module() -> Any:
    """``numba``, with its CPU target set up (once per process) without importing scipy.linalg.

    During the set-up ``sys.modules`` maps :data:`_BLAS_PROBE` to ``None``, so numba's probe
    (``numba.np.arraymath._HAVE_BLAS``) fails at once instead of importing scipy.linalg; then
    the entry is removed and the flag set to whether scipy is installed (what the probe would
    have found). If numba's target was already set up, or scipy.linalg already imported (the
    probe then costs nothing), nothing is changed.
    """
    global _target_ready
    import numba

    if _target_ready:
        return numba
    _target_ready = True
    if "numba.np.arraymath" in sys.modules or _BLAS_PROBE in sys.modules:
        return numba
    from numba.core.registry import cpu_target

    sys.modules[_BLAS_PROBE] = None  # type: ignore[assignment]  # an import of it fails at once
    try:
        cpu_target.target_context.refresh()  # numba's registries, arraymath among them
    finally:
        if sys.modules.get(_BLAS_PROBE, ...) is None:
            del sys.modules[_BLAS_PROBE]
    arraymath = sys.modules.get("numba.np.arraymath")
    if arraymath is not None and hasattr(arraymath, "_HAVE_BLAS"):
        arraymath._HAVE_BLAS = importlib.util.find_spec("scipy") is not None
    return numba


_SOURCE_FILES: dict[int, frozenset[str]] = {}
"""Source files a compiled kernel's code comes from (its own and its callees'), by id of its
dispatcher."""


def register_sources(obj: Any, *files: str) -> None:
    """Make every cached kernel that references ``obj`` by a global name (a numba intrinsic, a
    compiled helper that is not a :class:`DeferredKernel`) depend on ``files`` as well, as the
    callee files of step 3 of the module docstring."""
    _SOURCE_FILES[id(obj)] = frozenset(os.path.abspath(f) for f in files)


def _stamp_sources(dispatcher: Any, files: frozenset[str]) -> None:
    """Extend the freshness stamp of ``dispatcher``'s cache index, numba's (mtime, size) of the
    kernel's own file, by the (path, mtime, size) of every other file in ``files``: an index
    saved under another stamp is stale, so the kernel is compiled again and saved under the new
    one. numba's cache internals (``_cache._cache_file._source_stamp``, numba 0.5x–0.6x) are
    used when present; otherwise numba's own check stays as it is."""
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    stamp = getattr(cache_file, "_source_stamp", None)
    own = os.path.abspath(dispatcher.py_func.__code__.co_filename)
    others = []
    for path in sorted(files - {own}):
        try:
            st = os.stat(path)
        except OSError:
            continue
        others.append((path, st.st_mtime, st.st_size))
    if stamp is not None and others:
        cache_file._source_stamp = (stamp, tuple(others))


class DeferredKernel:
    """A Python function to be compiled by ``numba.njit(**options)`` on first use."""

    def __init__(self, py_func: Callable[..., Any], options: dict[str, Any]) -> None:
        self.py_func = py_func
        self._options = options
        self._dispatcher: Any = None
        functools.update_wrapper(self, py_func)

    def compiled(self) -> Any:
        """The numba dispatcher (imports numba and compiles on the first call)."""
        if self._dispatcher is None:
            numba = numba_module()
            namespace = self.py_func.__globals__
            files = {os.path.abspath(self.py_func.__code__.co_filename)}
            for name in self.py_func.__code__.co_names:
                value = namespace.get(name)
                if isinstance(value, DeferredKernel):
                    value = namespace[name] = value.compiled()
                files |= _SOURCE_FILES.get(id(value), frozenset())
            dispatcher = numba.njit(**self._options)(self.py_func)
            if self._options.get("cache"):
                _stamp_sources(dispatcher, frozenset(files))
            _SOURCE_FILES[id(dispatcher)] = frozenset(files)
            self._dispatcher = dispatcher
            if namespace.get(self.py_func.__name__) is self:
                namespace[self.py_func.__name__] = self._dispatcher
        return self._dispatcher

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.compiled()(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:  # signatures, inspect_types, ... of the dispatcher
        if name.startswith("__") or name in {"py_func", "_options", "_dispatcher"}:
            raise AttributeError(name)
        return getattr(self.compiled(), name)


def njit(*args: Any, **options: Any) -> Any:
    """``@njit`` or ``@njit(cache=True, ...)``, as ``numba.njit``, compiled at first call."""
    if args and callable(args[0]) and len(args) == 1 and not options:
        return DeferredKernel(args[0], {})
    if args:
        raise TypeError("mms_twin._jit.njit takes keyword options only (no signatures)")
    return lambda func: DeferredKernel(func, options)


def checked_cfunc(compile_cfunc: Callable[[bool], Any], reported: Callable[[Any], tuple[int, ...]],
                  expected: tuple[int, ...]) -> Any | None:
    """A numba ``cfunc`` whose compiled-in constants are ``expected``, or None.

    ``compile_cfunc(cache)`` makes the cfunc (from numba's cache if ``cache``); ``reported(fn)``
    asks the compiled function for the constants it was compiled with (struct offsets, table
    sizes). numba keys its cache on the source file only, so an entry compiled under another
    MuJoCo's struct layout, or before an edit of the constants in another module, loads as if
    fresh: such an entry is flushed and compiled again into the cache, uncached if the cache
    cannot be flushed; None if even a fresh compile disagrees.
    """
    function = compile_cfunc(True)
    if reported(function) != expected:
        flush = getattr(getattr(function, "_cache", None), "flush", None)
        if flush is not None:
            flush()
            function = compile_cfunc(True)
        if reported(function) != expected:
            function = compile_cfunc(False)
        if reported(function) != expected:
            return None
    return function
