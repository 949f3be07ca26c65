"""The twin's control period as one compiled call: command, substeps, divergence check.

:class:`~mms_twin.plant.twin.TwinPlant` takes this path when MuJoCo's C API is usable from
compiled code and its struct layout verified (:mod:`mms_twin.plant._capi`), and without
``adaptive_substeps``; otherwise it steps in Python. Both paths do the same float operations in
the same order, so they give the same bits (tests/test_capi.py)::

    tau = clip(motor_torque, ±limit); ctrl[actuators] = tau             (N·m, motor side)
    for each of n_substeps:
        qfrc_applied[dof_c] = drive_c - T_f,c(qvel[dof_c])               (plant/twin.py docstring)
        mj_step(m, d)
        deepest = max(deepest, -min_i contact[i].dist)                   (m, penetration)
    check: new MuJoCo warnings, non-finite qpos/qvel

``config`` is an int64 array of the addresses and offsets (:func:`period_config`); they are
read at call time, so the machine code in numba's cache holds no address of this process.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from mms_twin._jit import njit
from mms_twin.plant._capi import CApi, call_int_p, call_void_pp, load_f64, load_i32, load_ptr
from mms_twin.plant.friction import friction_kernel

# Positions in the config array (period_config).
_STEP, _IS_SPARSE, _MODEL, _DATA, _NSUB, _NCON, _CONTACT, _CONTACT_SIZE, _DIST = range(9)
_GEOM, _NEFC, _EFC_TYPE, _EFC_ID, _EFC_J, _EFC_FORCE, _ROWNNZ, _ROWADR, _COLIND = range(9, 18)
_CONFIG_LENGTH = 18

OK, BAD_COMMAND, NEW_WARNING, NOT_FINITE = 0, 1, 2, 3
"""Status codes of :func:`run_period`."""


def period_config(api: CApi, *, model_address: int, data_address: int, n_substeps: int) -> npt.NDArray[np.int64]:
    """The int64 config array of :func:`run_period` and :func:`mesh_torque` for one model/data
    pair in this process (addresses are valid in this process only)."""
    lay = api.layout
    config = np.zeros(_CONFIG_LENGTH, dtype=np.int64)
    config[_STEP], config[_IS_SPARSE] = api.mj_step, api.mj_isSparse
    config[_MODEL], config[_DATA], config[_NSUB] = model_address, data_address, n_substeps
    config[_NCON], config[_CONTACT] = lay.ncon, lay.contact
    config[_CONTACT_SIZE], config[_DIST], config[_GEOM] = lay.contact_size, lay.contact_dist, lay.contact_geom
    config[_NEFC], config[_EFC_TYPE], config[_EFC_ID] = lay.nefc, lay.efc_type, lay.efc_id
    config[_EFC_J], config[_EFC_FORCE] = lay.efc_J, lay.efc_force
    config[_ROWNNZ], config[_ROWADR], config[_COLIND] = lay.efc_J_rownnz, lay.efc_J_rowadr, lay.efc_J_colind
    return config


# ------------------------------------------------------------------ helpers for _capi.verify
@njit(cache=True)
def read_pointer(address: int) -> int:
    """The pointer stored at ``address``, as an integer."""
    return load_ptr(address)


@njit(cache=True)
def read_int(address: int) -> int:
    """The int stored at ``address``."""
    return load_i32(address)


@njit(cache=True, nogil=True)
def step_through(function: int, model_address: int, data_address: int, n: int) -> None:
    """``mj_step`` ``n`` times through the function address (``function`` = mj_step)."""
    for _ in range(n):
        call_void_pp(function, model_address, data_address)


@njit(cache=True)
def is_sparse(function: int, model_address: int) -> int:
    """``mj_isSparse(m)`` through the function address."""
    return call_int_p(function, model_address)


# ------------------------------------------------------------------ the period
@njit(cache=True, nogil=True)
def run_period(
    config: npt.NDArray[np.int64],
    motor_torque: npt.NDArray[np.float64],
    limit: float,
    tau: npt.NDArray[np.float64],
    ctrl: npt.NDArray[np.float64],
    actuators: npt.NDArray[np.intp],
    friction_on: bool,
    params: npt.NDArray[np.float64],
    qpos: npt.NDArray[np.float64],
    qvel: npt.NDArray[np.float64],
    qfrc: npt.NDArray[np.float64],
    dofs: npt.NDArray[np.intp],
    drive: npt.NDArray[np.float64],
    bristle: npt.NDArray[np.float64],
    dt: float,
    warnings: npt.NDArray[np.int32],
    warnings0: npt.NDArray[np.int64],
    result: npt.NDArray[np.float64],
) -> int:
    """One control period (module docstring); returns a status code.

    ``tau`` gets the clipped command (N·m, motor side; NaN stays NaN, ±inf clips, as
    :func:`~mms_twin.plant.twin._command`). :data:`BAD_COMMAND`: a command is not finite,
    ``result[1]`` the first such motor, nothing stepped, ``ctrl`` untouched. Otherwise the
    substeps run and ``result[0]`` is the deepest penetration, m (0 without contacts), then
    :data:`NEW_WARNING` if a MuJoCo warning counter (``warnings``, the live
    ``mjData.warning.number``) exceeds ``warnings0``, :data:`NOT_FINITE` if
    sum(qpos) + sum(qvel) is not finite, else :data:`OK`. ``drive`` holds the generalised
    forces motor1..motor4, load (N·m) held over the period, ``bristle`` the LuGre states
    (updated), ``dt`` s the physics step.
    """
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
    if bad >= 0:
        result[1] = bad
        return BAD_COMMAND
    for i in range(tau.shape[0]):
        ctrl[actuators[i]] = tau[i]
    if not friction_on:
        for c in range(dofs.shape[0]):
            qfrc[dofs[c]] = drive[c]
    step, model, data = config[_STEP], config[_MODEL], config[_DATA]
    ncon_at, contact_at = data + config[_NCON], data + config[_CONTACT]
    contact_size, dist = config[_CONTACT_SIZE], config[_DIST]
    deepest = 0.0
    for _ in range(config[_NSUB]):
        if friction_on:
            for c in range(dofs.shape[0]):
                j = dofs[c]
                torque, bristle[c] = friction_kernel(params[c], qvel[j], bristle[c], dt)
                qfrc[j] = drive[c] - torque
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
    result[0] = deepest
    for i in range(warnings.shape[0]):
        if warnings[i] > warnings0[i]:
            return NEW_WARNING
    total = 0.0
    for i in range(qpos.shape[0]):
        total += qpos[i]
    total2 = 0.0
    for i in range(qvel.shape[0]):
        total2 += qvel[i]
    if not math.isfinite(total + total2):
        return NOT_FINITE
    return OK


@njit(cache=True)
def read_state(
    config: npt.NDArray[np.int64],
    qpos: npt.NDArray[np.float64],
    qvel: npt.NDArray[np.float64],
    motor_qpos: npt.NDArray[np.intp],
    motor_dof: npt.NDArray[np.intp],
    load_qpos: int,
    load_dof: int,
    gear_ratio: float,
    applied: npt.NDArray[np.float64],
    contact_rows: npt.NDArray[np.int32],
    geom_pinion: npt.NDArray[np.intp],
    nv: int,
    out: npt.NDArray[np.float64],
) -> tuple[float, float]:
    """:meth:`~mms_twin.plant.twin.TwinPlant.state`'s ground truth in one call: ``out`` (5, 4)
    rows motor angles (rad), motor velocities (rad/s), z_i = φ_i/n − θ_m (rad, load side), the
    applied torques (N·m) and the mesh torques (:func:`mesh_torque`, N·m, load side); returns
    (load angle rad, load velocity rad/s). The operations of plant/twin.py's ``_read_state``."""
    load_angle = qpos[load_qpos]
    for i in range(motor_qpos.shape[0]):
        angle = qpos[motor_qpos[i]]
        out[0, i] = angle
        out[1, i] = qvel[motor_dof[i]]
        out[2, i] = angle / gear_ratio - load_angle
        out[3, i] = applied[i]
    mesh_torque(config, contact_rows, geom_pinion, nv, load_dof, out[4])
    return load_angle, qvel[load_dof]


@njit(cache=True)
def mesh_torque(
    config: npt.NDArray[np.int64],
    contact_rows: npt.NDArray[np.int32],
    geom_pinion: npt.NDArray[np.intp],
    nv: int,
    load_dof: int,
    out: npt.NDArray[np.float64],
) -> None:
    """out[i] = Σ_r J_efc[r, load_dof]·f_efc[r] over the contact rows r of pinion i, N·m, load
    side (:meth:`~mms_twin.plant.twin.TwinPlant.mesh_torque`), read from ``mjData`` through
    the config's offsets; dense or sparse J_efc as ``mj_isSparse`` says now. ``contact_rows``
    the ``mjtConstraint`` codes of contact rows. Same operations in the same order as
    ``_mesh_torque_dense``/``_mesh_torque_sparse`` of plant/twin.py."""
    for i in range(out.shape[0]):
        out[i] = 0.0
    data = config[_DATA]
    nefc = load_i32(data + config[_NEFC])
    if nefc == 0:
        return
    sparse = call_int_p(config[_IS_SPARSE], config[_MODEL]) != 0
    efc_type = load_ptr(data + config[_EFC_TYPE])
    efc_id = load_ptr(data + config[_EFC_ID])
    efc_j = load_ptr(data + config[_EFC_J])
    efc_force = load_ptr(data + config[_EFC_FORCE])
    geom_at = load_ptr(data + config[_CONTACT]) + config[_GEOM]
    contact_size = config[_CONTACT_SIZE]
    rownnz = load_ptr(data + config[_ROWNNZ])
    rowadr = load_ptr(data + config[_ROWADR])
    colind = load_ptr(data + config[_COLIND])
    for r in range(nefc):
        t = load_i32(efc_type + 4 * r)
        if t != contact_rows[0] and t != contact_rows[1] and t != contact_rows[2]:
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
