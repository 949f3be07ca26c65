"""The MuJoCo twin: the four-pinion gear train with tooth-contact backlash as a :class:`Plant`.

One control period = ``n_substeps`` MuJoCo steps under a zero-order hold of the four clipped
motor torques (actuators ``motor1..motor4``, motor side). Each substep the friction
(:mod:`mms_twin.plant.friction`, motor side on each motor hinge, load side on the load) and the
disturbance torques (:mod:`mms_twin.plant.disturbance`, evaluated once per period) enter as
generalised forces ``qfrc_applied``::

    qfrc_applied[motor_i] = T_dm,i(t) - T_fm(phi_dot_i)           (N·m, motor side)
    qfrc_applied[load]    = T_dl(t) + extra_load_torque - T_fl(theta_dot_m)   (N·m, load side)

Friction is explicit in MuJoCo's step (it is an applied force), so its explicit-stability limit
is checked against the bare inertias when the plant is built
(:func:`~mms_twin.plant.friction.explicit_timestep_limit`). It is evaluated with the compiled
:func:`~mms_twin.plant.friction.friction_kernel` (the one the lumped plant uses), all five shafts
in one call per substep that writes ``qfrc_applied`` in place.

Sign conventions (see :mod:`mms_twin.plant.mjcf`): motor hinges have axis -z, so a positive motor
torque drives the load positively; z_i = motor_angle_i / n - load_angle is zero mid-gap, and
``mesh_torque`` is the torque each mesh puts on the load about its hinge (N·m, load side), from the
contact forces: the load column of each contact row of the constraint Jacobian times that row's
force, summed per pinion (MuJoCo: qfrc_constraint = J_efcᵀ·f_efc, so the four sum to the load's
constraint torque exactly; any cone, any condim).

Cost (ours: the twin's Python must stay small against ``mj_step``): a control period is one
compiled call (:mod:`mms_twin.plant.period`: command, every substep's friction, ``mj_step``
through MuJoCo's C API and contact depths, the divergence check, the encoder reading) where
MuJoCo's C API and struct layout are verified usable from compiled code
(:mod:`mms_twin.plant._capi`), and :meth:`TwinPlant.state` a second one; otherwise (and with
``adaptive_substeps``) the same operations run from Python on views made once, per substep one
compiled friction call, ``mj_step`` and a look at the contact depths. Both paths give the same
bits. The mesh torques are computed only when :meth:`TwinPlant.state` asks.

After every period the state is checked (non-finite qpos/qvel, any new MuJoCo warning, tooth
penetration beyond ``penetration_limit``); a failure raises
:class:`~mms_twin.plant.base.PlantDivergedError` naming the time and the part.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np
import numpy.typing as npt
from mms_twin._jit import njit

from mms_twin.interface import LOAD_NAME, MOTOR_NAMES
from mms_twin.interface import N_MOTORS, Measurement
from mms_twin.plant.base import PlantDivergedError, PlantState
from mms_twin.plant.disturbance import Disturbance, DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec, explicit_timestep_limit, friction_kernel, pack
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import LOAD_BODY, PINION_BODIES, build_model, install_collision_hooks, proxy_reason
from mms_twin.plant.sensors import Encoders, SensorSpec
from mms_twin.plant.substep import LongStepper, gap_state, long_step_contact, long_step_rule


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


ARENA_GUARD = 0.25
"""Share of MuJoCo's arena (``narena``) whose use (``maxuse_arena``) sends a run from the compiled
period back to the bindings' ``mj_step`` (:meth:`TwinPlant._leave_compiled_period`); the
default model uses ~0.15 % of it."""

_CONTACT_ROWS = (
    int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
    int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL),
    int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC),
)


@njit(cache=True)
def _apply_friction(
    params: npt.NDArray[np.float64],
    qvel: npt.NDArray[np.float64],
    qfrc: npt.NDArray[np.float64],
    dofs: npt.NDArray[np.intp],
    drive: npt.NDArray[np.float64],
    bristle: npt.NDArray[np.float64],
    dt: float,
) -> None:
    """qfrc[dofs[c]] = drive[c] - T_f,c(qvel[dofs[c]]) for each channel c (module docstring).

    ``params`` (n_channels, 8) holds :func:`~mms_twin.plant.friction.pack` per channel,
    ``bristle`` (n_channels,) the LuGre states (updated in place), ``dt`` s the step the torque
    is held for. Channels: motor1..motor4 (motor side N·m, rad/s), then the load.
    """
    for c in range(dofs.shape[0]):
        j = dofs[c]
        torque, bristle[c] = friction_kernel(params[c], qvel[j], bristle[c], dt)
        qfrc[j] = drive[c] - torque


@njit(cache=True)
def _mesh_torque_dense(
    efc_j: npt.NDArray[np.float64],
    efc_force: npt.NDArray[np.float64],
    efc_type: npt.NDArray[np.int32],
    efc_id: npt.NDArray[np.int32],
    geom: npt.NDArray[np.int32],
    geom_pinion: npt.NDArray[np.intp],
    nv: int,
    load_dof: int,
    out: npt.NDArray[np.float64],
) -> None:
    """out[i] = sum over contact rows r of pinion i of J[r, load_dof]·f[r], N·m (dense J_efc);
    ``geom`` is MuJoCo's ``contact.geom`` (ncon, 2)."""
    out[:] = 0.0
    for r in range(efc_force.shape[0]):
        t = efc_type[r]
        if t != _CONTACT_ROWS[0] and t != _CONTACT_ROWS[1] and t != _CONTACT_ROWS[2]:
            continue
        c = efc_id[r]
        p = geom_pinion[geom[c, 0]]
        if p < 0:
            p = geom_pinion[geom[c, 1]]
        if p >= 0:
            out[p] += efc_j[r * nv + load_dof] * efc_force[r]


@njit(cache=True)
def _mesh_torque_sparse(
    efc_j: npt.NDArray[np.float64],
    rownnz: npt.NDArray[np.int32],
    rowadr: npt.NDArray[np.int32],
    colind: npt.NDArray[np.int32],
    efc_force: npt.NDArray[np.float64],
    efc_type: npt.NDArray[np.int32],
    efc_id: npt.NDArray[np.int32],
    geom: npt.NDArray[np.int32],
    geom_pinion: npt.NDArray[np.intp],
    load_dof: int,
    out: npt.NDArray[np.float64],
) -> None:
    """:func:`_mesh_torque_dense` for MuJoCo's row-compressed sparse J_efc."""
    out[:] = 0.0
    for r in range(efc_force.shape[0]):
        t = efc_type[r]
        if t != _CONTACT_ROWS[0] and t != _CONTACT_ROWS[1] and t != _CONTACT_ROWS[2]:
            continue
        c = efc_id[r]
        p = geom_pinion[geom[c, 0]]
        if p < 0:
            p = geom_pinion[geom[c, 1]]
        if p < 0:
            continue
        for k in range(rowadr[r], rowadr[r] + rownnz[r]):
            if colind[k] == load_dof:
                out[p] += efc_j[k] * efc_force[r]


@njit(cache=True)
def _command(
    motor_torque: npt.NDArray[np.float64],
    limit: float,
    tau: npt.NDArray[np.float64],
    ctrl: npt.NDArray[np.float64],
    actuators: npt.NDArray[np.intp],
) -> int:
    """tau = clip(motor_torque, ±limit) (N·m, motor side; NaN stays NaN, ±inf clips, as
    np.minimum then np.maximum do) and, when every entry is finite, ctrl[actuators] = tau.
    Returns the first motor whose command is not finite, or -1."""
    bad = -1
    for i in range(tau.shape[0]):
        v = motor_torque[i]
        if v > limit:
            v = limit
        if v < -limit:
            v = -limit
        tau[i] = v
        if bad < 0 and not math.isfinite(v):
            bad = i
    if bad < 0:
        for i in range(tau.shape[0]):
            ctrl[actuators[i]] = tau[i]
    return bad


@njit(cache=True)
def _read_state(
    qpos: npt.NDArray[np.float64],
    qvel: npt.NDArray[np.float64],
    motor_qpos: npt.NDArray[np.intp],
    motor_dof: npt.NDArray[np.intp],
    load_qpos: int,
    load_dof: int,
    gear_ratio: float,
    applied: npt.NDArray[np.float64],
    out: npt.NDArray[np.float64],
) -> tuple[float, float]:
    """The per-motor ground truth of :meth:`TwinPlant.state` in one call: ``out`` (4, 4) rows
    motor angles (rad), motor velocities (rad/s), z_i = φ_i/n − θ_m (rad, load side) and the
    applied torques (N·m); returns (load angle rad, load velocity rad/s). The same float
    operations as the numpy form (φ/n, then − θ_m), so the values are bit-identical."""
    load_angle = qpos[load_qpos]
    for i in range(motor_qpos.shape[0]):
        angle = qpos[motor_qpos[i]]
        out[0, i] = angle
        out[1, i] = qvel[motor_dof[i]]
        out[2, i] = angle / gear_ratio - load_angle
        out[3, i] = applied[i]
    return load_angle, qvel[load_dof]


class PeriodBlock(NamedTuple):
    """What :meth:`TwinPlant.period_block` hands a caller running many compiled periods at once:
    the period's ``config``/``work`` arrays (plant/period.py), geom → pinion index (-1 for
    none), the index k of the next period (it starts at t_k = k·T) and the penetration of the
    last one, m."""

    config: npt.NDArray[np.int64]
    work: npt.NDArray[np.float64]
    geom_pinion: npt.NDArray[np.intp]
    next_period: int
    penetration: float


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
        (ours: a stable mesh stays well below it at the torque limit, as tests/test_twin.py
        checks under a reversing drive; teeth passing through each other go far deeper).
    adaptive_substeps : bool, optional
        Long steps where no tooth can strike (:mod:`mms_twin.plant.substep`; Python period).
    compiled_period : bool, optional
        Run each period as one compiled call when this MuJoCo allows it (default); False keeps
        the Python period (same bits, slower). :attr:`compiled_period` says which is used.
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
        adaptive_substeps: bool = False,
        compiled_period: bool = True,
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
        m, d = self._model, self._data
        # Ids resolved once, by name.
        self._load_qpos = int(m.jnt_qposadr[m.joint(LOAD_NAME).id])
        self._load_dof = int(m.jnt_dofadr[m.joint(LOAD_NAME).id])
        motor_joints = [m.joint(n).id for n in MOTOR_NAMES]
        self._motor_qpos = np.array([m.jnt_qposadr[j] for j in motor_joints], dtype=np.intp)
        self._motor_dof = np.array([m.jnt_dofadr[j] for j in motor_joints], dtype=np.intp)
        self._actuators = np.array([m.actuator(n).id for n in MOTOR_NAMES], dtype=np.intp)
        # geom -> pinion index (0..3), -1 for load/visual geoms.
        body_to_pinion = {m.body(b).id: i for i, b in enumerate(PINION_BODIES)}
        self._geom_pinion = np.array(
            [body_to_pinion.get(int(b), -1) for b in m.geom_bodyid], dtype=np.intp
        )
        # Views into MjData, made once (MjData never reallocates its arrays).
        self._qpos, self._qvel = d.qpos, d.qvel
        self._nv = int(m.nv)
        self._qfrc, self._ctrl = d.qfrc_applied, d.ctrl
        self._warning_count = d.warning.number

        # Friction: channels motor1..motor4 (motor side), load; checked for explicit stability
        # on the bare inertias now rather than at the first step.
        for side, spec, inertia in (
            ("friction_motor", friction_motor, geometry.motor_inertia),
            ("friction_load", friction_load, geometry.load_inertia),
        ):
            limit = explicit_timestep_limit(spec, inertia)
            if self.physics_timestep > limit:
                raise ValueError(
                    f"plant.{side}: friction timestep must be <= {limit:.3g} s for explicit "
                    f"stability (dt·(Ts/v_eps + b)/J < 1), got {self.physics_timestep}"
                )
        self._friction_params = np.stack([pack(friction_motor)] * N_MOTORS + [pack(friction_load)])
        self._friction_dofs = np.append(self._motor_dof, self._load_dof).astype(np.intp)
        self._friction_on = friction_motor.model != "none" or friction_load.model != "none"
        self._bristle = np.zeros(N_MOTORS + 1)
        self._drive = np.zeros(N_MOTORS + 1)  # held generalised forces, same channel order
        self._disturbance = Disturbance(disturbance)
        self._encoders = Encoders(sensors, control_period)
        self._init_long_steps(adaptive_substeps, friction_motor, friction_load)

        self._period_index = 0
        self._applied = np.zeros(N_MOTORS)
        self._penetration = 0.0
        self._warnings0: list[int] = self._warning_count.tolist()
        self._reset_done = False
        self._drawn: tuple | None = None  # draw_periods' count and generator states
        self._init_compiled_period(compiled_period)
        # Tooth pairs proven apart skip MuJoCo's narrow phase (plant/pretest.py, the same bits);
        # a pair of teeth is collided as two polygons instead of by GJK/EPA on their hulls
        # (plant/narrow.py, the same contacts to ~1e-16 m). build_model installed both already;
        # asked again here for the reasons.
        pretest_reason, narrow_reason, _ = install_collision_hooks()
        self.proxy_reason = proxy_reason(geometry)  # build_model's rule
        """Why each tooth of the model is a geom ("" when each gear is one proxy, plant/proxy.py)."""
        self.pretest_reason = pretest_reason
        """Why MuJoCo's narrow phase runs without the tooth-pair pre-test ("" when it runs with)."""
        self.narrow_reason = narrow_reason
        """Why tooth pairs go through MuJoCo's own narrow phase ("" when through plant/narrow.py)."""
        self._warm_up()

    def _init_compiled_period(self, wanted: bool) -> None:
        """The compiled period (plant/period.py) where it can be used: asked for, no adaptive
        substeps, MuJoCo's C API found and its struct layout verified on this data
        (plant/_capi.py). Otherwise the period stays in Python, and
        :attr:`compiled_period_reason` says why."""
        self._period_config: npt.NDArray[np.int64] | None = None
        if not wanted:
            self.compiled_period_reason = "not asked for (compiled_period=False)"
            return
        if self._rule is not None:
            self.compiled_period_reason = "adaptive substeps step in Python"
            return
        from mms_twin.plant import _capi, period

        api = _capi.capi()
        reason = api if isinstance(api, str) else _capi.verify(api, self._model, self._data)
        if reason is not None:
            self.compiled_period_reason = reason
            return
        self.compiled_period_reason = ""
        m, P = self._model, period
        config = P.period_config(
            api, model_address=m._address, data_address=self._data._address,
            n_substeps=self.n_substeps,
        )  # fmt: skip
        n_warnings = len(self._warnings0)
        if n_warnings > P.MAX_WARNINGS:
            self.compiled_period_reason = f"{n_warnings} MuJoCo warning counters, room for {P.MAX_WARNINGS}"
            return
        motor_noise, load_noise = self._encoders.noisy
        config[P.NWARNING], config[P.NQ], config[P.NV] = n_warnings, m.nq, m.nv
        config[P.FRICTION_ON] = self._friction_on
        config[P.MOTOR_NOISE], config[P.LOAD_NOISE] = motor_noise, load_noise
        config[P.LOAD_QPOS], config[P.LOAD_DOF] = self._load_qpos, self._load_dof
        config[P.ACTUATORS:P.ACTUATORS + N_MOTORS] = self._actuators
        config[P.MOTOR_QPOS:P.MOTOR_QPOS + N_MOTORS] = self._motor_qpos
        config[P.MOTOR_DOF:P.MOTOR_DOF + N_MOTORS] = self._motor_dof
        config[P.FRICTION_DOFS:P.FRICTION_DOFS + N_MOTORS + 1] = self._friction_dofs
        config[P.CONTACT_ROWS:P.CONTACT_ROWS + 3] = _CONTACT_ROWS
        work = np.zeros(P.WORK_LENGTH)
        work[P.LIMIT], work[P.DT], work[P.GEAR_RATIO] = self.torque_limit, self.physics_timestep, self.gear_ratio
        work[P.PENETRATION_LIMIT] = self.penetration_limit
        work[P.SCALES:P.SCALES + 6] = self._encoders.scales
        work[P.PARAMS:] = self._friction_params.ravel()
        # The held forces, LuGre states and applied torques live in the work array (views).
        self._drive = work[P.DRIVE:P.DRIVE + N_MOTORS + 1]
        self._bristle = work[P.BRISTLE:P.BRISTLE + N_MOTORS + 1]
        self._applied = work[P.APPLIED:P.APPLIED + N_MOTORS]
        self._encoders.keep_counts_in(work[P.COUNTS:P.COUNTS + N_MOTORS + 1])
        self._noise = work[P.NOISE:P.NOISE + N_MOTORS + 1]
        self._encoders_noisy = motor_noise or load_noise
        self._period_config, self._period_work, self._period = config, work, P
        self._arena_guard = ARENA_GUARD * m.narena
        config[P.ARENA_GUARD] = math.floor(self._arena_guard)  # maxuse > x <=> maxuse > floor(x)
        self._set_warnings0()

    def _leave_compiled_period(self) -> None:
        """Go on in Python (same arrays, same bits) once MuJoCo's arena is filling: a fatal
        MuJoCo error (``mju_error``, e.g. the arena exhausted by contacts) reaches Python as
        ``mujoco.FatalError`` only through the bindings; from compiled code it would end the
        process (plant/_capi.py)."""
        used = self._data.maxuse_arena / self._model.narena
        self._period_config = None
        self.compiled_period_reason = (
            f"left at t = {self.time:.6g} s: MuJoCo's arena {used:.0%} used (more than "
            f"{ARENA_GUARD:.0%}), and a fatal MuJoCo error must reach Python"
        )

    def __copy__(self) -> TwinPlant:
        raise TypeError("a TwinPlant cannot be copied (its views and the compiled period's "
                        "addresses belong to its own MjData): build another one")

    def __deepcopy__(self, memo: dict[int, object]) -> TwinPlant:
        return self.__copy__()

    @property
    def compiled_period(self) -> bool:
        """Whether :meth:`step` runs as one compiled call (plant/period.py); if not,
        :attr:`compiled_period_reason` says why."""
        return self._period_config is not None

    def _init_long_steps(self, adaptive: bool, friction_motor: FrictionSpec,
                         friction_load: FrictionSpec) -> None:
        """Long steps (plant/substep.py) only where they exist: asked for, two or more substeps
        per period, long-step contact settings for this geometry, and friction stable at 2·dt."""
        g, long_dt = self.geometry, 2.0 * self.physics_timestep
        self.long_steps = 0  # long steps taken since reset (a diagnostic)
        stable = (explicit_timestep_limit(friction_motor, g.motor_inertia) >= long_dt
                  and explicit_timestep_limit(friction_load, g.load_inertia) >= long_dt)
        contact = long_step_contact(g) if adaptive else None
        usable = contact is not None and self.n_substeps >= 2 and stable
        self._rule = long_step_rule(g, torque_limit=self.torque_limit) if usable else None
        self._stepper = LongStepper(self._model, self._data, contact) if usable else None

    def _warm_up(self) -> None:
        """Call the compiled kernels of the path taken once on the live arrays (exact runtime
        types), so loading them from numba's cache is paid here, at build time, not inside the
        first control period of a timed run; the other path's kernels are neither compiled nor
        loaded. Leaves the state dirty; :meth:`reset` cleans it."""
        if self._period_config is not None:
            # A non-finite command returns before stepping: the kernel is loaded, nothing moves.
            self._period.run_period(self._period_config, self._period_work,
                                    np.full(N_MOTORS, np.nan), np.empty((2, N_MOTORS)))
            self.state()
            self._applied[:] = 0.0
            return
        _apply_friction(
            self._friction_params, self._qvel, self._qfrc, self._friction_dofs, self._drive,
            self._bristle, self.physics_timestep,
        )  # fmt: skip
        # MuJoCo's contact.geom is a strided view (numba layout "A"); an empty one may be
        # contiguous: warm both (no rows, so no geom is read).
        self._mesh_kernel(np.zeros(N_MOTORS), geom=np.zeros((0, 2), dtype=np.int32))
        strided = np.zeros((2, 4), dtype=np.int32)[:, :2]
        self._mesh_kernel(np.zeros(N_MOTORS), geom=strided)
        self._encoders.warm_up()
        self.state()
        _command(np.zeros(N_MOTORS), self.torque_limit, self._applied, self._ctrl, self._actuators)
        self._bristle[:] = 0.0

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
        return self._qpos[self._motor_qpos]  # fancy indexing: already a copy

    def load_angle(self) -> float:
        """True load angle, rad."""
        return float(self._qpos[self._load_qpos])

    def qpos_named(self) -> dict[str, float]:
        """Joint angles by joint name (``load``, ``motor1..motor4``), rad."""
        q = self._data.qpos
        out = {LOAD_NAME: float(q[self._load_qpos])}
        out.update({n: float(q[a]) for n, a in zip(MOTOR_NAMES, self._motor_qpos, strict=True)})
        return out

    # ------------------------------------------------------------------ Plant protocol
    def reset(self, rng: np.random.Generator) -> Measurement:
        """All joints at zero (every pinion mid-gap), at rest; disturbance phases and sensor
        noise from independent children of ``rng``, spawned in the order the lumped plant
        spawns them (disturbance, then sensors), so both plants reset with the same seed see
        the same disturbance and noise realisations."""
        disturbance_rng, sensor_rng = rng.spawn(2)
        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        self._period_index = 0
        self.long_steps = 0
        self._applied[:] = 0.0
        self._penetration = 0.0
        self._set_warnings0()
        self._bristle[:] = 0.0
        self._disturbance.reset(disturbance_rng)
        self._reset_done = True
        return self._encoders.reset(
            sensor_rng, time=0.0, motor_angles=self.motor_angles(), load_angle=self.load_angle()
        )

    def set_state(
        self,
        *,
        load_angle: float,
        motor_angles: npt.NDArray[np.float64],
        load_velocity: float = 0.0,
        motor_velocities: npt.NDArray[np.float64] | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        """Put the train in a given state at t = 0 (replaying a log from a measured state).

        Angles rad (motor side for the motors), velocities rad/s; LuGre bristles relaxed, the
        disturbance and the encoders reset from ``rng`` (default: a fixed seed). A caller that
        replays a log compares the true angles (:meth:`motor_angles`, :meth:`load_angle`).
        """
        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        self._qpos[self._load_qpos] = load_angle
        self._qpos[self._motor_qpos] = np.asarray(motor_angles, dtype=np.float64)
        self._qvel[self._load_dof] = load_velocity
        if motor_velocities is not None:
            self._qvel[self._motor_dof] = np.asarray(motor_velocities, dtype=np.float64)
        mujoco.mj_forward(m, d)
        self._period_index = 0
        self.long_steps = 0
        self._applied[:] = 0.0
        self._penetration = 0.0
        self._set_warnings0()
        self._bristle[:] = 0.0
        disturbance_rng, sensor_rng = (np.random.default_rng(0) if rng is None else rng).spawn(2)
        self._disturbance.reset(disturbance_rng)
        self._encoders.reset(
            sensor_rng, time=0.0, motor_angles=self.motor_angles(), load_angle=self.load_angle()
        )
        self._reset_done = True

    def _set_warnings0(self) -> None:
        """The warning counts a new warning is counted against (divergence guard)."""
        self._warnings0 = self._warning_count.tolist()
        if self._period_config is not None:
            at = self._period.WARNINGS0
            self._period_config[at:at + len(self._warnings0)] = self._warnings0

    def step(
        self, motor_torque: npt.NDArray[np.float64], *, extra_load_torque: float = 0.0
    ) -> Measurement:
        """Advance one control period under ``motor_torque`` (shape (4,), N·m, motor side)."""
        if not self._reset_done:
            raise RuntimeError("TwinPlant.reset(rng) must be called before step()")
        m, d = self._model, self._data
        tau = self._applied
        if type(motor_torque) is not np.ndarray or motor_torque.dtype != np.float64:
            motor_torque = np.asarray(motor_torque, dtype=np.float64)
        if motor_torque.shape != tau.shape:
            raise ValueError(f"motor_torque must have shape {tau.shape}, got {motor_torque.shape}")
        if self._period_config is not None:
            return self._compiled_step(motor_torque, extra_load_torque)
        bad_motor = _command(motor_torque, self.torque_limit, tau, self._ctrl, self._actuators)
        if bad_motor >= 0:
            bad = MOTOR_NAMES[bad_motor]
            t = self.time
            raise PlantDivergedError(
                f"non-finite torque command for {bad} at t = {t:.6g} s", time=t, where=f"{bad} command"
            )
        load_dist, motor_dist = self._disturbance.torques(self._period_index * self.control_period)
        drive = self._drive
        drive[:N_MOTORS] = motor_dist
        drive[N_MOTORS] = load_dist + float(extra_load_torque)
        qfrc, qvel = self._qfrc, self._qvel
        dofs = self._friction_dofs
        if not self._friction_on:
            qfrc[dofs] = drive
        params, bristle, dt = self._friction_params, self._bristle, self.physics_timestep
        deepest = 0.0
        friction_on, mj_step = self._friction_on, mujoco.mj_step
        # Fixed substeps; with adaptive_substeps some pairs become one long step (below).
        for _ in range(self.n_substeps if self._rule is None else 0):
            if friction_on:
                _apply_friction(params, qvel, qfrc, dofs, drive, bristle, dt)
            mj_step(m, d)
            if d.ncon:
                # A handful of contacts: a list's min beats ndarray.min's overhead.
                depth = -min(d.contact.dist.tolist())
                if depth > deepest:
                    deepest = depth
        if self._rule is not None:
            deepest = self._adaptive_substeps()
        self._period_index += 1
        self._penetration = deepest
        self._check(deepest)
        qpos = self._qpos
        return self._encoders.read(
            time=self._period_index * self.control_period,
            motor_angles=qpos[self._motor_qpos],  # fancy indexing: a copy
            load_angle=float(qpos[self._load_qpos]),
        )

    def _compiled_step(self, motor_torque: npt.NDArray[np.float64], extra_load_torque: float) -> Measurement:
        """:meth:`step` as one compiled call (plant/period.py): the same operations, the same
        bits. The disturbance and the encoder noise are drawn before the command is checked
        (the Python path checks first), which differs only in a period that raises."""
        load_dist, motor_dist = self._disturbance.torques(self._period_index * self.control_period)
        drive = self._drive
        drive[:N_MOTORS] = motor_dist
        drive[N_MOTORS] = load_dist + float(extra_load_torque)
        if self._encoders_noisy:
            self._encoders.draw_noise(self._noise)
        period, work = self._period, self._period_work
        reading = np.empty((2, N_MOTORS))  # the measurement's two arrays, one allocation
        status, deepest, load_reading, load_velocity = period.run_period(
            self._period_config, work, motor_torque, reading
        )
        self._after_compiled_period(status, deepest)
        if self._data.maxuse_arena > self._arena_guard:
            self._leave_compiled_period()
        return Measurement(
            time=self._period_index * self.control_period,
            motor_angles=reading[0],
            motor_velocities=reading[1],
            load_angle=load_reading,
            load_velocity=load_velocity,
        )

    def _after_compiled_period(self, status: int, deepest: float) -> None:
        """The bookkeeping of one compiled period that returned ``status`` (plant/period.py),
        and the :class:`PlantDivergedError` of the Python path if it failed."""
        period = self._period
        if status == period.BAD_COMMAND:
            bad = MOTOR_NAMES[int(self._period_work[period.BAD])]
            t = self.time
            raise PlantDivergedError(
                f"non-finite torque command for {bad} at t = {t:.6g} s", time=t, where=f"{bad} command"
            )
        self._period_index += 1
        self._penetration = deepest
        if status:
            self._check(deepest)  # raises with the message of the Python path
            raise RuntimeError(f"compiled period status {status}, but the divergence check passed")

    # ------------------------------------------------------------------ periods in blocks
    def period_block(self) -> PeriodBlock | None:
        """The compiled period's arrays for a caller that runs many periods in one compiled
        call (run/fused.py), or None when :attr:`compiled_period` is off. The caller draws each
        block's forces and noise with :meth:`draw_periods` and hands back what happened with
        :meth:`end_periods`; between the two it owns the model's data."""
        if self._period_config is None:
            return None
        return PeriodBlock(self._period_config, self._period_work, self._geom_pinion,
                           self._period_index, self._penetration)

    def draw_periods(self, n: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """The next ``n`` periods' held forces and encoder noise, shape (n, 5) each (motors,
        then the load; N·m and rad), drawn as :meth:`step` draws them one period at a time
        with no extra load torque: the disturbance at t_k = k·T from its generator, the noise
        from the sensors' (zeros where a σ is 0). The generators' states before the draw are
        kept, so :meth:`end_periods` can give back the draws of periods that did not run."""
        start = self._period_index
        times = [(start + j) * self.control_period for j in range(n)]
        self._drawn = (n, self._disturbance.snapshot(), self._encoders.snapshot())
        drive = np.empty((n, N_MOTORS + 1))
        load, motor = self._disturbance.block(times)
        drive[:, :N_MOTORS] = motor
        drive[:, N_MOTORS] = load + 0.0  # + extra_load_torque (float 0.0), as step adds it
        noise = np.zeros((n, N_MOTORS + 1))
        if self._encoders_noisy and n:  # no period, no draw (also before the first reset)
            self._encoders.draw_noise_block(noise)
        return drive, noise

    def end_periods(self, done: int, status: int, deepest: float) -> None:
        """After a compiled block: ``done`` periods ran and the last one returned ``status``
        (:data:`~mms_twin.plant.period.OK` if all ran; else the period after the ``done``
        ones failed, with ``deepest`` its penetration, m). Advances the period count, raises
        the :class:`PlantDivergedError` :meth:`step` would have raised, and leaves the compiled
        period when MuJoCo's arena is filling. If fewer periods ran than were drawn, the
        generators are put back where :meth:`step` would have left them."""
        drawn, disturbance_state, encoder_state = self._drawn
        self._drawn = None
        if done < drawn and status == self._period.OK:
            self._disturbance.restore(disturbance_state)
            self._encoders.restore(encoder_state)
            self.draw_periods(done)
            self._drawn = None
        if done:  # work[DEEPEST]: the last period that stepped (a bad command steps nothing)
            self._period_index += done
            self._penetration = float(self._period_work[self._period.DEEPEST])
        if status:
            self._after_compiled_period(status, deepest)
        if self._data.maxuse_arena > self._arena_guard:
            self._leave_compiled_period()

    def _adaptive_substeps(self) -> float:
        """The period's substeps with ``adaptive_substeps``: each pair of them one long step
        where :class:`~mms_twin.plant.substep.LongStepRule` allows it (plant/substep.py), else
        short steps; friction as in :meth:`step`, with the step's dt. Returns the deepest
        penetration, m."""
        m, d, rule = self._model, self._data, self._rule
        params, bristle, dt = self._friction_params, self._bristle, self.physics_timestep
        qfrc, qvel, dofs, drive = self._qfrc, self._qvel, self._friction_dofs, self._drive
        deepest = 0.0
        left = self.n_substeps
        while left:
            long_step = left >= 2 and rule.allows(*gap_state(
                self._qpos, qvel, motor_qpos=self._motor_qpos, motor_dof=self._motor_dof,
                load_qpos=self._load_qpos, load_dof=self._load_dof,
            ))  # fmt: skip
            if self._friction_on:
                _apply_friction(params, qvel, qfrc, dofs, drive, bristle, 2.0 * dt if long_step else dt)
            if long_step:
                self._stepper.step()
                self.long_steps += 1
                left -= 2
            else:
                mujoco.mj_step(m, d)
                left -= 1
            if d.ncon:
                depth = -min(d.contact.dist.tolist())
                if depth > deepest:
                    deepest = depth
        return deepest

    def state(self) -> PlantState:
        """Ground truth now (see :class:`~mms_twin.plant.base.PlantState`); every array new."""
        if self._period_config is not None:
            out = np.empty((5, N_MOTORS))  # one allocation; the rows are the state's arrays
            load_angle, load_velocity = self._period.read_state(
                self._period_config, self._period_work, self._geom_pinion, out
            )
            mesh_torque = out[4]
        else:
            out = np.empty((4, N_MOTORS))
            load_angle, load_velocity = _read_state(
                self._qpos, self._qvel, self._motor_qpos, self._motor_dof, self._load_qpos,
                self._load_dof, self.gear_ratio, self._applied, out,
            )  # fmt: skip
            mesh_torque = self.mesh_torque()
        return PlantState(
            time=self._period_index * self.control_period,
            load_angle=load_angle,
            load_velocity=load_velocity,
            motor_angles=out[0],
            motor_velocities=out[1],
            motor_torque=out[3],
            backlash=out[2],
            mesh_torque=mesh_torque,
            penetration=self._penetration,
        )

    # ------------------------------------------------------------------ contact forces
    def mesh_torque(self) -> npt.NDArray[np.float64]:
        """Torque each pinion's mesh puts on the load about its hinge, N·m, load side, shape (4,).

        T_i = Σ_r J_efc[r, load]·f_efc[r] over the contact rows r of pinion i (the load column of
        the constraint Jacobian is the moment arm of each contact row about the load hinge; ours,
        from MuJoCo's qfrc_constraint = J_efcᵀ·f_efc). Forces of the last MuJoCo step; a new
        array.
        """
        out = np.zeros(N_MOTORS)
        if self._period_config is not None:
            self._period.mesh_torque(self._period_config, self._geom_pinion, out)
        elif self._data.nefc:
            self._mesh_kernel(out)
        return out

    def _mesh_kernel(
        self, out: npt.NDArray[np.float64], geom: npt.NDArray[np.int32] | None = None
    ) -> None:
        d = self._data
        if geom is None:
            geom = d.contact.geom  # (ncon, 2): one view instead of geom1 and geom2
        if mujoco.mj_isSparse(self._model):  # asked each time: opt.jacobian is a runtime option
            _mesh_torque_sparse(
                d.efc_J, d.efc_J_rownnz, d.efc_J_rowadr, d.efc_J_colind, d.efc_force, d.efc_type,
                d.efc_id, geom, self._geom_pinion, self._load_dof, out,
            )  # fmt: skip
        else:
            _mesh_torque_dense(
                d.efc_J, d.efc_force, d.efc_type, d.efc_id, geom,
                self._geom_pinion, self._nv, self._load_dof, out,
            )  # fmt: skip

    # ------------------------------------------------------------------ divergence guard
    def _check(self, deepest: float) -> None:
        t = self.time
        warnings = self._warning_count.tolist()
        if warnings != self._warnings0:
            pairs = zip(warnings, self._warnings0, strict=True)
            new = [i for i, (n, n0) in enumerate(pairs) if n > n0]
            if new:
                names = ", ".join(mujoco.mjtWarning(i).name for i in new)
                raise PlantDivergedError(
                    f"MuJoCo warning(s) {names} at t = {t:.6g} s", time=t, where="mujoco"
                )
        # A sum is finite only if every term is (NaN and inf propagate); five floats each.
        if not math.isfinite(sum(self._qpos.tolist()) + sum(self._qvel.tolist())):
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
