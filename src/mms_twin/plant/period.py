"""The twin's control period as one compiled call: command, substeps, check, encoder reading.

:class:`~mms_twin.plant.twin.TwinPlant` takes this path when MuJoCo's C API is usable from
compiled code and its struct layout verified (:mod:`mms_twin.plant._capi`), and without
``adaptive_substeps``; otherwise it steps in Python. Both paths do the same float operations in
the same order, so they give the same bits (tests/test_capi.py)::

    tau = clip(motor_torque, ±limit); ctrl[actuators] = tau             (N·m, motor side)
    for each of n_substeps:
        qfrc_applied[dof_c] = drive_c - T_f,c(qvel[dof_c])               (plant/twin.py docstring)
        mj_step(m, d)
        deepest = max(deepest, -min_i contact[i].dist)                   (m, penetration)
    check: new MuJoCo warnings, non-finite qpos/qvel, deepest > penetration_limit
    reading: the encoders of plant/sensors.py on the true angles (+ the period's noise)

and :func:`read_state` is :meth:`~mms_twin.plant.twin.TwinPlant.state`'s ground truth with the
mesh torques (docs/plant.md, "The closed loop against bare physics").

Everything the period reads or writes is reached through two arrays, so a call unboxes four
arguments instead of eighteen: ``config`` (int64: the C API's addresses and ``mjData`` offsets,
:func:`period_config`, and the plant's indices and flags) and ``work`` (float64: limits, held
forces, LuGre states, applied torques, encoder scales and counts, friction parameters). MuJoCo's
arrays (``qpos``, ``qvel``, ``ctrl``, ``qfrc_applied``, the warning counters, contacts, ``efc_*``)
are read through the pointers in ``mjData`` at call time, so the machine code in numba's cache
holds no address of this process.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from mms_twin._jit import njit
from mms_twin.interface import N_MOTORS
from mms_twin.plant._capi import CApi, call_int_p, call_void_pp, load_f64, load_i32, load_ptr, store_f64
from mms_twin.plant.friction import N_PACKED, friction_kernel
from mms_twin.plant.sensors import _encode

N_FRICTION = N_MOTORS + 1
"""Friction channels: motor1..motor4, then the load."""
MAX_WARNINGS = 16
"""Room for ``mjNWARNING`` counters in the config (7 in MuJoCo 4.1)."""

# Slots of the int64 config array (period_config): addresses, offsets, indices, flags.
(STEP, IS_SPARSE, MODEL, DATA, NSUB, NCON, CONTACT, CONTACT_SIZE, DIST, GEOM, NEFC, EFC_TYPE,
 EFC_ID, EFC_J, EFC_FORCE, ROWNNZ, ROWADR, COLIND, QPOS, QVEL, CTRL, QFRC, WARNING,
 WARNING_STRIDE, NWARNING, NQ, NV, FRICTION_ON, MOTOR_NOISE, LOAD_NOISE, LOAD_QPOS,
 LOAD_DOF) = range(32)  # fmt: skip
ACTUATORS = 32  # N_MOTORS actuator ids
MOTOR_QPOS = ACTUATORS + N_MOTORS  # N_MOTORS qpos addresses
MOTOR_DOF = MOTOR_QPOS + N_MOTORS  # N_MOTORS dof addresses
FRICTION_DOFS = MOTOR_DOF + N_MOTORS  # N_FRICTION dof addresses
WARNINGS0 = FRICTION_DOFS + N_FRICTION  # MAX_WARNINGS counts a new warning is counted against
CONTACT_ROWS = WARNINGS0 + MAX_WARNINGS  # the 3 mjtConstraint codes of contact rows
MAXUSE_ARENA = CONTACT_ROWS + 3  # mjData offset of maxuse_arena (size_t)
ARENA_GUARD = MAXUSE_ARENA + 1  # bytes of arena use that send the run back to the bindings
CONFIG_LENGTH = ARENA_GUARD + 1

# Slots of the float64 work array: numbers, held forces and states the period reads and writes.
LIMIT, DT, GEAR_RATIO, PENETRATION_LIMIT, DEEPEST, BAD = range(6)
DRIVE = 8  # N_FRICTION held generalised forces, N·m
BRISTLE = DRIVE + N_FRICTION  # N_FRICTION LuGre states
APPLIED = BRISTLE + N_FRICTION  # N_MOTORS applied (clipped) motor torques, N·m
SCALES = APPLIED + N_MOTORS  # 6: the encoders' scales (sensors.Encoders.scales)
COUNTS = SCALES + 6  # N_FRICTION: the encoders' last counts, motors then load
NOISE = COUNTS + N_FRICTION  # N_FRICTION: this period's encoder noise, rad
ANGLES = NOISE + N_FRICTION  # N_MOTORS: scratch, the noisy motor angles
PARAMS = ANGLES + N_MOTORS  # N_FRICTION x N_PACKED friction parameters (friction.pack)
WORK_LENGTH = PARAMS + N_FRICTION * N_PACKED

OK, BAD_COMMAND, NEW_WARNING, NOT_FINITE, TOO_DEEP = 0, 1, 2, 3, 4
"""Status codes of :func:`run_period`."""


def period_config(api: CApi, *, model_address: int, data_address: int, n_substeps: int) -> npt.NDArray[np.int64]:
    """The int64 config array with the C API's addresses and offsets for one model/data pair
    in this process (addresses are valid in this process only); the twin fills in the indices
    and flags (slots above)."""
    lay = api.layout
    config = np.zeros(CONFIG_LENGTH, dtype=np.int64)
    config[STEP], config[IS_SPARSE] = api.mj_step, api.mj_isSparse
    config[MODEL], config[DATA], config[NSUB] = model_address, data_address, n_substeps
    config[NCON], config[CONTACT] = lay.ncon, lay.contact
    config[CONTACT_SIZE], config[DIST], config[GEOM] = lay.contact_size, lay.contact_dist, lay.contact_geom
    config[NEFC], config[EFC_TYPE], config[EFC_ID] = lay.nefc, lay.efc_type, lay.efc_id
    config[EFC_J], config[EFC_FORCE] = lay.efc_J, lay.efc_force
    config[ROWNNZ], config[ROWADR], config[COLIND] = lay.efc_J_rownnz, lay.efc_J_rowadr, lay.efc_J_colind
    config[QPOS], config[QVEL], config[CTRL], config[QFRC] = lay.qpos, lay.qvel, lay.ctrl, lay.qfrc_applied
    config[WARNING], config[WARNING_STRIDE] = lay.warning_number, lay.warning_size
    config[MAXUSE_ARENA] = lay.maxuse_arena
    return config


@njit(cache=True)
def arena_passed(config: npt.NDArray[np.int64]) -> bool:
    """Whether MuJoCo's arena use (``maxuse_arena``) is beyond ``config[ARENA_GUARD]`` bytes:
    the compiled path must hand the run back to the bindings (plant/twin.py ``ARENA_GUARD``)."""
    return load_ptr(config[DATA] + config[MAXUSE_ARENA]) > config[ARENA_GUARD]


# ------------------------------------------------------------------ the period
@njit(cache=True, nogil=True)
def run_period(
    config: npt.NDArray[np.int64],
    work: npt.NDArray[np.float64],
    motor_torque: npt.NDArray[np.float64],
    reading: npt.NDArray[np.float64],
) -> tuple[int, float, float, float]:
    """One control period (module docstring) and the encoder reading after it: (status, deepest
    penetration m, load reading rad, load reading rad/s).

    ``config``/``work`` are laid out as the slots above say. ``work[APPLIED:]`` gets the
    clipped command (N·m, motor side; NaN stays NaN, ±inf clips, as plant/twin.py's
    ``_command``). :data:`BAD_COMMAND`: a command is not finite, ``work[BAD]`` the first such
    motor, nothing stepped, ``ctrl`` untouched. Otherwise the substeps run (the deepest
    penetration, m, 0 without contacts, is returned and kept in ``work[DEEPEST]``), then
    :data:`NEW_WARNING` if a MuJoCo warning counter exceeds its count in ``config[WARNINGS0:]``,
    :data:`NOT_FINITE` if sum(qpos) + sum(qvel) is not finite, :data:`TOO_DEEP` if the
    penetration is beyond ``work[PENETRATION_LIMIT]``, else :data:`OK` and the encoders are
    read as ``sensors._encode`` reads them (the true angles plus ``work[NOISE:]`` where
    ``config[MOTOR_NOISE]``/``config[LOAD_NOISE]`` say so): ``reading`` (2, 4) the motor angles
    and velocities (the load's are returned).
    """
    limit = work[LIMIT]
    bad = -1
    for i in range(N_MOTORS):
        v = motor_torque[i]
        if v > limit:
            v = limit
        if v < -limit:
            v = -limit
        work[APPLIED + i] = v
        if bad < 0 and not math.isfinite(v):
            bad = i
    if bad >= 0:
        work[BAD] = bad
        return BAD_COMMAND, 0.0, 0.0, 0.0
    step, model, data = config[STEP], config[MODEL], config[DATA]
    qpos, qvel = load_ptr(data + config[QPOS]), load_ptr(data + config[QVEL])
    ctrl, qfrc = load_ptr(data + config[CTRL]), load_ptr(data + config[QFRC])
    for i in range(N_MOTORS):
        store_f64(ctrl + 8 * config[ACTUATORS + i], work[APPLIED + i])
    friction_on = config[FRICTION_ON] != 0
    if not friction_on:
        for c in range(N_FRICTION):
            store_f64(qfrc + 8 * config[FRICTION_DOFS + c], work[DRIVE + c])
    ncon_at, contact_at = data + config[NCON], data + config[CONTACT]
    contact_size, dist = config[CONTACT_SIZE], config[DIST]
    dt = work[DT]
    deepest = 0.0
    for _ in range(config[NSUB]):
        if friction_on:
            for c in range(N_FRICTION):
                j = config[FRICTION_DOFS + c]
                p = work[PARAMS + N_PACKED * c:PARAMS + N_PACKED * (c + 1)]
                torque, work[BRISTLE + c] = friction_kernel(p, load_f64(qvel + 8 * j), work[BRISTLE + c], dt)
                store_f64(qfrc + 8 * j, work[DRIVE + c] - torque)
        call_void_pp(step, model, data)
        ncon = load_i32(ncon_at)
        if ncon:
            at = load_ptr(contact_at) + dist
            low = load_f64(at)
            for _k in range(1, ncon):
                at += contact_size
                x = load_f64(at)
                if x < low:
                    low = x
            depth = -low
            if depth > deepest:
                deepest = depth
    work[DEEPEST] = deepest
    warning, stride = data + config[WARNING], config[WARNING_STRIDE]
    for i in range(config[NWARNING]):
        if load_i32(warning + i * stride) > config[WARNINGS0 + i]:
            return NEW_WARNING, deepest, 0.0, 0.0
    total = 0.0
    for i in range(config[NQ]):
        total += load_f64(qpos + 8 * i)
    total_velocity = 0.0
    for i in range(config[NV]):
        total_velocity += load_f64(qvel + 8 * i)
    if not math.isfinite(total + total_velocity):
        return NOT_FINITE, deepest, 0.0, 0.0
    if deepest > work[PENETRATION_LIMIT]:
        return TOO_DEEP, deepest, 0.0, 0.0
    angles = work[ANGLES:ANGLES + N_MOTORS]
    for i in range(N_MOTORS):
        angle = load_f64(qpos + 8 * config[MOTOR_QPOS + i])
        if config[MOTOR_NOISE]:
            angle = angle + work[NOISE + i]
        angles[i] = angle
    load_angle = load_f64(qpos + 8 * config[LOAD_QPOS])
    if config[LOAD_NOISE]:
        load_angle = load_angle + work[NOISE + N_MOTORS]
    load_reading, load_velocity = _encode(
        angles, load_angle, work[SCALES:SCALES + 6], work[COUNTS:COUNTS + N_FRICTION], reading
    )
    return OK, deepest, load_reading, load_velocity


@njit(cache=True)
def read_state(
    config: npt.NDArray[np.int64],
    work: npt.NDArray[np.float64],
    geom_pinion: npt.NDArray[np.intp],
    out: npt.NDArray[np.float64],
) -> tuple[float, float]:
    """:meth:`~mms_twin.plant.twin.TwinPlant.state`'s ground truth in one call: ``out`` (5, 4)
    rows motor angles (rad), motor velocities (rad/s), z_i = φ_i/n − θ_m (rad, load side), the
    applied torques (N·m) and the mesh torques (:func:`mesh_torque`, N·m, load side); returns
    (load angle rad, load velocity rad/s). The operations of plant/twin.py's ``_read_state``."""
    data = config[DATA]
    qpos, qvel = load_ptr(data + config[QPOS]), load_ptr(data + config[QVEL])
    gear_ratio = work[GEAR_RATIO]
    load_angle = load_f64(qpos + 8 * config[LOAD_QPOS])
    for i in range(N_MOTORS):
        angle = load_f64(qpos + 8 * config[MOTOR_QPOS + i])
        out[0, i] = angle
        out[1, i] = load_f64(qvel + 8 * config[MOTOR_DOF + i])
        out[2, i] = angle / gear_ratio - load_angle
        out[3, i] = work[APPLIED + i]
    mesh_torque(config, geom_pinion, out[4])
    return load_angle, load_f64(qvel + 8 * config[LOAD_DOF])


@njit(cache=True)
def mesh_torque(
    config: npt.NDArray[np.int64],
    geom_pinion: npt.NDArray[np.intp],
    out: npt.NDArray[np.float64],
) -> None:
    """out[i] = Σ_r J_efc[r, load_dof]·f_efc[r] over the contact rows r of pinion i, N·m, load
    side (:meth:`~mms_twin.plant.twin.TwinPlant.mesh_torque`), read from ``mjData`` through
    the config's offsets; dense or sparse J_efc as ``mj_isSparse`` says now. Same operations
    in the same order as ``_mesh_torque_dense``/``_mesh_torque_sparse`` of plant/twin.py."""
    for i in range(out.shape[0]):
        out[i] = 0.0
    data = config[DATA]
    nefc = load_i32(data + config[NEFC])
    if nefc == 0:
        return
    load_dof, nv = config[LOAD_DOF], config[NV]
    rows0, rows1, rows2 = config[CONTACT_ROWS], config[CONTACT_ROWS + 1], config[CONTACT_ROWS + 2]
    sparse = call_int_p(config[IS_SPARSE], config[MODEL]) != 0
    efc_type = load_ptr(data + config[EFC_TYPE])
    efc_id = load_ptr(data + config[EFC_ID])
    efc_j = load_ptr(data + config[EFC_J])
    efc_force = load_ptr(data + config[EFC_FORCE])
    geom_at = load_ptr(data + config[CONTACT]) + config[GEOM]
    contact_size = config[CONTACT_SIZE]
    rownnz = load_ptr(data + config[ROWNNZ])
    rowadr = load_ptr(data + config[ROWADR])
    colind = load_ptr(data + config[COLIND])
    for r in range(nefc):
        t = load_i32(efc_type + 4 * r)
        if t != rows0 and t != rows1 and t != rows2:
            continue
        c = load_i32(efc_id + 4 * r)
        p = geom_pinion[load_i32(geom_at + c * contact_size)]
        if p < 0:
            p = geom_pinion[load_i32(geom_at + c * contact_size + 4)]
        if p < 0:
            continue
        force = load_f64(efc_force + 8 * r)
        if sparse:
            start = load_i32(rowadr + 4 * r)
            for k in range(start, start + load_i32(rownnz + 4 * r)):
                if load_i32(colind + 4 * k) == load_dof:
                    out[p] += load_f64(efc_j + 8 * k) * force
        else:
            out[p] += load_f64(efc_j + 8 * (r * nv + load_dof)) * force
