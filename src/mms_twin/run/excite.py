"""Excitation to record for calibration, and recording a torque profile on a plant.

:func:`excitation_profile` is what ``mms-twin excite`` writes: four motor torques (N·m, motor
side, one row per control period) that a rig owner plays open loop and logs. Its parts each make
some parameters visible in the encoder angles (docs/calibration.md, "The excitation"):

1. **holds** at rest and between parts: the initial states the replay windows start from;
2. **breakaway ramps**: a slow common torque triangle up to 2.5·τ_b, where τ_b is the breakaway
   torque per motor of BASE (load static friction / n plus one motor's, over 4... see
   :func:`breakaway_torque`): when the load starts and stops moving shows static and Coulomb
   friction and the Stribeck velocity;
3. **chirp**: a common torque sine 0.5 → 8 Hz: the total inertia and the viscous friction;
4. **reversals**: a common square wave ±4·τ_b with 10 ms edges: every pinion crosses its gap,
   the crossing times carry the backlash and the motor inertia;
5. **slow gap crossings**: the four pinions preloaded against each other (motors 1, 3 forward,
   2, 4 backward, net zero), then one motor at a time ramps its torque slowly through zero while
   the opposite motor takes up the difference, so the load holds still and that pinion alone
   crosses the gap, in free flight on its own inertia and friction: the backlash, J_motor and
   the motor-side friction, separately from the load side.

Every torque stays within 0.8 × ``plant.torque_limit``.

:func:`record_log` plays a profile on the scenario's plant (twin or lumped) and returns what the
encoders read, as a :class:`~mms_twin.io.logs.MachineLog`: the synthetic logs of the tests.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mms_twin.control.base import N_MOTORS
from mms_twin.io.logs import MachineLog
from mms_twin.run.scenario import Scenario

__all__ = [
    "breakaway_torque",
    "excitation_profile",
    "record_log",
    "sine_profile",
    "write_profile",
]

FloatArray = npt.NDArray[np.float64]

LIMIT_FRACTION = 0.8
"""Profiles use at most this fraction of ``plant.torque_limit``."""


def breakaway_torque(scenario: Scenario) -> float:
    """τ_b, N·m per motor: the common motor torque at which BASE's train breaks away,
    (Ts_load / n + N·Ts_motor) / N for N = 4 motors; at least 1 % of the torque limit (a BASE
    without friction still gets a usable profile)."""
    p = scenario.plant
    n = p.geometry.gear_ratio
    ts_load = p.friction_load.static if p.friction_load.model != "none" else 0.0
    ts_motor = p.friction_motor.static if p.friction_motor.model != "none" else 0.0
    tau = (ts_load / n + N_MOTORS * ts_motor) / N_MOTORS
    return max(tau, 0.01 * p.torque_limit)


def _ramp(t: FloatArray, t0: float, t1: float) -> FloatArray:
    """0 before t0, 1 after t1, linear between."""
    return np.clip((t - t0) / (t1 - t0), 0.0, 1.0)


def excitation_profile(scenario: Scenario, *, duration: float = 20.0) -> tuple[FloatArray, FloatArray]:
    """The calibration excitation (module notes) on the scenario's control grid.

    Returns
    -------
    time : ndarray, shape (n,)
        s, from 0 in steps of ``scenario.control_period``.
    motor_torque : ndarray, shape (n, 4)
        N·m, motor side.
    """
    if not duration >= 2.0:
        raise ValueError(f"excite: duration must be >= 2 s, got {duration}")
    dt = scenario.control_period
    t = np.arange(int(round(duration / dt))) * dt
    cap = LIMIT_FRACTION * scenario.plant.torque_limit
    tb = breakaway_torque(scenario)
    tau = np.zeros((t.size, N_MOTORS))
    # Part boundaries as fractions of the duration.
    edges = np.array([0.0, 0.03, 0.18, 0.43, 0.63, 1.0]) * duration
    hold = 0.15  # s of rest at the start of each part
    # 2. breakaway ramps: a triangle up and down, positive then negative.
    a, b = edges[1] + hold, edges[2]
    s = np.clip((t - a) / (b - a), 0.0, 1.0)
    tri = np.where(s < 0.5, 1.0 - np.abs(4.0 * s - 1.0), -(1.0 - np.abs(4.0 * s - 3.0)))
    common = min(2.5 * tb, cap) * tri * ((t >= a) & (t < b))
    # 3. chirp 0.5 -> 8 Hz (phase integral of a linear sweep).
    a, b = edges[2] + hold, edges[3]
    f0, f1 = 0.5, 8.0
    u = np.clip(t - a, 0.0, b - a)
    phase = 2.0 * math.pi * (f0 * u + 0.5 * (f1 - f0) / (b - a) * u * u)
    chirp_amp = min(6.0 * tb, 0.5 * cap)
    common = common + chirp_amp * np.sin(phase) * ((t >= a) & (t < b))
    # 4. reversals: a square wave with 10 ms linear edges, period 0.5 s.
    a, b = edges[3] + hold, edges[4]
    period, edge = 0.5, 0.01
    w = np.mod(t - a, period)
    sq = np.where(w < 0.5 * period, np.clip(w / edge, 0.0, 1.0) * 2 - 1,
                  1 - 2 * np.clip((w - 0.5 * period) / edge, 0.0, 1.0))
    common = common + min(4.0 * tb, cap) * sq * ((t >= a) & (t < b))
    tau += common[:, None]
    # 5. slow gap crossings under an opposed preload.
    a, b = edges[4] + hold, edges[5] - hold
    pre = min(2.0 * tb, cap / 3.0)
    sign = np.array([1.0, -1.0, 1.0, -1.0])
    on = (t >= a) & (t < b)
    fade = _ramp(t, a, a + 0.2) * (1.0 - _ramp(t, b - 0.2, b))
    tau += on[:, None] * pre * sign[None, :] * fade[:, None]
    slot = (b - a - 0.4) / N_MOTORS
    for k in range(N_MOTORS):
        s0 = a + 0.2 + k * slot
        # ramp motor k from its preload through zero to the opposite level and back
        down = _ramp(t, s0 + 0.1 * slot, s0 + 0.4 * slot) - _ramp(t, s0 + 0.6 * slot, s0 + 0.9 * slot)
        delta = -2.0 * pre * sign[k] * down * on
        opposite = (k + 2) % N_MOTORS  # same preload sign: it takes up the difference
        tau[:, k] += delta
        tau[:, opposite] -= delta
    return t, np.clip(tau, -cap, cap)


def sine_profile(
    scenario: Scenario, *, duration: float, amplitude: float, frequency: float = 0.5
) -> tuple[FloatArray, FloatArray]:
    """A plain common sine, ``amplitude``·sin(2π·frequency·t) N·m on every motor (the
    comparison of the excitation test)."""
    dt = scenario.control_period
    t = np.arange(int(round(duration / dt))) * dt
    tau = amplitude * np.sin(2.0 * math.pi * frequency * t)
    return t, np.repeat(tau[:, None], N_MOTORS, axis=1)


def write_profile(path: str | Path, time: FloatArray, motor_torque: FloatArray) -> Path:
    """CSV with ``time`` and ``motor{i}_torque`` (a log's own column names), atomically."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    from mms_twin.io.results import atomic_path

    path = Path(path)
    cols = {"time": time, **{f"motor{i + 1}_torque": motor_torque[:, i] for i in range(N_MOTORS)}}
    with atomic_path(path) as tmp:
        pcsv.write_csv(pa.table(cols), tmp)
    return path


def record_log(
    scenario: Scenario, time: FloatArray, motor_torque: FloatArray, *, source: str = "<recorded>",
    true_velocities: bool = False,
) -> MachineLog:
    """Play ``motor_torque`` open loop on the scenario's plant and log the encoder readings.

    Row k holds the readings at t_k and the torque applied over [t_k, t_k+1) (as the trace
    does). Noise, quantisation and disturbances are the scenario's, seeded by its seed
    (:func:`mms_twin.run.build.seeds`). ``true_velocities`` adds the plant's true shaft
    velocities as ``motor{i}_velocity`` / ``load_velocity`` (as a trace has them); a rig's log
    would have encoder-derived ones or none, so the tests leave them out.
    """
    from mms_twin.run.build import make_plant, seeds

    plant = make_plant(scenario)
    plant_rng, _ = seeds(scenario)
    n = time.shape[0]
    motor_angles = np.empty((n, N_MOTORS))
    load_angle = np.empty(n)
    applied = np.empty((n, N_MOTORS))
    motor_velocities = np.empty((n, N_MOTORS))
    load_velocity = np.empty(n)
    measurement = plant.reset(plant_rng)
    state = plant.state()
    for k in range(n):
        motor_angles[k] = measurement.motor_angles
        load_angle[k] = measurement.load_angle
        motor_velocities[k] = state.motor_velocities
        load_velocity[k] = state.load_velocity
        measurement = plant.step(motor_torque[k])
        state = plant.state()
        applied[k] = state.motor_torque
    return MachineLog(
        source=source,
        time=np.asarray(time, dtype=np.float64).copy(),
        motor_torque=applied,
        motor_angles=motor_angles,
        load_angle=load_angle,
        motor_velocities=motor_velocities if true_velocities else None,
        load_velocity=load_velocity if true_velocities else None,
    )
