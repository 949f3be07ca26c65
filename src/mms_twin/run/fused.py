"""Many ticks of the closed loop in one compiled call: the twin's period and the DSC tick fused.

:func:`mms_twin.run.loop.run_loop` calls the plant and the controller through their protocols,
one tick at a time. Where both are compiled already — :class:`~mms_twin.plant.twin.TwinPlant` on
its compiled period (plant/period.py) and a :class:`~mms_twin.control.dsc.DynamicSurfaceController`
on its compiled tick (``_dsc_tick``) — and no fault acts, what is left per tick is Python: the
calls' argument boxing, the ``Measurement``/``Reference``/``ControlOutput``/``PlantState`` objects
and the trace row (docs/plant.md, "The closed loop against bare physics"). :class:`FusedTicks`
runs a block of ticks as one :func:`run_ticks` call instead, per tick k::

    out      = _dsc_tick(measurement_k, y_d(t_k), ẏ_d(t_k), controller arrays)   (controller)
    status   = run_period(config, work, out[:4], reading)                         (plant)
    state_k+1 = read_state(...)                                                   (ground truth)
    trace[k] = state_k, reference, envelope, out, measurement_k, state_k+1's torques

the same kernels called in the same order on the same arrays as the protocol path, so the trace
has the same bits (tests/test_fused.py runs both). What the kernels cannot do stays in Python
around each block: the disturbance and the encoder noise of the block's periods are drawn before
it (:meth:`~mms_twin.plant.twin.TwinPlant.draw_periods`, the same draws), and a failed period is
reported after it with the plant's own error (:meth:`~mms_twin.plant.twin.TwinPlant.end_periods`).
A block ends early when MuJoCo's arena passes the guard; the loop then goes on in Python.

The controller never sees more than a rig's controller sees: its kernel still gets only the
encoder reading and the reference.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from mms_twin._jit import njit
from mms_twin.control.dsc import DynamicSurfaceController, _dsc_tick
from mms_twin.interface import N_MOTORS, Measurement
from mms_twin.io.trace import TraceBuffer, TraceLayout
from mms_twin.plant.period import DRIVE, NOISE, OK, arena_passed, read_state, run_period

if TYPE_CHECKING:
    from mms_twin.control.base import Controller
    from mms_twin.plant.base import Plant
    from mms_twin.plant.twin import TwinPlant
    from mms_twin.run.loop import Signals

BLOCK_TICKS = 250
"""Ticks per compiled call: ~40 ms of this twin, so Ctrl-C and SIGTERM (handled by Python
between calls) still stop a run at once; the call's own cost is then < 0.1 µs a tick."""
ARENA = 5
"""Status of :func:`run_ticks`: every tick so far ran, and MuJoCo's arena passed the guard."""

# Positions in the int64 ``cols`` array of trace-row places (TraceLayout: a column, or the
# first of a motor block of four, or the first controller signal).
(C_TIME, C_LOAD_ANGLE, C_LOAD_VELOCITY, C_REFERENCE, C_REFERENCE_VELOCITY, C_ERROR, C_ENVELOPE,
 C_PENETRATION, C_MEAS_LOAD_ANGLE, C_MEAS_LOAD_VELOCITY, C_MOTOR_ANGLE, C_MOTOR_VELOCITY,
 C_MOTOR_TORQUE, C_MOTOR_BIAS, C_Z, C_MESH_TORQUE, C_MEAS_MOTOR_ANGLE, C_MEAS_MOTOR_VELOCITY,
 C_SIGNALS) = range(19)  # fmt: skip
N_COLS = 19


def trace_places(at: TraceLayout, n_signals: int) -> npt.NDArray[np.int64]:
    """The ``cols`` array of :func:`run_ticks` for a trace laid out as ``at``."""
    cols = np.empty(N_COLS + 1, dtype=np.int64)
    cols[:C_MOTOR_ANGLE] = (
        at.time, at.load_angle, at.load_velocity, at.reference, at.reference_velocity, at.error,
        at.envelope, at.penetration, at.meas_load_angle, at.meas_load_velocity)  # fmt: skip
    blocks = (at.motor_angle, at.motor_velocity, at.motor_torque, at.motor_bias, at.z,
              at.mesh_torque, at.meas_motor_angle, at.meas_motor_velocity, at.signals)
    cols[C_MOTOR_ANGLE:N_COLS] = [b.start for b in blocks]
    cols[N_COLS] = n_signals
    return cols


@njit(cache=True, nogil=True)
def run_ticks(  # type: ignore[no-untyped-def]
    config, work, geom_pinion, first_period, control_period, penetration,
    times, ref_angle, ref_velocity, envelope, drive, noise, start,
    rows, cols, meas, progress,
    g, cg, bank, lp, wl_x, wl_xn, wl_win, wl_wres, wl_c, wl_w, wl_cfg,
    wm_x, wm_xn, wm_win, wm_wres, wm_c, wm_w, wm_cfg, bias_kind, bias_s, bias_p, const_bias, out,
):
    """Ticks ``start + j`` for j < len(rows) (module docstring); returns (status, deepest).

    The plant's period ``first_period + j`` runs under the forces ``drive[j]`` and the encoder
    noise ``noise[j]`` (read only where the period's config says a channel is noisy). ``meas`` (11,) is the reading the first tick's controller
    sees — time, 4 motor angles, 4 motor velocities, load angle, load velocity — and holds
    the last reading on return; ``penetration`` the last period's, m. ``rows`` gets tick j's
    trace row at ``cols`` (:func:`trace_places`); ``progress[0]`` counts the ticks completed
    (rows written) as they complete. Status :data:`~mms_twin.plant.period.OK` after all,
    :data:`ARENA` after tick ``progress[0] - 1``, or the failing period's
    :func:`~mms_twin.plant.period.run_period` status (its row not written).
    """
    state = np.empty((5, N_MOTORS))
    after = np.empty((5, N_MOTORS))
    reading = np.empty((2, N_MOTORS))
    load_angle, load_velocity = read_state(config, work, geom_pinion, state)
    n_sig = cols[N_COLS]
    deepest = penetration
    for j in range(rows.shape[0]):
        k = start + j
        reference_angle = ref_angle[k]
        reference_velocity = ref_velocity[k]
        _dsc_tick(meas[1:5], meas[5:9], meas[9], meas[10], meas[0], reference_angle,
                  reference_velocity, g, cg, bank, lp, wl_x, wl_xn, wl_win, wl_wres, wl_c, wl_w,
                  wl_cfg, wm_x, wm_xn, wm_win, wm_wres, wm_c, wm_w, wm_cfg, bias_kind, bias_s,
                  bias_p, const_bias, out)  # fmt: skip
        for c in range(N_MOTORS + 1):
            work[DRIVE + c] = drive[j, c]
            work[NOISE + c] = noise[j, c]
        status, depth, load_reading, load_rate = run_period(config, work, out[:N_MOTORS], reading)
        if status != OK:
            return status, depth
        next_angle, next_velocity = read_state(config, work, geom_pinion, after)
        row = rows[j]
        row[cols[C_TIME]] = times[k]
        row[cols[C_LOAD_ANGLE]] = load_angle
        row[cols[C_LOAD_VELOCITY]] = load_velocity
        row[cols[C_REFERENCE]] = reference_angle
        row[cols[C_REFERENCE_VELOCITY]] = reference_velocity
        row[cols[C_ERROR]] = load_angle - reference_angle
        row[cols[C_ENVELOPE]] = envelope[k]
        row[cols[C_PENETRATION]] = deepest
        row[cols[C_MEAS_LOAD_ANGLE]] = meas[9]
        row[cols[C_MEAS_LOAD_VELOCITY]] = meas[10]
        for i in range(N_MOTORS):
            row[cols[C_MOTOR_ANGLE] + i] = state[0, i]
            row[cols[C_MOTOR_VELOCITY] + i] = state[1, i]
            row[cols[C_MOTOR_TORQUE] + i] = after[3, i]
            row[cols[C_MOTOR_BIAS] + i] = out[N_MOTORS + i]
            row[cols[C_Z] + i] = state[2, i]
            row[cols[C_MESH_TORQUE] + i] = state[4, i]
            row[cols[C_MEAS_MOTOR_ANGLE] + i] = meas[1 + i]
            row[cols[C_MEAS_MOTOR_VELOCITY] + i] = meas[5 + i]
        for s in range(n_sig):
            row[cols[C_SIGNALS] + s] = out[2 * N_MOTORS + s]
        state, after = after, state
        load_angle, load_velocity, deepest = next_angle, next_velocity, depth
        meas[0] = (first_period + j + 1) * control_period
        for i in range(N_MOTORS):
            meas[1 + i] = reading[0, i]
            meas[5 + i] = reading[1, i]
        meas[9] = load_reading
        meas[10] = load_rate
        progress[0] = j + 1
        if arena_passed(config):
            return ARENA, deepest
    return OK, deepest


class FusedTicks:
    """Blocks of the closed loop as :func:`run_ticks` calls for one plant–controller pair.

    Use :func:`fused_ticks` to get one (or the reason there is none); :meth:`run` then advances
    the plant, the controller and the trace by a block of ticks exactly as the protocol path
    would.
    """

    def __init__(self, plant: TwinPlant, controller: DynamicSurfaceController, trace: TraceBuffer,
                 at: TraceLayout, signals: Signals) -> None:
        self.plant = plant
        self.controller = controller
        self.trace = trace
        self._cols = trace_places(at, len(controller.signal_names))
        self._signals = signals
        self._out = np.empty(2 * N_MOTORS + len(controller.signal_names))
        self._meas = np.empty(2 * N_MOTORS + 3)
        self._progress = np.zeros(1, dtype=np.int64)
        self.active = True

    def run(self, start: int, stop: int, measurement: Measurement) -> Measurement:
        """Ticks [start, stop) — fewer if the plant leaves its compiled period, when
        :attr:`active` turns False — from the reading ``measurement``; returns the last reading.
        Every completed tick's row is in the trace (also when interrupted); a failed period
        raises the plant's :class:`~mms_twin.plant.base.PlantDivergedError`."""
        plant, block = self.plant, self.plant.period_block()
        if block is None:
            self.active = False
            return measurement
        n = stop - start
        drive, noise = plant.draw_periods(n)
        meas, progress = self._meas, self._progress
        meas[0] = measurement.time
        meas[1:5] = measurement.motor_angles
        meas[5:9] = measurement.motor_velocities
        meas[9], meas[10] = measurement.load_angle, measurement.load_velocity
        progress[0] = 0
        signals = self._signals
        status, deepest = OK, 0.0
        try:
            status, deepest = run_ticks(
                block.config, block.work, block.geom_pinion, block.next_period,
                plant.control_period, block.penetration, signals.time, signals.reference_angle,
                signals.reference_velocity, signals.envelope, drive, noise, start,
                self.trace.reserve(n), self._cols, meas, progress, *self.controller.compiled_tick,
                self._out,
            )  # fmt: skip
        finally:
            done = int(progress[0])
            self.trace.commit(done)
            self.controller.sync_compiled_state()
            plant.end_periods(done, OK if status == ARENA else status, float(deepest))
            self.active = plant.compiled_period
        return Measurement(time=float(meas[0]), motor_angles=meas[1:5].copy(),
                           motor_velocities=meas[5:9].copy(), load_angle=float(meas[9]),
                           load_velocity=float(meas[10]))


def fused_ticks(plant: Plant, controller: Controller, trace: TraceBuffer, at: TraceLayout,
                signals: Signals, *, faults: bool) -> FusedTicks | str:
    """A :class:`FusedTicks` for this pair, or why the loop keeps the protocol path (one line):
    faults (they act between the controller and the plant), a plant other than the twin on its
    compiled period, a controller other than a DSC on its compiled tick (or a subclass, whose
    ``step`` may differ), or a plant whose ``step`` is wrapped (unless the wrapper says it is
    ``first_tick_only``, as the start-up probe's: tick 0 always runs on the protocol path)."""
    from mms_twin.plant.twin import TwinPlant

    if faults:
        return "faults act between the controller and the plant"
    if type(plant) is not TwinPlant or plant.period_block() is None:
        return "the plant is not the twin on its compiled period"
    wrapper = vars(plant).get("step")
    if wrapper is not None and not getattr(wrapper, "first_tick_only", False):
        return "the plant's step is wrapped"  # it must see every tick; a start-up probe sees only tick 0
    if type(controller) is not DynamicSurfaceController or controller.compiled_tick is None:
        return "the controller's tick is not the compiled DSC tick"
    return FusedTicks(plant, controller, trace, at, signals)


def warm_up(plant: Plant, controller: Controller) -> bool:
    """Load :func:`run_ticks` from numba's cache (or compile it, once per install) now, for a
    pair that will take the compiled blocks, so a run pays that before its timed loop, as the
    plant and the controller pay theirs when they are built; returns whether it did. A block of
    no tick: the kernel reads the plant's state and changes nothing."""
    from mms_twin.io.trace import standard_columns, trace_layout
    from mms_twin.run.loop import Signals

    columns = standard_columns(controller.signal_names)
    trace = TraceBuffer(columns, 1)
    one = np.zeros(1)
    made = fused_ticks(plant, controller, trace, trace_layout(columns), Signals(one, one, one, one, one),
                       faults=False)  # fmt: skip
    if isinstance(made, str):
        return False
    at_rest = Measurement(time=0.0, motor_angles=np.zeros(N_MOTORS), motor_velocities=np.zeros(N_MOTORS),
                          load_angle=0.0, load_velocity=0.0)  # fmt: skip
    made.run(0, 0, at_rest)  # the blocks' own call, with no tick
    return True
