"""Machine logs: what a rig records, read and checked for ``mms-twin calibrate``.

A log is a Parquet or CSV table with one row per control tick and the trace's own column names
(docs/contracts.md), so a ``trace.parquet`` of ``mms-twin run`` is a log:

==================  ==============================================================
``time``            s, strictly increasing, one fixed step (the control period)
``motor{i}_torque`` N·m, motor side, the torque applied over [t_k, t_k+1), i = 1..4
``motor{i}_angle``  rad, motor side, the encoder reading at t_k
``load_angle``      rad, the load encoder reading at t_k
==================  ==============================================================

Optional columns ``motor{i}_velocity`` and ``load_velocity`` (rad/s) are kept when present.
Every rule broken raises :class:`LogError`, whose text is the one line the CLI prints
(``FILE: COLUMN: RULE``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mms_twin.control.base import N_MOTORS

__all__ = ["LogError", "MachineLog", "encoder_floor", "read_log", "required_columns", "write_log"]

FloatArray = npt.NDArray[np.float64]

MIN_SAMPLES = 100
"""Fewest rows a log may have (0.1 s at 1 kHz): fewer cannot hold one calibration window."""

TIME_JITTER = 1e-6
"""Largest relative deviation of one time step from the log's median step."""


class LogError(ValueError):
    """An invalid log; ``str(err)`` is ``"FILE: COLUMN: RULE"``, one line."""

    def __init__(self, source: str, column: str, rule: str) -> None:
        self.source, self.column, self.rule = source, column, rule
        super().__init__(f"{source}: {column}: {rule}" if column else f"{source}: {rule}")


def required_columns() -> tuple[str, ...]:
    """The columns every log must have, in a fixed order."""
    return (
        "time",
        *(f"motor{i}_torque" for i in range(1, N_MOTORS + 1)),
        *(f"motor{i}_angle" for i in range(1, N_MOTORS + 1)),
        "load_angle",
    )


@dataclasses.dataclass(frozen=True)
class MachineLog:
    """One validated log.

    Attributes
    ----------
    source : str
        Where it came from (file path), for messages.
    time : ndarray, shape (n,)
        s, starting wherever the log starts.
    motor_torque : ndarray, shape (n, 4)
        N·m, motor side, held over [t_k, t_k+1).
    motor_angles : ndarray, shape (n, 4)
        rad, motor side.
    load_angle : ndarray, shape (n,)
        rad.
    motor_velocities, load_velocity : ndarray or None
        rad/s when the log has them.
    """

    source: str
    time: FloatArray
    motor_torque: FloatArray
    motor_angles: FloatArray
    load_angle: FloatArray
    motor_velocities: FloatArray | None = None
    load_velocity: FloatArray | None = None

    @property
    def n_samples(self) -> int:
        return int(self.time.shape[0])

    @property
    def sample_period(self) -> float:
        """The log's time step, s (median of the steps; validated regular)."""
        return float(np.median(np.diff(self.time)))

    @property
    def duration(self) -> float:
        return float(self.time[-1] - self.time[0])

    def as_columns(self) -> dict[str, FloatArray]:
        """The log as named columns (the names of :func:`required_columns`, plus velocities)."""
        out: dict[str, FloatArray] = {"time": self.time}
        for i in range(N_MOTORS):
            out[f"motor{i + 1}_torque"] = self.motor_torque[:, i]
        for i in range(N_MOTORS):
            out[f"motor{i + 1}_angle"] = self.motor_angles[:, i]
        out["load_angle"] = self.load_angle
        if self.motor_velocities is not None:
            for i in range(N_MOTORS):
                out[f"motor{i + 1}_velocity"] = self.motor_velocities[:, i]
        if self.load_velocity is not None:
            out["load_velocity"] = self.load_velocity
        return out


def _read_table(path: Path) -> dict[str, FloatArray]:
    source = str(path)
    if not path.is_file():
        raise LogError(source, "", "no such file (expected a .parquet or .csv log)")
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(path)
        elif suffix == ".csv":
            import pyarrow.csv as pcsv

            table = pcsv.read_csv(path)
        else:
            raise LogError(source, "", f"unknown log format {suffix!r} (expected .parquet or .csv)")
    except LogError:
        raise
    except Exception as err:  # pyarrow raises its own error types; the message is enough
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise LogError(source, "", f"cannot read the table ({first})") from None
    out: dict[str, FloatArray] = {}
    for name in table.column_names:
        column = table.column(name)
        try:
            out[name] = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
        except (TypeError, ValueError, Exception):  # strings, nested types: not a signal
            if name in required_columns():
                raise LogError(source, name, "must be numeric") from None
    return out


def read_log(
    path: str | Path,
    *,
    torque_limit: float,
    physics_timestep: float | None = None,
    min_samples: int = MIN_SAMPLES,
) -> MachineLog:
    """Read and check one log (module notes for the columns).

    Parameters
    ----------
    path : str or Path
        ``.parquet`` or ``.csv``.
    torque_limit : float
        The scenario's |motor torque| limit, N·m: a log torque above it cannot be replayed.
    physics_timestep : float, optional
        The twin's step, s: the log's time step must be a whole multiple of it.
    min_samples : int
        Fewest rows accepted.

    Raises
    ------
    LogError
        Missing column, non-finite value, too few samples, non-monotonic or irregular time, a
        time step that is no whole multiple of ``physics_timestep``, a torque above the limit.
    """
    path = Path(path)
    source = str(path)
    table = _read_table(path)
    for name in required_columns():
        if name not in table:
            raise LogError(source, name, "missing column (a log needs time, motor{i}_torque, "
                           "motor{i}_angle for i = 1..4, and load_angle)")
    optional = [f"motor{i}_velocity" for i in range(1, N_MOTORS + 1)] + ["load_velocity"]
    for name in (*required_columns(), *(o for o in optional if o in table)):
        values = table[name]
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argmax(bad))
            raise LogError(source, name, f"must be finite, got {values[row]} at row {row}")
    time = table["time"]
    n = time.shape[0]
    if n < min_samples:
        raise LogError(source, "time", f"too few samples: {n} rows, need at least {min_samples}")
    dt = np.diff(time)
    if not (dt > 0).all():
        row = int(np.argmax(dt <= 0)) + 1
        raise LogError(source, "time", f"must increase strictly, got {time[row]} after "
                       f"{time[row - 1]} at row {row}")
    step = float(np.median(dt))
    jitter = np.abs(dt - step)
    if (jitter > TIME_JITTER * step).any():
        row = int(np.argmax(jitter > TIME_JITTER * step)) + 1
        raise LogError(source, "time", f"must have one regular step ({step:.6g} s), got a step of "
                       f"{dt[row - 1]:.6g} s at row {row}")
    if physics_timestep is not None:
        ratio = step / physics_timestep
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise LogError(source, "time", f"step {step:.6g} s must be a whole multiple of the "
                           f"scenario's plant.geometry.physics_timestep {physics_timestep:g} s")
    for i in range(1, N_MOTORS + 1):
        name = f"motor{i}_torque"
        over = np.abs(table[name]) > torque_limit * (1.0 + 1e-9)
        if over.any():
            row = int(np.argmax(over))
            raise LogError(source, name, f"must stay within the scenario's plant.torque_limit "
                           f"{torque_limit:g} N·m, got {table[name][row]:.6g} at row {row}")

    def stack(fmt: str) -> FloatArray:
        return np.column_stack([table[fmt.format(i)] for i in range(1, N_MOTORS + 1)])

    has_velocity = all(o in table for o in optional)
    return MachineLog(
        source=source,
        time=time.copy(),
        motor_torque=stack("motor{}_torque"),
        motor_angles=stack("motor{}_angle"),
        load_angle=table["load_angle"].copy(),
        motor_velocities=stack("motor{}_velocity") if has_velocity else None,
        load_velocity=table["load_velocity"].copy() if has_velocity else None,
    )


def write_log(path: str | Path, log: MachineLog) -> Path:
    """Write ``log`` as Parquet or CSV (by the suffix), atomically; returns the path."""
    import pyarrow as pa

    from mms_twin.io.results import atomic_path

    path = Path(path)
    table = pa.table(log.as_columns())
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".csv":
            import pyarrow.csv as pcsv

            pcsv.write_csv(table, tmp)
        else:
            import pyarrow.parquet as pq

            pq.write_table(table, tmp)
    return path


def encoder_floor(counts_per_rev: int, noise_std: float) -> float:
    """RMS of an encoder reading about its mean, rad: sqrt(q²/12 + σ²), q = 2π/counts."""
    q = 2.0 * math.pi / counts_per_rev
    return math.sqrt(q * q / 12.0 + noise_std * noise_std)
