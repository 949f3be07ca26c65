"""Identification on the twin: the nominal numbers the lumped model and the controllers use.

Every number is measured by running (or colliding) the MuJoCo model built from the geometry,
never copied from the spec; the declared values are kept beside them for comparison.

Experiments (ours; each a few thousand physics steps)
-----------------------------------------------------
* **Transmission ratio**: all four motors drive the same constant torque after the backlash is
  taken up; n = mean motor travel / load travel.
* **Free play, load held**: with the load at 0, each pinion is turned (kinematically, through
  MuJoCo's collision detection) until its teeth touch the load's, both ways, by bisection; the
  free play is the load-side angle between the two touches (declared: b / R_load = 2·alpha).
* **Mesh stiffness k** (load-referred, one mesh, load free): pinion 1 alone in mesh, started at
  rest on its flank, is driven by constant torques tau; after the start transient the mesh
  torque is T = J_m·a + b_m·w (load equation, docs/method.md §1) and the deflection is
  delta = z_1 - e_1 (e_1 its measured touch angle), both averaged over a window to beat the
  contact chatter; k is the least-squares slope of T against delta over the torque levels.
* **Mesh damping c**: the same single mesh, from rest on the flank, is hit by a torque step;
  c is the value for which the lumped one-mesh model
  J_r·d²delta/dt² + c·d delta/dt + k·delta = J_r·u/J_i, J_r = J_i·J_m/(J_i+J_m)
  (docs/method.md §1 with D_alpha linear on the flank) best fits the twin's delta(t) (golden section
  on the RMS error; the fit residual is reported).
* **Reflected inertias** from the joint-space mass matrix (mj_fullM): J_i = n²·M[motor, motor],
  J_m = M[load, load].
* **Bearing damping** per side from the model's joint damping (referred: n²·d_motor), and a
  coast-down check of their sum: the whole train spinning with no torque decays at
  d(w)/dt = -(b_m + 4·n²·d_motor)/(J_m + 4 J_i) · w. The meshes carry almost nothing while
  coasting, so this does not see the loss below.
* **Loaded-mesh loss** (ours). While its teeth carry torque, the twin loses load-referred
  momentum that no bearing accounts for, the more the more torque a mesh carries. Tooth
  friction is zero: it comes from the soft contact on the faceted flanks and depends on the
  timestep too; the mechanism is not pinned down further. It is measured by momentum balance
  on the running train: with p = J_m·w_m + n·J_rotor·Σφ̇_i the mesh forces cancel in dp/dt but
  for this loss, the drive and bearing impulses are exact (:class:`_MomentumBalance`), so the
  residual is the momentum the meshes lost. What was measured on the default rig, and the
  commands that show it: docs/plant.md, "Loaded-mesh loss".

  - Its law, at constant speed (each motor driving tau = torque_limit/2, the load braked by
    4·n·tau): the loss torque L (N·m, load-referred) grows with the mesh torque and less than
    linearly with the speed, so it is not viscous. These points are reported
    (``steady_loss_*``), not used.
  - The lumped model has only viscous losses, so :func:`identify` gives it the viscous
    equivalent b_x (N·m·s/rad) of the loss under the drive it is compared with: tau_i =
    (torque_limit/2)·cos(2π·2 Hz·t) on every motor from rest, 1.5 s, six torque reversals
    each crossing every gap; b_x is the least-squares fit of L = b_x·w to the loss over 25 ms
    windows. It is drive-specific (another frequency, or the loaded stretches alone, give
    another b_x), because the loss is not viscous.
  - Where it goes: **motor_damping**, b_x/4 per motor. The loss happens at each loaded mesh
    and scales with the number of them (one mesh alone, same mesh torque and speed, loses a
    quarter of what four lose), and b_i is the lumped model's per-pinion term; it vanishes
    when a mesh opens, and b_i then acts only on that free pinion (J_i/b_i is seconds, nothing
    over a millisecond gap crossing), whereas on b_m it would keep braking the load with every
    gap open. In rigid motion only b_m + 4·b_i matters, so the split shows only in the mesh
    states, which follow the twin slightly better with the loss on the motors.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from mms_twin.data import IDENTIFIED_PARAMETERS, on_disk
from mms_twin.interface import LOAD_NAME, MOTOR_NAMES, N_MOTORS
from mms_twin.plant.base import LumpedParams
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import PINION_BODIES, build_model

DEFAULT_IDENTIFIED_PATH: Traversable = IDENTIFIED_PARAMETERS
"""The default rig's identified parameters, package data (``mms_twin/data/mms4.identified.json``)."""



@dataclasses.dataclass(frozen=True, slots=True)
class IdentificationReport:
    """What :func:`identify` measured on the twin (SI units, load side unless stated).

    Attributes
    ----------
    lumped : LumpedParams
        The numbers for the lumped plant / design model.
    gear_ratio_declared : float
        N_load / N_pinion.
    free_play : tuple of 4 floats
        Measured free play of each pinion with the load held, rad, load side (order motor1..4).
    free_play_declared : float
        b / R_load, rad.
    free_play_centre : tuple of 4 floats
        Middle of each measured gap, rad (0 when the assembly is mid-gap as designed).
    stiffness_torque, stiffness_deflection : tuple of floats
        The static test points: mesh torque (N·m) and deflection beyond the touch angle (rad).
    stiffness_offset : float
        Deflection at zero torque of the fitted line T = k·(delta - offset), rad (the mean
        transmission error of the faceted flanks in motion; ~0 for a clean mesh).
    damping_fit_rms : float
        RMS of the lumped fit of the step transient, rad, against ``damping_fit_peak`` (the
        transient's peak deflection, rad).
    damping_fit_peak : float
    coastdown_damping : float
        Total damping measured by coast-down, N·m·s/rad load-referred: the bearings'
        b_m + 4·n²·d_motor (the meshes are nearly unloaded while coasting).
    mesh_loss_damping : float
        b_x, viscous equivalent of the four loaded meshes' loss under the reversing drive
        (module notes), N·m·s/rad load-referred; ``lumped.motor_damping`` holds the bearing
        part plus b_x/4 (b_x clipped at 0).
    steady_loss_mesh_torque : float
        Torque each mesh carries in the constant-speed loss points, N·m load side (n·tau).
    steady_loss_speed, steady_loss_torque : tuple of floats
        Load speeds (rad/s) and the loss torque of the four meshes measured at each, N·m
        load-referred (documents the law: L/w falls with speed, so the loss is not viscous).
    physics_timestep : float
        s, the timestep the numbers were measured at (k and c depend on it).
    mujoco_version : str
    geometry : dict
        The :class:`GearTrainSpec` fields.
    """

    lumped: LumpedParams
    gear_ratio_declared: float
    free_play: tuple[float, ...]
    free_play_declared: float
    free_play_centre: tuple[float, ...]
    stiffness_torque: tuple[float, ...]
    stiffness_deflection: tuple[float, ...]
    stiffness_offset: float
    damping_fit_rms: float
    damping_fit_peak: float
    coastdown_damping: float
    mesh_loss_damping: float
    steady_loss_mesh_torque: float
    steady_loss_speed: tuple[float, ...]
    steady_loss_torque: tuple[float, ...]
    physics_timestep: float
    mujoco_version: str
    geometry: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        out = dataclasses.asdict(self)
        out["lumped"] = dataclasses.asdict(self.lumped)
        return json.loads(json.dumps(out))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IdentificationReport:
        """Inverse of :meth:`to_dict`; unknown or missing keys are errors."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        missing = names - set(data)
        if unknown or missing:
            raise ValueError(
                f"identified parameters: unknown keys {sorted(unknown)}, missing {sorted(missing)}"
            )
        kw = dict(data)
        kw["lumped"] = LumpedParams(**data["lumped"])
        for key in ("free_play", "free_play_centre", "stiffness_torque", "stiffness_deflection",
                    "steady_loss_speed", "steady_loss_torque"):
            kw[key] = tuple(float(v) for v in data[key])
        kw["geometry"] = dict(data["geometry"])
        return cls(**kw)

    def geometry_spec(self) -> GearTrainSpec:
        """The geometry the report was measured on."""
        g = dict(self.geometry)
        g["contact_solimp"] = tuple(g["contact_solimp"])
        return GearTrainSpec(**g)

    def summary(self) -> str:
        """A few human-readable lines."""
        lp = self.lumped
        fp = ", ".join(f"{v * 1e3:.4f}" for v in self.free_play)
        loss = ", ".join(
            f"L({w:g} rad/s) = {t:.3g} N·m (L/w {t / w:.3g})"
            for w, t in zip(self.steady_loss_speed, self.steady_loss_torque, strict=True)
        )
        return "\n".join([
            f"gear ratio       n   = {lp.gear_ratio:.5f}  (declared {self.gear_ratio_declared:g})",
            f"free play 2α (load held) = [{fp}] mrad  (declared {self.free_play_declared * 1e3:.4f})",
            f"half-width α = {lp.backlash_half_width * 1e3:.4f} mrad (free play 2α = "
            f"{2 * lp.backlash_half_width * 1e3:.4f} mrad, load side)",
            f"mesh stiffness   k   = {lp.mesh_stiffness:.4g} N·m/rad (load-referred, one mesh; "
            f"offset {self.stiffness_offset * 1e6:.2f} µrad)",
            f"mesh damping     c   = {lp.mesh_damping:.4g} N·m·s/rad "
            f"(fit rms {self.damping_fit_rms / self.damping_fit_peak:.1%} of peak)",
            f"inertias  J_i = {lp.motor_inertia:.5g}, J_m = {lp.load_inertia:.5g} kg·m² (load-referred)",
            f"damping b_i = {lp.motor_damping:.4g} (bearing {self.bearing_motor_damping:.4g} + "
            f"mesh loss b_x/4), b_m = {lp.load_damping:.4g} N·m·s/rad",
            f"mesh loss b_x     = {self.mesh_loss_damping:.4g} N·m·s/rad (four loaded meshes, "
            f"viscous equivalent under the reversing drive)",
            f"  at constant speed, {self.steady_loss_mesh_torque:.3g} N·m per mesh: " + loss,
            f"coast-down total  = {self.coastdown_damping:.4g} N·m·s/rad "
            f"(bearings b_m + 4·bearing {lp.load_damping + N_MOTORS * self.bearing_motor_damping:.4g})",
        ])  # fmt: skip

    @property
    def bearing_motor_damping(self) -> float:
        """The bearing part of ``lumped.motor_damping``, N·m·s/rad load-referred (n²·d_motor)."""
        return self.lumped.motor_damping - max(self.mesh_loss_damping, 0.0) / N_MOTORS


STATIC_SPEED = 2.0  # rad/s, load side, during the stiffness points (see _static_point)
STEADY_SPEEDS = (1.0, 2.0, 4.0)  # rad/s, load side, of the constant-speed mesh-loss points
STEADY_SECONDS = 0.4  # s per point: >= 6 tooth pitches at 1 rad/s


class _Rig:
    """A bare model + data with ids resolved once (the experiments run on raw MuJoCo)."""

    def __init__(self, geometry: GearTrainSpec, *, single_mesh: bool = False) -> None:
        self.g = geometry
        self.m = build_model(geometry)
        self.d = mujoco.MjData(self.m)
        m = self.m
        self.n = geometry.gear_ratio
        self.load_q = int(m.jnt_qposadr[m.joint(LOAD_NAME).id])
        self.load_v = int(m.jnt_dofadr[m.joint(LOAD_NAME).id])
        self.motor_q = np.array([m.jnt_qposadr[m.joint(n).id] for n in MOTOR_NAMES])
        self.motor_v = np.array([m.jnt_dofadr[m.joint(n).id] for n in MOTOR_NAMES])
        self.act = np.array([m.actuator(n).id for n in MOTOR_NAMES])
        if single_mesh:
            # Pinions 2-4 out of mesh: their teeth stop colliding (nothing else changes).
            for body in PINION_BODIES[1:]:
                bid = m.body(body).id
                sel = m.geom_bodyid == bid
                m.geom_contype[sel] = 0
                m.geom_conaffinity[sel] = 0

    def reset(self) -> None:
        mujoco.mj_resetData(self.m, self.d)

    def z(self, i: int) -> float:
        return float(self.d.qpos[self.motor_q[i]] / self.n - self.d.qpos[self.load_q])

    def touching(self, i: int, z: float) -> bool:
        d = self.d
        d.qpos[:] = 0.0
        d.qpos[self.motor_q[i]] = z * self.n
        mujoco.mj_forward(self.m, d)
        return d.ncon > 0


def _touch_angle(rig: _Rig, i: int, sign: float) -> float:
    """|z| at which pinion i first touches the held load on the ``sign`` flank, rad."""
    lo, hi = 0.0, 0.5 * math.pi / rig.g.load_teeth  # half a pitch is surely past the flank
    if rig.touching(i, 0.0):
        raise RuntimeError(f"{MOTOR_NAMES[i]} touches the load at z = 0: assembly is not mid-gap")
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        if rig.touching(i, sign * mid):
            hi = mid
        else:
            lo = mid
    return hi


def _gear_ratio(geometry: GearTrainSpec, torque: float) -> float:
    rig = _Rig(geometry)
    rig.reset()
    d = rig.d
    d.ctrl[rig.act] = torque
    dt = geometry.physics_timestep
    mujoco.mj_step(rig.m, d, nstep=round(0.05 / dt))  # take up the backlash
    q0 = d.qpos.copy()
    mujoco.mj_step(rig.m, d, nstep=round(0.5 / dt))
    dq = d.qpos - q0
    return float(np.mean(dq[rig.motor_q]) / dq[rig.load_q])


def _flank_start(rig: _Rig, touch: float, torque: float, speed: float = 0.0) -> None:
    """Pinion 1 exactly touching its positive flank, the pair turning together at ``speed``
    (rad/s, load side), torque ``torque`` (N·m) on motor 1."""
    rig.reset()
    d = rig.d
    d.qpos[rig.motor_q[0]] = touch * rig.n
    d.qvel[rig.load_v] = speed
    d.qvel[rig.motor_v[0]] = rig.n * speed
    d.ctrl[:] = 0.0
    d.ctrl[rig.act[0]] = torque


def _static_point(rig: _Rig, touch: float, torque: float) -> tuple[float, float]:
    """(mean mesh torque N·m, mean deflection rad) for one constant drive torque."""
    g = rig.g
    dt = g.physics_timestep
    # Turning at STATIC_SPEED the window spans several tooth pitches, so the faceted flanks'
    # transmission error (a few µrad, tooth-periodic) averages out of the deflection.
    _flank_start(rig, touch, torque, STATIC_SPEED)
    d = rig.d
    mujoco.mj_step(rig.m, d, nstep=round(0.02 / dt))  # start transient
    pitch = 2.0 * math.pi / g.load_teeth
    n_avg = round(4 * pitch / STATIC_SPEED / dt)
    w0 = float(d.qvel[rig.load_v])
    deflection = 0.0
    velocity = 0.0
    for _ in range(n_avg):
        mujoco.mj_step(rig.m, d)
        deflection += rig.z(0) - touch
        velocity += float(d.qvel[rig.load_v])
    w1 = float(d.qvel[rig.load_v])
    # Load equation (docs/method.md §1 with one mesh): J_m·a = T - b_m·w.
    mesh = g.load_inertia * (w1 - w0) / (n_avg * dt) + g.load_damping * velocity / n_avg
    return mesh, deflection / n_avg


def _step_transient(rig: _Rig, touch: float, torque: float, seconds: float) -> npt.NDArray[np.float64]:
    dt = rig.g.physics_timestep
    _flank_start(rig, touch, torque)
    out = np.empty(round(seconds / dt) + 1)
    out[0] = 0.0
    for k in range(1, out.size):
        mujoco.mj_step(rig.m, rig.d)
        out[k] = rig.z(0) - touch
    return out


def _lumped_step(k: float, c: float, j_i: float, j_m: float, u: float,
                 t: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Exact response delta(t) of J_r·x'' + c·x' + k·x = J_r·u/J_i from rest (no contact loss)."""
    j_r = j_i * j_m / (j_i + j_m)
    a = np.array([[0.0, 1.0], [-k / j_r, -c / j_r]])
    x_ss = np.array([u / j_i * j_r / k, 0.0])
    lam, vec = np.linalg.eig(a)
    coef = np.linalg.solve(vec, -x_ss)
    x = (vec[0][None, :] * coef[None, :] * np.exp(np.outer(t, lam))).sum(axis=1).real
    return x_ss[0] + x


def _fit_damping(k: float, j_i: float, j_m: float, u: float, t: npt.NDArray[np.float64],
                 delta: npt.NDArray[np.float64]) -> tuple[float, float]:
    """Golden-section search of c (log scale) minimising the RMS fit error; (c, rms)."""
    c_crit = 2.0 * math.sqrt(k * j_i * j_m / (j_i + j_m))

    def cost(log_c: float) -> float:
        model = _lumped_step(k, math.exp(log_c), j_i, j_m, u, t)
        return float(np.sqrt(np.mean((model - delta) ** 2)))

    lo, hi = math.log(0.01 * c_crit), math.log(20.0 * c_crit)
    phi = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - phi * (hi - lo), lo + phi * (hi - lo)
    f1, f2 = cost(x1), cost(x2)
    for _ in range(40):
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - phi * (hi - lo)
            f1 = cost(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + phi * (hi - lo)
            f2 = cost(x2)
    best = 0.5 * (lo + hi)
    return math.exp(best), cost(best)


def _coastdown(geometry: GearTrainSpec, speed: float, seconds: float) -> float:
    """Total load-referred damping from the decay of the spinning train, N·m·s/rad."""
    rig = _Rig(geometry)
    rig.reset()
    d = rig.d
    n = rig.n
    # Spin up under torque so every pinion rests on its flank, then let go.
    d.qvel[rig.load_v] = speed
    d.qvel[rig.motor_v] = n * speed
    dt = geometry.physics_timestep
    d.ctrl[rig.act] = 0.2
    mujoco.mj_step(rig.m, d, nstep=round(0.05 / dt))
    d.ctrl[:] = 0.0
    mujoco.mj_step(rig.m, d, nstep=round(0.05 / dt))
    w0 = float(d.qvel[rig.load_v])
    mujoco.mj_step(rig.m, d, nstep=round(seconds / dt))
    w1 = float(d.qvel[rig.load_v])
    j_total = geometry.load_inertia + N_MOTORS * geometry.load_referred_motor_inertia
    return j_total * math.log(w0 / w1) / seconds


class _MomentumBalance:
    """Load-referred momentum residual of the running rig (ours, docs/method.md §1 summed over the
    five shafts, the internal mesh forces cancelling but for what the meshes lose)::

        p = J_m·w_m + n·J_rotor·sum_i(phi_dot_i)
        R(t) = p(t) - p(0) - [impulse of the drive and brake] + b_m·Δθ_m + n·d_motor·sum_i Δphi_i
             = -(momentum the meshes lost)

    The bearing terms are exact displacements: MuJoCo's implicit joint damping acts at the new
    velocity, the one that also moves the angles. ``impulse`` is accumulated by the caller.
    """

    def __init__(self, rig: _Rig, ratio: float) -> None:
        self.rig = rig
        self.ratio = ratio
        full = np.zeros((rig.m.nv, rig.m.nv))
        mujoco.mj_forward(rig.m, rig.d)
        mujoco.mj_fullM(rig.m, rig.d, full)
        self.j_rotor = full[rig.motor_v, rig.motor_v].copy()
        self.j_m = float(full[rig.load_v, rig.load_v])
        self.d_motor = rig.m.dof_damping[rig.motor_v].copy()
        self.d_load = float(rig.m.dof_damping[rig.load_v])
        self.p0 = self._momentum()
        self.q0 = rig.d.qpos.copy()

    def _momentum(self) -> float:
        d, rig = self.rig.d, self.rig
        return self.j_m * float(d.qvel[rig.load_v]) + self.ratio * float(self.j_rotor @ d.qvel[rig.motor_v])

    def residual(self, impulse: float) -> float:
        """R now, given the drive + brake impulse since construction, N·m·s load-referred."""
        rig = self.rig
        dq = rig.d.qpos - self.q0
        bearing = self.d_load * dq[rig.load_q] + self.ratio * float(self.d_motor @ dq[rig.motor_q])
        return self._momentum() - self.p0 - impulse + bearing


def _steady_loss(
    geometry: GearTrainSpec, *, ratio: float, touch: list[float], torque: float, speed: float,
    seconds: float, single_mesh: bool = False,
) -> float:
    """Loss torque of the loaded meshes at constant ``speed`` (rad/s, load side), N·m
    load-referred: each motor in mesh (all four, or motor 1 alone with ``single_mesh``) drives
    ``torque`` (N·m, motor side) and the load is braked by as much, so the train turns steadily
    with each mesh carrying n·torque; ``touch`` are the pinions' touch angles (rad, load side)
    on the driving flank, where they start. L is minus the least-squares slope of the momentum
    residual (:class:`_MomentumBalance`) against time, which averages out the tooth-passing
    ripple of p."""
    rig = _Rig(geometry, single_mesh=single_mesh)
    rig.reset()
    d = rig.d
    driven = rig.motor_q[:1] if single_mesh else rig.motor_q
    d.qpos[driven] = np.asarray(touch[: driven.size]) * rig.n
    d.qvel[rig.load_v] = speed
    d.qvel[rig.motor_v[: driven.size]] = rig.n * speed
    d.ctrl[rig.act[: driven.size]] = torque
    d.qfrc_applied[rig.load_v] = -driven.size * ratio * torque
    dt = geometry.physics_timestep
    mujoco.mj_step(rig.m, d, nstep=round(0.02 / dt))  # settle from the exact-touch start
    balance = _MomentumBalance(rig, ratio)
    stride = 5  # residual every 5th step: plenty for a straight line, less Python
    t = np.arange(1, round(seconds / dt / stride) + 1) * (stride * dt)
    residual = np.empty(t.size)
    for k in range(t.size):
        mujoco.mj_step(rig.m, d, nstep=stride)
        residual[k] = balance.residual(0.0)  # drive and brake cancel
    slope, _ = np.polyfit(t, residual, 1)
    return float(-slope)


REVERSING_FREQUENCY = 2.0  # Hz, the reversing drive of the mesh-loss fit (see identify())
REVERSING_SECONDS = 1.5  # s: three periods, six torque reversals
LOSS_WINDOW = 0.025  # s, > one tooth pitch at the drive's peak speed (~3 rad/s: 20 ms)


def _reversing_loss_damping(geometry: GearTrainSpec, *, ratio: float, amplitude: float) -> float:
    """Viscous equivalent b_x (N·m·s/rad, load-referred, all four meshes) of the mesh loss
    under the reversing drive tau_i = amplitude·cos(2π·f·t) on every motor from rest mid-gap.

    Over consecutive windows of ``LOSS_WINDOW`` the momentum residual (:class:`_MomentumBalance`)
    changes by ΔR_w = -∫L dt and the load turns by Δθ_w = ∫w dt; b_x is the least-squares
    ΔR_w = -b_x·Δθ_w, i.e. the viscous law L = b_x·w fitted to the loss rate. (A fit of R
    itself against θ_m weighs the run by where the load happens to be, so it moves with the
    bearing damping; the windowed fit much less: docs/plant.md, "Loaded-mesh loss".)
    """
    rig = _Rig(geometry)
    rig.reset()
    d = rig.d
    balance = _MomentumBalance(rig, ratio)
    dt = geometry.physics_timestep
    per_window = max(1, round(LOSS_WINDOW / dt))
    n_windows = round(REVERSING_SECONDS / dt) // per_window
    residual = np.zeros(n_windows + 1)
    angle = np.zeros(n_windows + 1)
    impulse = 0.0
    omega = 2.0 * math.pi * REVERSING_FREQUENCY
    k = 0
    for w in range(1, n_windows + 1):
        for _ in range(per_window):
            tau = amplitude * math.cos(omega * k * dt)
            d.ctrl[rig.act] = tau
            impulse += 4.0 * ratio * tau * dt  # held over the step, as MuJoCo integrates it
            mujoco.mj_step(rig.m, d)
            k += 1
        residual[w] = balance.residual(impulse)
        angle[w] = d.qpos[rig.load_q]
    d_residual, d_angle = np.diff(residual), np.diff(angle)
    return float(-(d_angle @ d_residual) / (d_angle @ d_angle))


def identify(geometry: GearTrainSpec, *, torque_limit: float = 5.0) -> IdentificationReport:
    """Measure the lumped parameters of ``geometry`` on the twin (about a second of CPU).

    ``torque_limit`` (N·m, motor side) sets the test torques: the static stiffness points at
    20 %, 50 % and 80 % of it (below ~20 % the facets' µrad transmission error is a large part
    of the deflection), the ratio drive and the damping step at 10 %, the mesh-loss drives
    (reversing and constant-speed) at 50 %, the amplitude the lumped model is compared at.
    """
    if not torque_limit > 0:
        raise ValueError(f"identify.torque_limit must be > 0, got {torque_limit}")
    g = geometry
    n_declared = g.gear_ratio

    # Free play, load held (collision geometry, bisection).
    rig = _Rig(g)
    plus = [_touch_angle(rig, i, +1.0) for i in range(N_MOTORS)]
    minus = [_touch_angle(rig, i, -1.0) for i in range(N_MOTORS)]
    free_play = tuple(p + q for p, q in zip(plus, minus, strict=True))
    centre = tuple(0.5 * (p - q) for p, q in zip(plus, minus, strict=True))

    # Reflected inertias from the mass matrix.
    mujoco.mj_resetData(rig.m, rig.d)
    mujoco.mj_forward(rig.m, rig.d)
    full = np.zeros((rig.m.nv, rig.m.nv))
    mujoco.mj_fullM(rig.m, rig.d, full)
    j_rotor = float(np.mean([full[v, v] for v in rig.motor_v]))
    j_m = float(full[rig.load_v, rig.load_v])

    ratio = _gear_ratio(g, 0.1 * torque_limit)
    j_i = ratio**2 * j_rotor

    # Static mesh stiffness, one mesh, load free.
    single = _Rig(g, single_mesh=True)
    points = [_static_point(single, plus[0], f * torque_limit) for f in (0.2, 0.5, 0.8)]
    torques = np.array([p[0] for p in points])
    deflections = np.array([p[1] for p in points])
    slope, intercept = np.polyfit(deflections, torques, 1)
    k = float(slope)
    if not k > 0:
        raise RuntimeError(f"identified mesh stiffness is not positive: {k}")

    # Mesh damping from a torque step.
    seconds = 0.015
    u = ratio * 0.1 * torque_limit
    delta = _step_transient(single, plus[0], 0.1 * torque_limit, seconds)
    t = np.arange(delta.size) * g.physics_timestep
    c, rms = _fit_damping(k, j_i, j_m, u, t, delta)

    b_i = ratio**2 * float(rig.m.dof_damping[rig.motor_v[0]])
    b_m = float(rig.m.dof_damping[rig.load_v])
    coast = _coastdown(g, speed=10.0, seconds=1.0)

    # Loaded-mesh loss: its viscous equivalent under the reversing drive goes into b_i (one
    # quarter per motor, module notes); the constant-speed points document its real law.
    drive = 0.5 * torque_limit
    loss_damping = _reversing_loss_damping(g, ratio=ratio, amplitude=drive)
    loss_torque = tuple(
        _steady_loss(g, ratio=ratio, touch=plus, torque=drive, speed=w, seconds=STEADY_SECONDS)
        for w in STEADY_SPEEDS
    )

    lumped = LumpedParams(
        gear_ratio=ratio,
        motor_inertia=j_i,
        load_inertia=j_m,
        mesh_stiffness=k,
        mesh_damping=c,
        backlash_half_width=0.5 * float(np.mean(free_play)),
        motor_damping=b_i + max(loss_damping, 0.0) / N_MOTORS,
        load_damping=b_m,
    )
    geometry_dict = dataclasses.asdict(g)
    geometry_dict["contact_solimp"] = list(g.contact_solimp)
    return IdentificationReport(
        lumped=lumped,
        gear_ratio_declared=n_declared,
        free_play=free_play,
        free_play_declared=g.backlash_angle,
        free_play_centre=centre,
        stiffness_torque=tuple(float(v) for v in torques),
        stiffness_deflection=tuple(float(v) for v in deflections),
        stiffness_offset=float(-intercept / slope),
        damping_fit_rms=rms,
        damping_fit_peak=float(np.max(np.abs(delta))),
        coastdown_damping=coast,
        mesh_loss_damping=loss_damping,
        steady_loss_mesh_torque=ratio * drive,
        steady_loss_speed=STEADY_SPEEDS,
        steady_loss_torque=loss_torque,
        physics_timestep=g.physics_timestep,
        mujoco_version=mujoco.__version__,
        geometry=geometry_dict,
    )


def write_identified(report: IdentificationReport, path: str | Path | Traversable | None = None) -> Path:
    """Write ``report`` as JSON (default: the package's :data:`DEFAULT_IDENTIFIED_PATH`, in a
    checkout ``src/mms_twin/data/mms4.identified.json``); returns the path."""
    if isinstance(path, str | os.PathLike):
        target = Path(path)
    else:
        target = on_disk(DEFAULT_IDENTIFIED_PATH if path is None else path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(report.to_dict(), indent=2, sort_keys=True) + "\n")
    return target


def load_identified(path: str | Path | Traversable | None = None) -> IdentificationReport:
    """Read a report written by :func:`write_identified` (default: the package's)."""
    if isinstance(path, str | os.PathLike):
        source: Path | Traversable = Path(path)
    else:
        source = DEFAULT_IDENTIFIED_PATH if path is None else path
    try:
        data = json.loads(source.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{source}: no identified parameters (run `mms-twin model identify`)") from None
    return IdentificationReport.from_dict(data)
