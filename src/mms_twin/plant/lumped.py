"""The lumped plant of docs/method.md §1: four motor inertias, one load inertia, dead-zone meshes.

Equations (load-referred, docs/method.md §1 / paper eqs. 1–2; disturbances *added*, see
:mod:`mms_twin.plant.disturbance`)::

    J_i·θ̈_i = u_i + n·T_dmi - n·T_fmi(n·θ̇_i) - b_i·θ̇_i - T_i          i = 1..4
    J_m·θ̈_m = Σ_i T_i + T_dl + T_extra - T_fl(θ̇_m) - b_m·θ̇_m
    T_i     = k·D_α(z_i) + c·ż_i·[|z_i| >= α],   z_i = θ_i - θ_m
    D_α(z)  = z - α (z >= α),  0 (|z| < α),  z + α (z <= -α)

with u_i = n·τ_i (τ_i the clipped motor-side command), θ_i = φ_i/n (φ_i motor-shaft angle), T_fm
the motor friction evaluated on the motor side (motor-side N·m at motor-side rad/s) and T_dm the
motor disturbance (motor side); both are referred to the load with n. b_i, b_m are the bearing
dampings of :class:`~mms_twin.plant.base.LumpedParams`.

Integration (ours)
------------------
Semi-implicit (symplectic) Euler in a numba-compiled loop: all velocities from the forces at the
current state, then all angles from the new velocities. It is stable for ω·dt < 2 and keeps the
energy of the undamped oscillation bounded. The internal step is ``physics_timestep / m`` with the
smallest whole m such that (see :func:`internal_timestep_limit`)

* ω_mesh·dt <= 0.1, with ω_mesh² = k·(1/J_i + 4/J_m), the in-phase mesh mode (the largest
  eigenvalue of M⁻¹K; the anti-phase modes are at k/J_i);
* λ_damp·dt <= 0.5, with λ_damp = c·(1/J_i + 4/J_m) + max(b_i/J_i, b_m/J_m);
* dt <= half of :func:`~mms_twin.plant.friction.explicit_timestep_limit` for each friction.

At k = 1e6 N·m/rad, J_i = 0.05, J_m = 1 kg·m² that is ~20 µs (mesh mode ~780 Hz). Friction
(Stribeck and LuGre alike) is evaluated inside the loop at every internal step with the same
kernel the twin uses. The meshes are bilateral as in the paper (a damped mesh may briefly pull
while it opens); ``unilateral_contact=True`` zeroes any mesh torque whose sign opposes z_i, as
real tooth contact does.

Divergence guard: after each control period, a non-finite state or a speed above
``MAX_SPEED`` (rad/s, load-referred) raises :class:`~mms_twin.plant.base.PlantDivergedError`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from mms_twin._jit import njit

from mms_twin.interface import N_MOTORS, Measurement
from mms_twin.plant.base import LumpedParams, PlantDivergedError, PlantState
from mms_twin.plant.disturbance import Disturbance, DisturbanceSpec
from mms_twin.plant.friction import (
    FrictionSpec,
    explicit_timestep_limit,
    friction_kernel,
    pack,
)
from mms_twin.plant.sensors import Encoders, SensorSpec

MAX_SPEED = 1.0e5  # rad/s load-referred: far beyond any drive; only a blow-up gets there
MESH_OMEGA_DT = 0.1
DAMPING_RATE_DT = 0.5
MIN_INTERNAL_TIMESTEP = 1.0e-8

# Layout of the packed scalar parameters of the compiled loop.
_P_DT, _P_INV_J, _P_INV_JM, _P_K, _P_C, _P_ALPHA, _P_BI, _P_BM, _P_N, _P_UNI = range(10)


def internal_timestep_limit(
    params: LumpedParams, *, friction_motor: FrictionSpec, friction_load: FrictionSpec
) -> float:
    """Largest internal step, s, that resolves the mesh mode and keeps damping and friction
    stable (criteria in the module notes)."""
    mode = 1.0 / params.motor_inertia + N_MOTORS / params.load_inertia
    omega = math.sqrt(params.mesh_stiffness * mode)
    limits = [MESH_OMEGA_DT / omega]
    rate = params.mesh_damping * mode + max(
        params.motor_damping / params.motor_inertia, params.load_damping / params.load_inertia
    )
    if rate > 0:
        limits.append(DAMPING_RATE_DT / rate)
    rotor_inertia = params.motor_inertia / params.gear_ratio**2  # motor side, where T_fm acts
    limits.append(0.5 * explicit_timestep_limit(friction_motor, rotor_inertia))
    limits.append(0.5 * explicit_timestep_limit(friction_load, params.load_inertia))
    return min(limits)


@njit(cache=True, inline="always")
def _mesh_torque(z: float, z_dot: float, k: float, c: float, alpha: float, unilateral: bool) -> float:
    """T = k·D_α(z) + c·ż·[|z| >= α] (docs/method.md §1), optionally never pulling."""
    if z >= alpha:
        t = k * (z - alpha) + c * z_dot
        if unilateral and t < 0.0:
            t = 0.0
    elif z <= -alpha:
        t = k * (z + alpha) + c * z_dot
        if unilateral and t > 0.0:
            t = 0.0
    else:
        t = 0.0
    return t


@njit(cache=True)
def _advance(
    x: npt.NDArray[np.float64],
    bristle: npt.NDArray[np.float64],
    n_steps: int,
    p: npt.NDArray[np.float64],
    u: npt.NDArray[np.float64],
    load_torque: float,
    pf_motor: npt.NDArray[np.float64],
    pf_load: npt.NDArray[np.float64],
    mesh_out: npt.NDArray[np.float64],
    max_speed: float,
) -> int:
    """Advance ``x = [θ_1..θ_4, θ_m, θ̇_1..θ̇_4, θ̇_m]`` (load-referred) by ``n_steps`` steps.

    ``u`` (4,) are the load-referred motor torques incl. motor disturbances, ``load_torque`` the
    external load torque, both held. ``bristle`` (5,) holds the LuGre states (motors, then load;
    motor side for motors). Writes the final mesh torques to ``mesh_out``. Returns -1 if the
    state is valid at the end, else the index (0..4 motors, 4 load) of the first bad channel.
    """
    dt = p[_P_DT]
    inv_j = p[_P_INV_J]
    inv_jm = p[_P_INV_JM]
    k = p[_P_K]
    c = p[_P_C]
    alpha = p[_P_ALPHA]
    b_i = p[_P_BI]
    b_m = p[_P_BM]
    n = p[_P_N]
    unilateral = p[_P_UNI] != 0.0
    for _ in range(n_steps):
        th_m = x[4]
        w_m = x[9]
        total = 0.0
        for i in range(N_MOTORS):
            w_i = x[5 + i]
            t = _mesh_torque(x[i] - th_m, w_i - w_m, k, c, alpha, unilateral)
            total += t
            # Motor friction lives on the motor side: evaluate at n·θ̇, refer back with n.
            tf, bristle[i] = friction_kernel(pf_motor, n * w_i, bristle[i], dt)
            x[5 + i] = w_i + dt * inv_j * (u[i] - n * tf - b_i * w_i - t)
        tf, bristle[4] = friction_kernel(pf_load, w_m, bristle[4], dt)
        x[9] = w_m + dt * inv_jm * (total + load_torque - tf - b_m * w_m)
        for j in range(5):
            x[j] += dt * x[5 + j]
    for i in range(N_MOTORS):
        mesh_out[i] = _mesh_torque(x[i] - x[4], x[5 + i] - x[9], k, c, alpha, unilateral)
    for j in range(5):
        if not (math.isfinite(x[j]) and abs(x[5 + j]) < max_speed):
            return j
    return -1


class LumpedPlant:
    """docs/method.md §1 as a :class:`~mms_twin.plant.base.Plant` (motor side at its interface).

    Parameters
    ----------
    params : LumpedParams
        Load-referred parameters (identified on the twin).
    control_period : float
        s; a whole multiple of ``physics_timestep``.
    physics_timestep : float
        s; subdivided internally as the module notes say (``internal_timestep``).
    friction_motor, friction_load : FrictionSpec
        Motor friction (motor side units, same law for all four motors) and load friction.
    disturbance : DisturbanceSpec
    sensors : SensorSpec
    torque_limit : float
        |τ_i| limit, N·m, motor side, > 0; commands are clipped to it.
    unilateral_contact : bool
        If True, a mesh never pulls (module notes). Default False: the paper's law.
    """

    def __init__(
        self,
        params: LumpedParams,
        *,
        control_period: float,
        physics_timestep: float,
        friction_motor: FrictionSpec,
        friction_load: FrictionSpec,
        disturbance: DisturbanceSpec,
        sensors: SensorSpec,
        torque_limit: float,
        unilateral_contact: bool = False,
    ) -> None:
        if not physics_timestep > 0:
            raise ValueError(f"lumped.physics_timestep must be > 0, got {physics_timestep}")
        if not control_period > 0:
            raise ValueError(f"lumped.control_period must be > 0, got {control_period}")
        ratio = control_period / physics_timestep
        n_physics = round(ratio)
        if n_physics < 1 or abs(ratio - n_physics) > 1e-9 * ratio:
            raise ValueError(
                "control_period must be a whole multiple of physics_timestep, got "
                f"control_period={control_period} and physics_timestep={physics_timestep}"
            )
        if not torque_limit > 0:
            raise ValueError(f"lumped.torque_limit must be > 0, got {torque_limit}")
        self.params = params
        self.gear_ratio = params.gear_ratio
        self.backlash = 2.0 * params.backlash_half_width
        self.control_period = control_period
        self.physics_timestep = physics_timestep
        self.torque_limit = torque_limit
        limit = internal_timestep_limit(
            params, friction_motor=friction_motor, friction_load=friction_load
        )
        m = max(1, math.ceil(physics_timestep / limit * (1.0 - 1e-12)))
        self.internal_timestep = physics_timestep / m
        if self.internal_timestep < MIN_INTERNAL_TIMESTEP:
            raise ValueError(
                f"lumped internal timestep must be >= {MIN_INTERNAL_TIMESTEP} s, got "
                f"{self.internal_timestep:.3g} s (friction.smoothing_velocity too small, or "
                "mesh too stiff)"
            )
        self.n_internal_steps = n_physics * m  # per control period
        n = params.gear_ratio
        self._p = np.zeros(10)
        self._p[_P_DT] = self.internal_timestep
        self._p[_P_INV_J] = 1.0 / params.motor_inertia
        self._p[_P_INV_JM] = 1.0 / params.load_inertia
        self._p[_P_K] = params.mesh_stiffness
        self._p[_P_C] = params.mesh_damping
        self._p[_P_ALPHA] = params.backlash_half_width
        self._p[_P_BI] = params.motor_damping
        self._p[_P_BM] = params.load_damping
        self._p[_P_N] = n
        self._p[_P_UNI] = 1.0 if unilateral_contact else 0.0
        self._pf_motor = pack(friction_motor)
        self._pf_load = pack(friction_load)
        self._disturbance = Disturbance(disturbance)
        self._encoders = Encoders(sensors, control_period)
        self._x = np.zeros(2 * (N_MOTORS + 1))
        self._bristle = np.zeros(N_MOTORS + 1)
        self._mesh = np.zeros(N_MOTORS)
        self._u = np.zeros(N_MOTORS)
        self._applied = np.zeros(N_MOTORS)
        self._time = 0.0
        self._n_periods = 0
        self._ready = False

    # -- Plant protocol ----------------------------------------------------------------------

    def reset(self, rng: np.random.Generator) -> Measurement:
        """Rest at zero, every pinion in the middle of its gap; disturbance phases and sensor
        noise from independent children of ``rng``."""
        disturbance_rng, sensor_rng = rng.spawn(2)
        self._x[:] = 0.0
        self._bristle[:] = 0.0
        self._mesh[:] = 0.0
        self._applied[:] = 0.0
        self._time = 0.0
        self._n_periods = 0
        self._disturbance.reset(disturbance_rng)
        self._ready = True
        return self._encoders.reset(
            sensor_rng, time=0.0, motor_angles=self._motor_angles(), load_angle=self._x[4]
        )

    def step(
        self, motor_torque: npt.NDArray[np.float64], *, extra_load_torque: float = 0.0
    ) -> Measurement:
        """Hold ``motor_torque`` (shape (4,), N·m, motor side; clipped to ±torque_limit) for one
        control period; returns the encoder reading at its end."""
        if not self._ready:
            raise RuntimeError("LumpedPlant.reset(rng) must be called before step()")
        tau = np.asarray(motor_torque, dtype=np.float64)
        if tau.shape != (N_MOTORS,):
            raise ValueError(f"motor_torque must have shape ({N_MOTORS},), got {tau.shape}")
        lim = self.torque_limit
        np.minimum(np.maximum(tau, -lim), lim, out=self._applied)
        load_dist, motor_dist = self._disturbance.torques(self._time)
        n = self.gear_ratio
        np.multiply(self._applied + motor_dist, n, out=self._u)
        bad = _advance(
            self._x,
            self._bristle,
            self.n_internal_steps,
            self._p,
            self._u,
            load_dist + extra_load_torque,
            self._pf_motor,
            self._pf_load,
            self._mesh,
            MAX_SPEED,
        )
        self._n_periods += 1
        # Multiply rather than accumulate, so long runs keep the clock exact.
        self._time = self._n_periods * self.control_period
        if bad >= 0:
            self._ready = False
            where = "load" if bad == N_MOTORS else f"motor{bad + 1} mesh"
            raise PlantDivergedError(
                f"lumped plant diverged by t={self._time:.6f} s at {where}: non-finite state or "
                f"speed above {MAX_SPEED:g} rad/s",
                time=self._time,
                where=where,
            )
        return self._encoders.read(
            time=self._time, motor_angles=self._motor_angles(), load_angle=float(self._x[4])
        )

    def state(self) -> PlantState:
        """Ground truth now (copies)."""
        x = self._x
        n = self.gear_ratio
        return PlantState(
            time=self._time,
            load_angle=float(x[4]),
            load_velocity=float(x[9]),
            motor_angles=n * x[0:4],
            motor_velocities=n * x[5:9],
            motor_torque=self._applied.copy(),
            backlash=x[0:4] - x[4],
            mesh_torque=self._mesh.copy(),
            penetration=0.0,
        )

    def _motor_angles(self) -> npt.NDArray[np.float64]:
        return self.gear_ratio * self._x[0:4]
