"""The MuJoCo twin: the four-pinion gear train with tooth-contact backlash as a :class:`Plant`.

One control period = ``n_substeps`` MuJoCo steps under a zero-order hold of the four clipped
motor torques (actuators ``motor1..motor4``, motor side). Each substep the friction
(:mod:`mms_twin.plant.friction`, motor side on each motor hinge, load side on the load) and the
disturbance torques (:mod:`mms_twin.plant.disturbance`, evaluated once per period) enter as
generalised forces ``qfrc_applied``::

    qfrc_applied[motor_i] = T_dm,i(t) - T_fm(phi_dot_i)           (N·m, motor side)
    qfrc_applied[load]    = T_dl(t) + extra_load_torque - T_fl(theta_dot_m)   (N·m, load side)

Friction is explicit in MuJoCo's step (it is an applied force), so its explicit-stability limit
is checked against the bare inertias (:func:`~mms_twin.plant.friction.explicit_timestep_limit`).

Sign conventions (see :mod:`mms_twin.plant.mjcf`): motor hinges have axis -z, so a positive motor
torque drives the load positively; z_i = motor_angle_i / n - load_angle is zero mid-gap, and
``mesh_torque`` is the torque each mesh puts on the load about +z (N·m, load side), from the
contact forces.

After every period the state is checked (non-finite qpos/qvel, any new MuJoCo warning, tooth
penetration beyond ``penetration_limit``); a failure raises
:class:`~mms_twin.plant.base.PlantDivergedError` naming the time and the part.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import numpy.typing as npt

from mms_twin import LOAD_NAME, MOTOR_NAMES
from mms_twin.control.base import N_MOTORS, Measurement
from mms_twin.plant.base import PlantDivergedError, PlantState
from mms_twin.plant.disturbance import Disturbance, DisturbanceSpec
from mms_twin.plant.friction import Friction, FrictionSpec
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import LOAD_BODY, PINION_BODIES, build_model
from mms_twin.plant.sensors import Encoders, SensorSpec


def whole_substeps(control_period: float, physics_timestep: float) -> int:
    """Number of physics steps per control period; ValueError unless it is a whole number >= 1."""
    ratio = control_period / physics_timestep
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise ValueError(
            f"control_period must be a whole multiple of physics_timestep {physics_timestep} s, "
            f"got {control_period} s"
        )
    return n


class TwinPlant:
    """The MuJoCo gear-train twin (implements :class:`mms_twin.plant.base.Plant`).

    Parameters
    ----------
    geometry : GearTrainSpec
        The rig; the model is built from it (:func:`mms_twin.plant.mjcf.build_model`).
    control_period : float
        s, a whole multiple of ``geometry.physics_timestep``.
    friction_motor, friction_load : FrictionSpec
        Friction on each motor shaft (motor side) and on the load.
    disturbance : DisturbanceSpec
    sensors : SensorSpec
    torque_limit : float
        |motor torque| limit, N·m, motor side (commands are clipped).
    penetration_limit : float, optional
        Deepest tooth penetration, m, before the run counts as diverged; default 0.1·module
        (ours: a stable mesh stays below ~0.15 mm at the full torque limit, teeth passing
        through each other go far deeper).
    """

    def __init__(
        self,
        geometry: GearTrainSpec,
        *,
        control_period: float,
        friction_motor: FrictionSpec,
        friction_load: FrictionSpec,
        disturbance: DisturbanceSpec,
        sensors: SensorSpec,
        torque_limit: float,
        penetration_limit: float | None = None,
    ) -> None:
        if not torque_limit > 0:
            raise ValueError(f"plant.torque_limit must be > 0, got {torque_limit}")
        if penetration_limit is not None and not penetration_limit > 0:
            raise ValueError(f"plant.penetration_limit must be > 0, got {penetration_limit}")
        self.geometry = geometry
        self.physics_timestep = geometry.physics_timestep
        self.n_substeps = whole_substeps(control_period, self.physics_timestep)
        self.control_period = control_period
        self.gear_ratio = geometry.gear_ratio
        self.backlash = geometry.backlash_angle
        self.torque_limit = float(torque_limit)
        self.penetration_limit = (
            0.1 * geometry.module if penetration_limit is None else float(penetration_limit)
        )

        self._model = build_model(geometry)
        self._data = mujoco.MjData(self._model)
        m = self._model
        # Ids resolved once, by name.
        self._load_qpos = int(m.jnt_qposadr[m.joint(LOAD_NAME).id])
        self._load_dof = int(m.jnt_dofadr[m.joint(LOAD_NAME).id])
        self._motor_qpos = np.array([m.jnt_qposadr[m.joint(n).id] for n in MOTOR_NAMES])
        self._motor_dof = np.array([m.jnt_dofadr[m.joint(n).id] for n in MOTOR_NAMES])
        self._actuators = np.array([m.actuator(n).id for n in MOTOR_NAMES])
        # geom -> pinion index (0..3), -1 for load/visual geoms; geom -> is a load tooth.
        body_to_pinion = {m.body(b).id: i for i, b in enumerate(PINION_BODIES)}
        self._geom_pinion = np.array([body_to_pinion.get(int(b), -1) for b in m.geom_bodyid])
        self._geom_is_load = m.geom_bodyid == m.body(LOAD_BODY).id
        self._frictionless = bool(np.all(m.geom_condim[self._geom_pinion >= 0] == 1))

        self._friction_motor = Friction(friction_motor, N_MOTORS, inertia=geometry.motor_inertia)
        self._friction_load = Friction(friction_load, 1, inertia=geometry.load_inertia)
        self._friction_on = (friction_motor.model != "none", friction_load.model != "none")
        self._disturbance = Disturbance(disturbance)
        self._encoders = Encoders(sensors, control_period)

        self._period_index = 0
        self._applied = np.zeros(N_MOTORS)
        self._penetration = 0.0
        self._warnings0 = np.zeros(len(self._data.warning), dtype=np.int64)
        self._reset_done = False

    # ------------------------------------------------------------------ read-only views
    @property
    def model(self) -> mujoco.MjModel:
        """The compiled model (for viewers; do not edit)."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The live MjData (for viewers and the Rerun 3D view; read only)."""
        return self._data

    @property
    def time(self) -> float:
        """Simulated time, s (a whole number of control periods)."""
        return self._period_index * self.control_period

    def motor_angles(self) -> npt.NDArray[np.float64]:
        """True motor-shaft angles, rad, motor side, shape (4,) (a copy)."""
        return self._data.qpos[self._motor_qpos].copy()

    def load_angle(self) -> float:
        """True load angle, rad."""
        return float(self._data.qpos[self._load_qpos])

    def qpos_named(self) -> dict[str, float]:
        """Joint angles by joint name (``load``, ``motor1..motor4``), rad."""
        q = self._data.qpos
        out = {LOAD_NAME: float(q[self._load_qpos])}
        out.update({n: float(q[a]) for n, a in zip(MOTOR_NAMES, self._motor_qpos, strict=True)})
        return out

    # ------------------------------------------------------------------ Plant protocol
    def reset(self, rng: np.random.Generator) -> Measurement:
        """All joints at zero (every pinion mid-gap), at rest; randomness from ``rng``."""
        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        self._period_index = 0
        self._applied[:] = 0.0
        self._penetration = 0.0
        self._warnings0 = d.warning.number.copy()
        self._friction_motor.reset()
        self._friction_load.reset()
        self._disturbance.reset(rng)
        self._reset_done = True
        return self._encoders.reset(
            rng, time=0.0, motor_angles=self.motor_angles(), load_angle=self.load_angle()
        )

    def step(
        self, motor_torque: npt.NDArray[np.float64], *, extra_load_torque: float = 0.0
    ) -> Measurement:
        """Advance one control period under ``motor_torque`` (shape (4,), N·m, motor side)."""
        if not self._reset_done:
            raise RuntimeError("TwinPlant.reset(rng) must be called before step()")
        m, d = self._model, self._data
        lim = self.torque_limit
        tau = self._applied
        np.minimum(motor_torque, lim, out=tau)
        np.maximum(tau, -lim, out=tau)
        if not math.isfinite(float(tau.sum())):
            bad = MOTOR_NAMES[int(np.argmax(~np.isfinite(tau)))]
            t = self.time
            raise PlantDivergedError(
                f"non-finite torque command for {bad} at t = {t:.6g} s", time=t, where=f"{bad} command"
            )
        d.ctrl[self._actuators] = tau
        load_dist, motor_dist = self._disturbance.torques(self.time)
        load_drive = load_dist + float(extra_load_torque)
        dt = self.physics_timestep
        mdof, ldof = self._motor_dof, self._load_dof
        fric_m, fric_l = self._friction_on
        qfrc, qvel = d.qfrc_applied, d.qvel
        qfrc[mdof] = motor_dist
        qfrc[ldof] = load_drive
        deepest = 0.0
        for _ in range(self.n_substeps):
            if fric_m:
                qfrc[mdof] = motor_dist - self._friction_motor.torque(qvel[mdof], dt)
            if fric_l:
                qfrc[ldof] = load_drive - self._friction_load.torque(qvel[ldof : ldof + 1], dt)[0]
            mujoco.mj_step(m, d)
            if d.ncon:
                depth = -float(d.contact.dist.min())
                if depth > deepest:
                    deepest = depth
        self._period_index += 1
        self._penetration = deepest
        self._check(deepest)
        return self._encoders.read(
            time=self.time, motor_angles=self.motor_angles(), load_angle=self.load_angle()
        )

    def state(self) -> PlantState:
        """Ground truth now (see :class:`~mms_twin.plant.base.PlantState`)."""
        d = self._data
        motor_angles = self.motor_angles()
        load_angle = self.load_angle()
        return PlantState(
            time=self.time,
            load_angle=load_angle,
            load_velocity=float(d.qvel[self._load_dof]),
            motor_angles=motor_angles,
            motor_velocities=d.qvel[self._motor_dof].copy(),
            motor_torque=self._applied.copy(),
            backlash=motor_angles / self.gear_ratio - load_angle,
            mesh_torque=self.mesh_torque(),
            penetration=self._penetration,
        )

    # ------------------------------------------------------------------ contact forces
    def mesh_torque(self) -> npt.NDArray[np.float64]:
        """Torque each pinion's mesh applies to the load about +z, N·m, load side, shape (4,).

        Sum over contacts of (p × F)_z, F the contact force on the load tooth, p its point
        (the load axis is the world z axis through the origin).
        """
        m, d = self._model, self._data
        out = np.zeros(N_MOTORS)
        ncon = d.ncon
        if ncon == 0:
            return out
        con = d.contact
        g1, g2 = con.geom1, con.geom2
        pinion = np.where(self._geom_pinion[g1] >= 0, self._geom_pinion[g1], self._geom_pinion[g2])
        # The contact normal points from geom1 to geom2; the force on geom2 is +f·n.
        sign = np.where(self._geom_is_load[g2], 1.0, -1.0)
        frame = con.frame.reshape(ncon, 3, 3)
        if self._frictionless:
            efc = con.efc_address
            f_local = np.zeros((ncon, 3))
            f_local[:, 0] = np.where(efc >= 0, d.efc_force[np.maximum(efc, 0)], 0.0)
        else:
            f6 = np.zeros(6)
            f_local = np.zeros((ncon, 3))
            for i in range(ncon):
                mujoco.mj_contactForce(m, d, i, f6)
                f_local[i] = f6[:3]
        force = sign[:, None] * np.einsum("nij,ni->nj", frame, f_local)
        pos = con.pos
        torque = pos[:, 0] * force[:, 1] - pos[:, 1] * force[:, 0]
        valid = pinion >= 0
        np.add.at(out, pinion[valid], torque[valid])
        return out

    # ------------------------------------------------------------------ divergence guard
    def _check(self, deepest: float) -> None:
        d = self._data
        t = self.time
        warnings = d.warning.number
        new = np.nonzero(warnings > self._warnings0)[0]
        if new.size:
            names = ", ".join(mujoco.mjtWarning(int(i)).name for i in new)
            raise PlantDivergedError(
                f"MuJoCo warning(s) {names} at t = {t:.6g} s", time=t, where="mujoco"
            )
        # A sum is finite only if every term is (NaN and inf propagate): one pass, no temporaries.
        if not math.isfinite(float(d.qpos.sum()) + float(d.qvel.sum())):
            raise PlantDivergedError(f"non-finite joint state at t = {t:.6g} s", time=t, where="qpos")
        if deepest > self.penetration_limit:
            where = self._deepest_mesh()
            raise PlantDivergedError(
                f"tooth penetration {deepest * 1e3:.3g} mm beyond {self.penetration_limit * 1e3:.3g}"
                f" mm in the {where} at t = {t:.6g} s (teeth passing through each other)",
                time=t,
                where=where,
            )

    def _deepest_mesh(self) -> str:
        d = self._data
        if d.ncon == 0:
            return "gear mesh"
        i = int(np.argmin(d.contact.dist))
        g1, g2 = int(d.contact.geom1[i]), int(d.contact.geom2[i])
        p = max(self._geom_pinion[g1], self._geom_pinion[g2])
        return f"{MOTOR_NAMES[p]} mesh" if p >= 0 else "gear mesh"
