"""A tiny reduced four-motor plant for the controller tests (never imported by the package).

docs/method.md §1 lumped model, load-referred, semi-implicit Euler in numba, with a hard dead zone,
tanh-regularised Coulomb + Stribeck + viscous friction on every axis and quantised encoders
(velocity = count difference over one control period), so controller tests do not depend on
``mms_twin.plant``. A soft mesh (k = 2e3..1e4 N·m/rad) keeps it cheap; the twin's ~1e6 also works
with a smaller physics step.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numba import njit

from mms_twin.control.base import DesignModel, Measurement, Reference


@dataclasses.dataclass(frozen=True)
class ReducedPlantSpec:
    gear_ratio: float = 5.0
    motor_inertia: float = 0.05  # load-referred, kg·m^2
    load_inertia: float = 1.0
    mesh_stiffness: float = 5.0e3  # N·m/rad load-referred
    mesh_damping: float = 5.0
    backlash_half_width: float = 1.0e-3
    torque_limit: float = 5.0  # motor side
    load_coulomb: float = 0.3  # N·m
    load_static: float = 0.4
    load_viscous: float = 0.2
    motor_coulomb: float = 0.05  # N·m, load-referred
    motor_static: float = 0.07
    motor_viscous: float = 0.01
    stribeck_velocity: float = 0.05
    smoothing_velocity: float = 2.0e-3
    motor_counts: int = 2**17  # per motor revolution
    load_counts: int = 2**20
    physics_timestep: float = 1.0e-4
    control_period: float = 1.0e-3

    def design(self) -> DesignModel:
        return DesignModel(
            gear_ratio=self.gear_ratio,
            motor_inertia=self.motor_inertia,
            load_inertia=self.load_inertia,
            mesh_stiffness=self.mesh_stiffness,
            mesh_damping=self.mesh_damping,
            backlash_half_width=self.backlash_half_width,
            torque_limit=self.torque_limit,
        )


@njit(cache=True)
def _friction(v, tc, ts, b, vs, veps):
    return (tc + (ts - tc) * math.exp(-(v / vs) ** 2)) * math.tanh(v / veps) + b * v


@njit(cache=True)
def _advance(state, u, n_sub, dt, jm, ji, k, c, alpha, fp, load_torque):
    # state: [th_m, w_m, th_1..4, w_1..4]; u: load-referred motor torques (4,)
    mesh_peak = 0.0
    for _ in range(n_sub):
        total = 0.0
        for i in range(4):
            z = state[2 + i] - state[0]
            dz = state[6 + i] - state[1]
            if z > alpha:
                t = k * (z - alpha) + c * dz
            elif z < -alpha:
                t = k * (z + alpha) + c * dz
            else:
                t = 0.0
            fi = _friction(state[6 + i], fp[3], fp[4], fp[5], fp[6], fp[7])
            state[6 + i] += dt * (u[i] - t - fi) / ji
            total += t
        fm = _friction(state[1], fp[0], fp[1], fp[2], fp[6], fp[7])
        state[1] += dt * (total - fm + load_torque) / jm
        state[0] += dt * state[1]
        for i in range(4):
            state[2 + i] += dt * state[6 + i]
        if abs(total) > mesh_peak:
            mesh_peak = abs(total)
    return mesh_peak


class ReducedPlant:
    """Steps one control period under four motor-side torques, returns a Measurement."""

    def __init__(self, spec: ReducedPlantSpec = ReducedPlantSpec()) -> None:
        self.spec = spec
        s = spec
        self._fp = np.array(
            [s.load_coulomb, s.load_static, s.load_viscous, s.motor_coulomb, s.motor_static,
             s.motor_viscous, s.stribeck_velocity, s.smoothing_velocity]
        )
        self._n_sub = int(round(s.control_period / s.physics_timestep))
        self._qm = 2 * math.pi / s.motor_counts  # motor side
        self._ql = 2 * math.pi / s.load_counts
        self.reset()

    def reset(self) -> Measurement:
        self.state = np.zeros(10)
        self.time = 0.0
        self.applied = np.zeros(4)
        self._prev_counts = self._counts()
        return self._measure(self._prev_counts)

    def _counts(self):
        n = self.spec.gear_ratio
        motor = np.round(self.state[2:6] * n / self._qm)
        load = round(self.state[0] / self._ql)
        return motor, load

    def _measure(self, counts, prev=None):
        motor, load = counts
        if prev is None:
            mv, lv = np.zeros(4), 0.0
        else:
            mv = (motor - prev[0]) * self._qm / self.spec.control_period
            lv = (load - prev[1]) * self._ql / self.spec.control_period
        return Measurement(
            time=self.time,
            motor_angles=motor * self._qm,
            motor_velocities=mv,
            load_angle=load * self._ql,
            load_velocity=float(lv),
        )

    def step(self, motor_torque, *, extra_load_torque: float = 0.0) -> Measurement:
        s = self.spec
        tau = np.clip(np.asarray(motor_torque, dtype=float), -s.torque_limit, s.torque_limit)
        self.applied = tau
        _advance(self.state, tau * s.gear_ratio, self._n_sub, s.physics_timestep,
                 s.load_inertia, s.motor_inertia, s.mesh_stiffness, s.mesh_damping,
                 s.backlash_half_width, self._fp, extra_load_torque)
        if not np.all(np.isfinite(self.state)):
            raise FloatingPointError(f"reduced plant diverged at t={self.time}")
        self.time += s.control_period
        counts = self._counts()
        m = self._measure(counts, self._prev_counts)
        self._prev_counts = counts
        return m


def sine_reference(t: float, amplitude: float = 0.5, omega: float = math.pi / 2) -> Reference:
    return Reference(
        angle=amplitude * math.sin(omega * t),
        velocity=amplitude * omega * math.cos(omega * t),
        acceleration=-amplitude * omega * omega * math.sin(omega * t),
    )


@dataclasses.dataclass
class Run:
    time: np.ndarray
    error: np.ndarray  # true load angle - y_d, rad
    motor_torque: np.ndarray  # (n, 4) motor side, commanded
    bias_torque: np.ndarray
    backlash: np.ndarray  # (n, 4) true z_i, rad
    signals: dict

    def window(self, start: float) -> np.ndarray:
        return self.time >= start


def run_closed_loop(controller, plant: ReducedPlant, duration: float, *,
                    reference=sine_reference) -> Run:
    controller.reset()
    meas = plant.reset()
    n = int(round(duration / plant.spec.control_period))
    t = np.zeros(n)
    err = np.zeros(n)
    tq = np.zeros((n, 4))
    bq = np.zeros((n, 4))
    zz = np.zeros((n, 4))
    sig = {name: np.zeros(n) for name in controller.signal_names}
    for k in range(n):
        ref = reference(meas.time)
        out = controller.step(meas, ref)
        tq[k] = out.motor_torque
        bq[k] = out.bias_torque
        for name, value in out.signals.items():
            sig[name][k] = value
        meas = plant.step(out.motor_torque)
        t[k] = plant.time
        err[k] = plant.state[0] - reference(plant.time).angle
        zz[k] = plant.state[2:6] - plant.state[0]
    return Run(t, err, tq, bq, zz, sig)
