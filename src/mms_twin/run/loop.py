"""The fixed-rate closed loop: read encoders → controller → torques → physics sub-steps.

:func:`run_loop` owns the call order (cf. dm_control's ``Environment.step``). At tick k
(t_k = k·T): the plant's ground truth and the sensors are read at t_k, the controller computes
the torques held on [t_k, t_k+1), faults act on what is sensed and actuated, and the plant
advances one control period. The trace row of tick k is the state at t_k with the torques applied
after it. The loop never looks inside the plant or the controller beyond their protocols, so it
is tested against mocks.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from mms_twin.control.base import Controller, Reference
from mms_twin.io.trace import TraceBuffer, standard_columns
from mms_twin.plant.base import Plant, PlantDivergedError
from mms_twin.run.faults import FaultSchedule

FloatArray = npt.NDArray[np.float64]


class Termination(enum.Enum):
    """How a run ended."""

    COMPLETED = "completed"
    DIVERGED = "diverged"
    INTERRUPTED = "interrupted"


@dataclasses.dataclass(frozen=True)
class LoopResult:
    """What :func:`run_loop` returns.

    Attributes
    ----------
    termination : Termination
    message : str
        Empty when completed; otherwise when and where the run stopped.
    ticks : int
        Control ticks completed (rows in the trace).
    trace : TraceBuffer
        One row per completed tick, columns of :func:`mms_twin.io.trace.standard_columns`.
    interrupt : KeyboardInterrupt or None
        What stopped an interrupted run (a :class:`mms_twin.exit_codes.Terminated` for
        SIGTERM), so the caller can pick the exit code; ``None`` otherwise.
    """

    termination: Termination
    message: str
    ticks: int
    trace: TraceBuffer
    interrupt: KeyboardInterrupt | None = None


@dataclasses.dataclass(frozen=True)
class Signals:
    """The run's exogenous signals sampled on the control grid, shape (n_ticks,) each.

    ``reference_*`` in rad, rad/s, rad/s²; ``envelope`` ρ_env(t_k) in rad."""

    time: FloatArray
    reference_angle: FloatArray
    reference_velocity: FloatArray
    reference_acceleration: FloatArray
    envelope: FloatArray


def run_loop(
    plant: Plant,
    controller: Controller,
    signals: Signals,
    *,
    rng: np.random.Generator,
    faults: FaultSchedule | None = None,
    on_chunk: Callable[[TraceBuffer, int, int], None] | None = None,
    chunk_ticks: int = 1000,
) -> LoopResult:
    """Run the closed loop for ``len(signals.time)`` ticks.

    Parameters
    ----------
    plant, controller
        Protocol objects; both are reset here (the plant from ``rng``).
    signals
        Reference and envelope on the control grid.
    rng
        Generator for the plant's randomness (sensor noise, disturbance phases).
    faults
        Optional fault schedule.
    on_chunk
        Called as ``on_chunk(trace, start, stop)`` after every ``chunk_ticks`` ticks and at the
        end, with the rows [start, stop) new since the last call (progress, live streaming).

    Returns
    -------
    LoopResult
        Divergence (:class:`PlantDivergedError`) and Ctrl-C end the loop early; the rows
        recorded until then are kept.
    """
    faults = faults or FaultSchedule(())
    n_ticks = len(signals.time)
    columns = standard_columns(controller.signal_names)
    trace = TraceBuffer(columns, n_ticks)
    col = {name: i for i, name in enumerate(columns)}
    scalar = [col[n] for n in ("time", "load_angle", "load_velocity", "reference",
                                "reference_velocity", "error", "envelope", "penetration")]
    i_time, i_load, i_load_vel, i_ref, i_ref_vel, i_err, i_env, i_pen = scalar

    def group(fmt: str) -> npt.NDArray[np.intp]:
        return np.array([col[fmt.format(i)] for i in range(1, 5)])

    i_motor_angle, i_motor_velocity = group("motor{}_angle"), group("motor{}_velocity")
    i_motor_torque, i_motor_bias = group("motor{}_torque"), group("motor{}_bias")
    i_backlash, i_mesh = group("z{}"), group("mesh{}_torque")
    signal_names = controller.signal_names
    i_signals = np.array([col[f"ctrl.{name}"] for name in signal_names], dtype=np.intp)
    row = np.zeros(len(columns))

    controller.reset()
    measurement = plant.reset(rng)
    state = plant.state()
    termination, message, last_chunk = Termination.COMPLETED, "", 0
    interrupt: KeyboardInterrupt | None = None
    k = 0
    try:
        for k in range(n_ticks):
            t = signals.time[k]
            reference = Reference(
                float(signals.reference_angle[k]),
                float(signals.reference_velocity[k]),
                float(signals.reference_acceleration[k]),
            )
            sensed = faults.sense(measurement) if faults else measurement
            out = controller.step(sensed, reference)
            torque = faults.actuate(t, out.motor_torque) if faults else out.motor_torque
            extra = faults.load_torque(t) if faults else 0.0
            measurement = plant.step(torque, extra_load_torque=extra)
            after = plant.state()
            applied = after.motor_torque

            row[i_time] = t
            row[i_load] = state.load_angle
            row[i_load_vel] = state.load_velocity
            row[i_ref] = reference.angle
            row[i_ref_vel] = reference.velocity
            row[i_err] = state.load_angle - reference.angle
            row[i_env] = signals.envelope[k]
            row[i_pen] = state.penetration
            row[i_motor_angle] = state.motor_angles
            row[i_motor_velocity] = state.motor_velocities
            row[i_motor_torque] = applied
            row[i_motor_bias] = out.bias_torque
            row[i_backlash] = state.backlash
            row[i_mesh] = state.mesh_torque
            sig = out.signals
            row[i_signals] = [sig[name] for name in signal_names]
            trace.append(row)
            state = after

            if on_chunk is not None and k + 1 - last_chunk >= chunk_ticks:
                on_chunk(trace, last_chunk, k + 1)
                last_chunk = k + 1
    except PlantDivergedError as err:
        termination = Termination.DIVERGED
        message = f"simulation diverged at t = {err.time:.4f} s in {err.where}: {err}"
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM as mms_twin.exit_codes.Terminated
        termination, interrupt = Termination.INTERRUPTED, exc
        by = getattr(exc, "signal_name", "SIGINT")
        message = f"interrupted at t = {signals.time[k]:.4f} s ({by})" if n_ticks else f"interrupted ({by})"
    if on_chunk is not None and len(trace) > last_chunk:
        on_chunk(trace, last_chunk, len(trace))
    return LoopResult(termination, message, len(trace), trace, interrupt)
