"""The fixed-rate closed loop: read encoders → controller → torques → physics sub-steps.

:func:`run_loop` owns the call order (cf. dm_control's ``Environment.step``). At tick k
(t_k = k·T): the plant's ground truth and the sensors are read at t_k, the controller computes
the torques held on [t_k, t_k+1), faults act on what is sensed and actuated, and the plant
advances one control period. The trace row of tick k is the state at t_k with the torques applied
after it. The loop never looks inside the plant or the controller beyond their protocols, so it
is tested against mocks. One exception, for speed only: where the plant is the twin on its
compiled period and the controller a DSC on its compiled tick, and no fault acts, blocks of
ticks after the first run as one compiled call (:mod:`mms_twin.run.fused`) that gives the same
trace, plant and controller state bit for bit; ``compiled=False`` keeps the protocol path.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from mms_twin.control.base import Controller
from mms_twin.interface import Reference, SignalValues
from mms_twin.io.trace import TraceBuffer, standard_columns, trace_layout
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
    compiled: bool = True,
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
    compiled
        Run blocks of ticks as one compiled call where the pair allows it (run/fused.py; the
        same trace bit for bit); False keeps every tick on the protocol path.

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
    at = trace_layout(columns)
    signal_names = tuple(controller.signal_names)
    # On the protocol path a tick is Python around two mj_steps, so everything that can be is
    # done once here: the signals as lists of floats, the row positions as locals
    # (docs/plant.md, "The closed loop against bare physics").
    times = signals.time.tolist()
    ref_angle = signals.reference_angle.tolist()
    ref_velocity = signals.reference_velocity.tolist()
    ref_acceleration = signals.reference_acceleration.tolist()
    envelope = signals.envelope.tolist()
    (i_time, i_load_angle, i_load_velocity, i_reference, i_reference_velocity, i_error, i_envelope,
     i_penetration, i_meas_load_angle, i_meas_load_velocity) = (
        at.time, at.load_angle, at.load_velocity, at.reference, at.reference_velocity, at.error,
        at.envelope, at.penetration, at.meas_load_angle, at.meas_load_velocity)  # fmt: skip
    (s_motor_angle, s_motor_velocity, s_motor_torque, s_motor_bias, s_z, s_mesh_torque,
     s_meas_motor_angle, s_meas_motor_velocity, s_signals) = (
        at.motor_angle, at.motor_velocity, at.motor_torque, at.motor_bias, at.z, at.mesh_torque,
        at.meas_motor_angle, at.meas_motor_velocity, at.signals)  # fmt: skip
    plant_step, plant_state, controller_step = plant.step, plant.state, controller.step
    next_row = trace.next_row
    has_faults = bool(faults)  # a schedule is fixed for the run

    controller.reset()
    measurement = plant.reset(rng)
    state = plant_state()
    # Where the plant and the controller are both compiled and no fault acts, blocks of ticks
    # run as one compiled call with the same bits (run/fused.py); tick 0 always runs here, so
    # the protocol path (and a wrapped step, the start-up probe's) sees the first tick.
    fused = None
    if compiled and not has_faults and getattr(plant, "period_block", None) is not None:
        from mms_twin.run.fused import BLOCK_TICKS, FusedTicks, fused_ticks  # the twin's kernels

        made = fused_ticks(plant, controller, trace, at, signals, faults=has_faults)
        fused = made if isinstance(made, FusedTicks) else None
    termination, message, last_chunk = Termination.COMPLETED, "", 0
    interrupt: KeyboardInterrupt | None = None
    k = 0
    try:
        while k < n_ticks:
            if fused is not None and k:
                stop = min(n_ticks, k + BLOCK_TICKS, last_chunk + chunk_ticks if on_chunk else n_ticks)
                try:
                    measurement = fused.run(k, stop, measurement)
                finally:
                    k = len(trace)
                if not fused.active:  # the plant left its compiled period: on in Python
                    fused, state = None, plant_state()
                if on_chunk is not None and k - last_chunk >= chunk_ticks:
                    on_chunk(trace, last_chunk, k)
                    last_chunk = k
                continue
            t = times[k]
            reference = Reference(ref_angle[k], ref_velocity[k], ref_acceleration[k])
            sensed = faults.sense(measurement) if has_faults else measurement
            out = controller_step(sensed, reference)
            torque = faults.actuate(t, out.motor_torque) if has_faults else out.motor_torque
            extra = faults.load_torque(t) if has_faults else 0.0
            measurement = plant_step(torque, extra_load_torque=extra)
            after = plant_state()

            row = next_row()  # claimed only once the tick has completed
            load_angle = state.load_angle
            row[i_time] = t
            row[i_load_angle] = load_angle
            row[i_load_velocity] = state.load_velocity
            row[i_reference] = reference.angle
            row[i_reference_velocity] = reference.velocity
            row[i_error] = load_angle - reference.angle
            row[i_envelope] = envelope[k]
            row[i_penetration] = state.penetration
            row[s_motor_angle] = state.motor_angles
            row[s_motor_velocity] = state.motor_velocities
            row[s_motor_torque] = after.motor_torque
            row[s_motor_bias] = out.bias_torque
            row[s_z] = state.backlash
            row[s_mesh_torque] = state.mesh_torque
            row[i_meas_load_angle] = sensed.load_angle  # what the controller saw
            row[i_meas_load_velocity] = sensed.load_velocity
            row[s_meas_motor_angle] = sensed.motor_angles
            row[s_meas_motor_velocity] = sensed.motor_velocities
            sig = out.signals
            if type(sig) is SignalValues and sig.names is signal_names:
                row[s_signals] = sig.row  # in the trace's order already: one tuple
            else:
                row[s_signals] = [sig[name] for name in signal_names]
            state = after
            k += 1

            if on_chunk is not None and k - last_chunk >= chunk_ticks:
                on_chunk(trace, last_chunk, k)
                last_chunk = k
    except PlantDivergedError as err:
        termination = Termination.DIVERGED
        message = f"simulation diverged at t = {err.time:.4f} s in {err.where}: {err}"
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM as mms_twin.exit_codes.Terminated
        termination, interrupt = Termination.INTERRUPTED, exc
        by = getattr(exc, "signal_name", "SIGINT")
        message = f"interrupted at t = {signals.time[min(k, n_ticks - 1)]:.4f} s ({by})" if n_ticks else f"interrupted ({by})"
    if on_chunk is not None and len(trace) > last_chunk:
        on_chunk(trace, last_chunk, len(trace))
    return LoopResult(termination, message, len(trace), trace, interrupt)
