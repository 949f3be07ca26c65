"""The per-tick trace: its column schema and a preallocated buffer the closed loop writes into.

The schema lives here and only here (:func:`standard_columns`); ``trace.parquet``, the metrics,
the Rerun sink and the comparison plots all read columns by these names.

Layout of the standard schema (one row per control tick, all float64, SI units)::

    time                       s, controller clock
    load_angle, load_velocity  rad, rad/s, true load state
    reference                  y_d, rad
    reference_velocity         dy_d/dt, rad/s
    error                      e = load_angle - reference, rad (docs/method.md §7)
    envelope                   rho_env(t), rad, the scenario's prescribed envelope
    motor1_angle..motor4_angle             rad, motor side
    motor1_velocity..motor4_velocity       rad/s, motor side
    motor1_torque..motor4_torque           N·m, applied, motor side (bias included)
    motor1_bias..motor4_bias               N·m, the bias part of the torque, motor side
    z1..z4                                 z_i = motor_angle_i/n - load_angle, rad, load side
    mesh1_torque..mesh4_torque             N·m, transmitted to the load, load side
    penetration                m, deepest tooth penetration in the last period
    meas.load_angle, meas.load_velocity    rad, rad/s: what the controller saw (encoders, after faults)
    meas.motor1_angle..meas.motor4_angle         rad, motor side, as sensed
    meas.motor1_velocity..meas.motor4_velocity   rad/s, motor side, as sensed
    ctrl.<name>                the controller's ``signal_names``, in its order

Every column's unit is in :func:`column_unit` and in ``trace.parquet``'s field metadata
(``unit``; docs/contracts.md).

Each per-motor quantity occupies four *adjacent* columns in motor order, so a writer fills it
from a shape-(4,) array with one slice. :func:`trace_layout` derives every position from the
schema, so the closed loop writes by field, never by a typed-in name or number.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence

import numpy as np
import numpy.typing as npt

from mms_twin.interface import MOTOR_NAMES

__all__ = [
    "BASE_COLUMNS",
    "CTRL_PREFIX",
    "CTRL_SIGNAL_UNITS",
    "MEAS_PREFIX",
    "MOTOR_QUANTITIES",
    "PENETRATION_COLUMN",
    "TraceBuffer",
    "TraceLayout",
    "column_unit",
    "motor_columns",
    "standard_columns",
    "trace_layout",
]

BASE_COLUMNS: tuple[str, ...] = (
    "time",
    "load_angle",
    "load_velocity",
    "reference",
    "reference_velocity",
    "error",
    "envelope",
)
"""Scalar columns that open every trace, in order."""

MOTOR_QUANTITIES: tuple[str, ...] = (
    "motor{i}_angle",
    "motor{i}_velocity",
    "motor{i}_torque",
    "motor{i}_bias",
    "z{i}",
    "mesh{i}_torque",
)
"""Per-motor column patterns, each expanded for i = 1..4 into four adjacent columns."""

PENETRATION_COLUMN = "penetration"
"""The scalar column between the per-motor blocks and the controller's signals."""

CTRL_PREFIX = "ctrl."
"""Prefix of the controller's internal signals in the trace."""

MEAS_PREFIX = "meas."
"""Prefix of what the controller saw: the encoder readings (noise, quantisation, faults)."""

MEAS_SCALARS: tuple[str, ...] = ("meas.load_angle", "meas.load_velocity")
MEAS_MOTOR_QUANTITIES: tuple[str, ...] = ("meas.motor{i}_angle", "meas.motor{i}_velocity")

_UNITS: dict[str, str] = {
    "time": "s", "load_angle": "rad", "load_velocity": "rad/s", "reference": "rad",
    "reference_velocity": "rad/s", "error": "rad", "envelope": "rad", "penetration": "m",
    "angle": "rad", "velocity": "rad/s", "torque": "N·m", "bias": "N·m",
}  # fmt: skip

CTRL_SIGNAL_UNITS: dict[str, str] = {
    # pid (docs/method.md §6); error = load_angle − reference like the trace's own error
    "error": "rad", "error_rate": "rad/s", "integral": "rad·s", "command": "N·m", "saturated": "1",
    # the DSC chain (docs/method.md §4; load-referred)
    "e1": "rad", "e2": "rad/s", "e3": "rad", "e4": "rad/s",
    "alpha1": "rad/s", "alpha1_filtered": "rad/s", "alpha1_rate": "rad/s²",
    "alpha2": "rad", "alpha2_filtered": "rad", "alpha2_rate": "rad/s",
    "alpha3": "rad/s", "alpha3_filtered": "rad/s", "alpha3_rate": "rad/s²",
    "demand_torque": "N·m", "mesh_torque_estimate": "N·m", "load_friction_estimate": "N·m",
    "motor_friction_estimate": "N·m", "wesn_load_weight_norm": "1", "wesn_motor_weight_norm": "1",
    "common_command": "N·m", "bias_activation": "1", "bias_active": "1", "bias_preload": "N·m",
    "bias_funnel_radius": "rad", "bias_funnel_clipped": "1",
}  # fmt: skip
"""Units of the built-in controllers' signals (``"1"``: dimensionless or a 0/1 flag)."""


def column_unit(name: str) -> str:
    """The unit of trace column ``name`` (SI, as in the module docstring).

    ``"1"`` is dimensionless or a 0/1 flag; a plugin controller's signal not listed in
    :data:`CTRL_SIGNAL_UNITS` is ``"unspecified"``.
    """
    if name.startswith(CTRL_PREFIX):
        return CTRL_SIGNAL_UNITS.get(name[len(CTRL_PREFIX):], "unspecified")
    base = name[len(MEAS_PREFIX):] if name.startswith(MEAS_PREFIX) else name
    if base in _UNITS:
        return _UNITS[base]
    if base.startswith("z") and base[1:].isdigit():
        return "rad"
    return _UNITS.get(base.rsplit("_", 1)[-1], "unspecified")



def motor_columns(pattern: str) -> tuple[str, ...]:
    """The four column names of one per-motor quantity, e.g. ``"motor{i}_torque"``."""
    return tuple(pattern.format(i=i) for i in range(1, len(MOTOR_NAMES) + 1))


def standard_columns(signal_names: Sequence[str]) -> tuple[str, ...]:
    """The fixed trace schema followed by the controller's signals as ``ctrl.<name>``.

    Parameters
    ----------
    signal_names : sequence of str
        The controller's ``signal_names`` (without prefix), in its order.

    Returns
    -------
    tuple of str
        Column names in trace order (see the module docstring for units and sides).

    Raises
    ------
    ValueError
        If a signal name is empty or repeated.
    """
    columns = list(BASE_COLUMNS)
    for pattern in MOTOR_QUANTITIES:
        columns.extend(motor_columns(pattern))
    columns.append(PENETRATION_COLUMN)
    columns.extend(MEAS_SCALARS)
    for pattern in MEAS_MOTOR_QUANTITIES:
        columns.extend(motor_columns(pattern))
    for name in signal_names:
        if not name:
            raise ValueError(f"controller.signal_names must be non-empty strings, got {name!r}")
        columns.append(CTRL_PREFIX + name)
    return tuple(columns)


@dataclasses.dataclass(frozen=True, slots=True)
class TraceLayout:
    """Where each quantity sits in a row of :func:`standard_columns`: an index per scalar column
    (field name = column name, ``.`` as ``_``: ``meas_load_angle``) and a slice per per-motor
    block (field name = the pattern of :data:`MOTOR_QUANTITIES` or :data:`MEAS_MOTOR_QUANTITIES`
    without ``{i}``, e.g. ``motor_angle``, ``z``, ``mesh_torque``, ``meas_motor_angle``).

    ``signals`` is the slice of the ``ctrl.<name>`` columns, in the controller's order.
    """

    time: int
    load_angle: int
    load_velocity: int
    reference: int
    reference_velocity: int
    error: int
    envelope: int
    penetration: int
    motor_angle: slice
    motor_velocity: slice
    motor_torque: slice
    motor_bias: slice
    z: slice
    mesh_torque: slice
    meas_load_angle: int
    meas_load_velocity: int
    meas_motor_angle: slice
    meas_motor_velocity: slice
    signals: slice


def _block_field(pattern: str) -> str:
    return pattern.replace("{i}", "").replace(".", "_")


def trace_layout(columns: Sequence[str]) -> TraceLayout:
    """The :class:`TraceLayout` of ``columns`` (a :func:`standard_columns` schema).

    Every column of the schema gets exactly one place: a schema column without a layout field
    (or the reverse) is a ``TypeError`` here, so the schema and its writers cannot drift apart.

    Raises
    ------
    ValueError
        If a per-motor block is not four adjacent columns in motor order, or the controller's
        signals are not the contiguous tail.
    """
    cols = tuple(columns)
    index = {name: j for j, name in enumerate(cols)}
    places: dict[str, int | slice] = {name: index[name] for name in (*BASE_COLUMNS, PENETRATION_COLUMN)}
    places.update({_block_field(name): index[name] for name in MEAS_SCALARS})
    for pattern in (*MOTOR_QUANTITIES, *MEAS_MOTOR_QUANTITIES):
        names = motor_columns(pattern)
        first = index[names[0]]
        if cols[first:first + len(names)] != names:
            raise ValueError(f"trace.columns: {pattern} must be {len(names)} adjacent columns in motor order")
        places[_block_field(pattern)] = slice(first, first + len(names))
    ctrl = [j for j, name in enumerate(cols) if name.startswith(CTRL_PREFIX)]
    start = ctrl[0] if ctrl else len(cols)
    if ctrl != list(range(start, len(cols))):
        raise ValueError(f"trace.columns: the {CTRL_PREFIX}<name> columns must be the contiguous tail")
    places["signals"] = slice(start, len(cols))
    covered = sum(1 if isinstance(p, int) else p.stop - p.start for p in places.values())
    if covered != len(cols):
        raise ValueError(f"trace.columns: {len(cols) - covered} column(s) outside the standard schema")
    return TraceLayout(**places)  # type: ignore[arg-type]


class TraceBuffer:
    """Preallocated float64 table, one row per control tick, written one row at a time.

    Storage is one C-contiguous ``(capacity, n_columns)`` array, so writing a tick is a single
    contiguous row copy. Unwritten cells are NaN (a half-filled row is visible as such). If more
    rows than ``capacity`` are appended the buffer doubles (amortised O(1)); size it from the
    scenario's tick count to never pay that.

    Parameters
    ----------
    columns : sequence of str
        Column names, unique; usually :func:`standard_columns`.
    capacity : int
        Rows to preallocate, >= 1.

    Examples
    --------
    >>> buf = TraceBuffer(("time", "x"), capacity=2)
    >>> buf.append(np.array([0.0, 1.5]))
    >>> row = buf.next_row(); row[:] = (0.001, 1.6)
    >>> len(buf), buf.column("x").tolist()
    (2, [1.5, 1.6])
    """

    __slots__ = ("_columns", "_index", "_data", "_n")

    def __init__(self, columns: Sequence[str], capacity: int) -> None:
        cols = tuple(columns)
        if len(set(cols)) != len(cols):
            dupes = sorted({c for c in cols if cols.count(c) > 1})
            raise ValueError(f"trace.columns must be unique, got duplicates {dupes}")
        if not cols:
            raise ValueError("trace.columns must be non-empty, got ()")
        if not (isinstance(capacity, (int, np.integer)) and capacity >= 1):
            raise ValueError(f"trace.capacity must be an integer >= 1, got {capacity!r}")
        self._columns = cols
        self._index = {name: j for j, name in enumerate(cols)}
        self._data = np.full((int(capacity), len(cols)), np.nan)
        self._n = 0

    # -- writing (hot path) -------------------------------------------------------------------

    def append(self, values: npt.ArrayLike) -> None:
        """Write one row, ``values`` of shape ``(n_columns,)`` in column order."""
        n = self._n
        if n == self._data.shape[0]:
            self._grow()
        self._data[n] = values
        self._n = n + 1

    def next_row(self) -> npt.NDArray[np.float64]:
        """Claim the next row and return it as a writable view, shape ``(n_columns,)``.

        Lets the loop fill a row by slices without building a temporary array; the row counts as
        written as soon as it is claimed.
        """
        n = self._n
        if n == self._data.shape[0]:
            self._grow()
        self._n = n + 1
        return self._data[n]

    def reserve(self, n: int) -> npt.NDArray[np.float64]:
        """The next ``n`` rows as a writable view, shape ``(n, n_columns)``, for a writer that
        fills many rows in one call (the compiled loop, run/fused.py); none counts as written
        until :meth:`commit`."""
        while self._n + n > self._data.shape[0]:
            self._grow()
        return self._data[self._n:self._n + n]

    def commit(self, n: int) -> None:
        """Count the first ``n`` rows of the last :meth:`reserve` as written."""
        if not 0 <= self._n + n <= self._data.shape[0]:
            raise ValueError(f"trace.commit: {n} rows past the {self._data.shape[0] - self._n} reserved")
        self._n += n

    def _grow(self) -> None:
        grown = np.full((2 * self._data.shape[0], self._data.shape[1]), np.nan)
        grown[: self._n] = self._data[: self._n]
        self._data = grown

    # -- reading ------------------------------------------------------------------------------

    @property
    def columns(self) -> tuple[str, ...]:
        """Column names in order."""
        return self._columns

    @property
    def capacity(self) -> int:
        """Rows currently allocated."""
        return self._data.shape[0]

    def __len__(self) -> int:
        return self._n

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self) -> Iterator[str]:
        return iter(self._columns)

    def index(self, name: str) -> int:
        """Position of column ``name`` in a row (raises ``KeyError`` naming it if absent)."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"trace has no column {name!r}") from None

    def column(self, name: str) -> npt.NDArray[np.float64]:
        """Rows written so far of one column: a strided read-only view, shape ``(len(self),)``.

        The view is invalidated by a later growth of the buffer; copy it to keep it.
        """
        view = self._data[: self._n, self.index(name)]
        view.flags.writeable = False
        return view

    def rows(self, start: int = 0, stop: int | None = None) -> npt.NDArray[np.float64]:
        """Read-only view of written rows ``start:stop``, shape ``(rows, n_columns)``."""
        stop = self._n if stop is None else min(stop, self._n)
        view = self._data[start:stop]
        view.flags.writeable = False
        return view

    def as_dict(self, start: int = 0, stop: int | None = None) -> dict[str, npt.NDArray[np.float64]]:
        """Rows ``start:stop`` (default: all written) as contiguous copies, ``{name: (rows,)}``.

        Column order is schema order; the arrays share no memory with the buffer (safe to keep and to write).
        """
        block = np.array(self.rows(start, stop).T, order="C", copy=True)
        return {name: block[j] for j, name in enumerate(self._columns)}
