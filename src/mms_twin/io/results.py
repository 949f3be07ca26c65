"""Result files of one run: ``trace.parquet`` and ``summary.json`` (docs/contracts.md).

Every file is written atomically: into a temporary file in the same directory, flushed to disk,
then renamed over the target with :func:`os.replace`. A run interrupted mid-write leaves at most
a hidden ``.<name>.*.tmp`` file, never a truncated ``trace.parquet`` or ``summary.json``.
``write_results`` writes the trace first and the summary last, so a ``summary.json`` next to a
trace means the trace is complete.

pyarrow and ``importlib.metadata`` are imported inside the functions that use them: a run
reaches its first tick without them (docs/plant.md, "Start-up").
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import json
import math
import os
import platform
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import pyarrow as pa

# pyarrow is imported where a table is made or read, not here: a run that writes no trace (every
# sweep worker by default) writes only JSON and need not load it (nor start its allocator thread).

__all__ = [
    "SUMMARY_FILE",
    "TRACE_FILE",
    "atomic_path",
    "read_summary",
    "read_trace",
    "to_json_compatible",
    "trace_table",
    "versions",
    "write_json",
    "write_results",
    "write_trace",
]

TRACE_FILE = "trace.parquet"
SUMMARY_FILE = "summary.json"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success move it onto ``path`` atomically.

    The caller writes the whole file to the yielded path. If the block raises, the temporary file
    is removed and ``path`` is left as it was (absent, or the previous complete version).

    Parameters
    ----------
    path : path-like
        Final destination; its directory must exist.
    """
    target = Path(path)
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        # mkstemp makes the file private (0600); give the result the usual umask permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        yield tmp
        # Make the content durable before the rename makes it visible.
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def to_json_compatible(value: Any) -> Any:
    """Convert ``value`` into strict-JSON data: non-finite floats become ``None``.

    Handles dicts, lists/tuples, numpy scalars and arrays, enums (their value), paths (str),
    dataclasses and pydantic models (their fields). Anything else must already be a JSON type.
    """
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return [to_json_compatible(v) for v in value.tolist()]
    if isinstance(value, Mapping):
        return {str(k): to_json_compatible(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json_compatible(v) for v in value]
    if isinstance(value, enum.Enum):
        return to_json_compatible(value.value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_json_compatible({f.name: getattr(value, f.name) for f in dataclasses.fields(value)})
    if hasattr(value, "model_dump"):  # pydantic model
        return to_json_compatible(value.model_dump(mode="python"))
    raise TypeError(f"cannot write {type(value).__name__} to JSON: {value!r}")


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as strict, indented JSON (NaN/±Infinity as ``null``), atomically."""
    text = json.dumps(to_json_compatible(data), indent=2, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def trace_table(trace: Mapping[str, npt.ArrayLike]) -> pa.Table:
    """Trace columns as the Arrow table :func:`write_trace` writes (float64, order as given, each
    field's metadata holding its ``unit``, :func:`mms_twin.io.trace.column_unit`).

    Parameters
    ----------
    trace : mapping str -> array_like, each shape (n,)
        Columns in schema order (e.g. ``TraceBuffer.as_dict()``); all the same length.
    """
    arrays = {name: np.asarray(col, dtype=np.float64) for name, col in trace.items()}
    lengths = {a.shape for a in arrays.values()}
    if len(lengths) > 1 or any(len(s) != 1 for s in lengths):
        shapes = {name: a.shape for name, a in arrays.items()}
        raise ValueError(f"trace columns must be 1-D and of equal length, got shapes {shapes}")
    import pyarrow as pa

    from mms_twin.io.trace import column_unit

    schema = pa.schema([pa.field(name, pa.float64(), metadata={"unit": column_unit(name)}) for name in arrays])
    return pa.table({name: pa.array(a, type=pa.float64()) for name, a in arrays.items()}, schema=schema)


def write_trace(path: str | os.PathLike[str], trace: Mapping[str, npt.ArrayLike]) -> Path:
    """Write trace columns as Parquet, float64, column order as given, atomically; each field's
    metadata holds its ``unit`` (:func:`mms_twin.io.trace.column_unit`).

    Parameters
    ----------
    path : path-like
        Destination ``.parquet`` file.
    trace : mapping str -> array_like, each shape (n,)
        Columns in schema order (e.g. ``TraceBuffer.as_dict()``); all the same length.
    """
    import pyarrow.parquet as pq

    table = trace_table(trace)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def write_results(
    out_dir: str | os.PathLike[str],
    *,
    summary: Mapping[str, Any],
    trace: Mapping[str, npt.ArrayLike],
) -> tuple[Path, Path]:
    """Write ``out_dir/trace.parquet`` then ``out_dir/summary.json``, each atomically.

    Parameters
    ----------
    out_dir : path-like
        Run directory; created if missing.
    summary : mapping
        The run summary (metrics, resolved scenario, versions, ...); made strict-JSON by
        :func:`to_json_compatible`.
    trace : mapping str -> array_like
        One row per control tick, columns in schema order.

    Returns
    -------
    (trace_path, summary_path)
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trace_path = write_trace(out / TRACE_FILE, trace)
    summary_path = write_json(out / SUMMARY_FILE, summary)
    return trace_path, summary_path


def read_trace(path: str | os.PathLike[str]) -> dict[str, npt.NDArray[np.float64]]:
    """Columns of a ``trace.parquet`` (or of the run directory holding one), in file order.

    The arrays are float64 and read-only (zero-copy from Arrow); copy one to modify it.
    """
    p = Path(path)
    if p.is_dir():
        p = p / TRACE_FILE
    import pyarrow.parquet as pq

    # one file, read on this thread: read_table's dataset path starts pyarrow's thread pools,
    # which would keep a coordinating process from forking its plots (mms_twin.io.forked)
    table = pq.ParquetFile(p, pre_buffer=False).read(use_threads=False)
    return {name: table.column(name).to_numpy() for name in table.column_names}


def read_summary(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The dict in a ``summary.json`` (or in the run directory holding one)."""
    p = Path(path)
    if p.is_dir():
        p = p / SUMMARY_FILE
    with open(p, encoding="utf-8") as fh:
        return json.load(fh)


@functools.cache  # a metadata lookup costs ~10 ms, paid per run in a sweep otherwise
def _package_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("mms-twin")
    except metadata.PackageNotFoundError:  # running from a source tree (PYTHONPATH=src)
        from mms_twin import __version__

        return __version__


@functools.cache
def _rerun_version() -> str:
    """rerun-sdk's version from its metadata: importing rerun costs ~1 s, which a run that
    records nothing (every sweep worker) need not pay."""
    from importlib import metadata

    try:
        return metadata.version("rerun-sdk")
    except metadata.PackageNotFoundError:
        import rerun

        return rerun.__version__


@functools.cache
def _pyarrow_version() -> str:
    """pyarrow's version from its metadata (the same string as ``pyarrow.__version__``), so a
    run that writes no trace does not import it."""
    from importlib import metadata

    try:
        return metadata.version("pyarrow")
    except metadata.PackageNotFoundError:
        import pyarrow

        return pyarrow.__version__


def versions() -> dict[str, str]:
    """Versions a run depends on: ``mujoco``, ``numpy``, ``rerun-sdk``, ``mms-twin``, ``python``
    (plus ``pyarrow``), for ``summary.json``."""
    import mujoco

    return {
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "rerun-sdk": _rerun_version(),
        "mms-twin": _package_version(),
        "python": platform.python_version(),
        "pyarrow": _pyarrow_version(),
    }
