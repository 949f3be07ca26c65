"""The generator: contract names, assembly mid-gap, collision filtering, committed file."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from mms_twin import LOAD_NAME, MOTOR_NAMES
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import (
    DEFAULT_MODEL_PATH,
    LOAD_BODY,
    PINION_BODIES,
    build_model,
    to_xml,
)

COMMITTED_MODEL = Path(__file__).resolve().parents[1] / DEFAULT_MODEL_PATH  # the checkout's models/mms4.xml


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_model(GearTrainSpec(), proxies=False)  # every tooth a geom (models/mms4.xml's)


def test_committed_model_is_the_generator_default_output() -> None:
    assert COMMITTED_MODEL.read_text() == to_xml(GearTrainSpec()), (
        "models/mms4.xml is stale: run `mms-twin model export`"
    )


def test_committed_model_loads_plugin_free_with_contract_names() -> None:
    m = mujoco.MjModel.from_xml_path(str(COMMITTED_MODEL))
    assert m.nplugin == 0
    for name in (LOAD_NAME, *MOTOR_NAMES):
        assert m.joint(name).type == mujoco.mjtJoint.mjJNT_HINGE
    for name in MOTOR_NAMES:
        act = m.actuator(name)
        assert act.trntype == mujoco.mjtTrn.mjTRN_JOINT
        assert m.joint(int(act.trnid[0])).name == name
        assert act.gainprm[0] == 1.0 and act.biastype == mujoco.mjtBias.mjBIAS_NONE
    g = GearTrainSpec()
    assert m.numeric("gear_ratio").data[0] == pytest.approx(g.gear_ratio)
    assert m.numeric("backlash").data[0] == pytest.approx(g.backlash_angle)


def test_every_element_is_named(model: mujoco.MjModel) -> None:
    # Body 0 is MuJoCo's implicit world.
    for kind, first, count in (("body", 1, model.nbody), ("geom", 0, model.ngeom),
                               ("joint", 0, model.njnt), ("actuator", 0, model.nu),
                               ("mesh", 0, model.nmesh)):  # fmt: skip
        for i in range(first, count):
            assert getattr(model, kind)(i).name, f"unnamed {kind} {i}"


def test_one_convex_mesh_geom_per_tooth_and_pinions_collide_only_with_the_load(model) -> None:
    g = GearTrainSpec()
    load = model.body(LOAD_BODY).id
    collide = [i for i in range(model.ngeom) if model.geom_contype[i] or model.geom_conaffinity[i]]
    assert len(collide) == g.load_teeth + 4 * g.pinion_teeth
    assert all(model.geom_type[i] == mujoco.mjtGeom.mjGEOM_MESH for i in collide)

    def can_collide(a: int, b: int) -> bool:
        return bool(model.geom_contype[a] & model.geom_conaffinity[b]
                    or model.geom_contype[b] & model.geom_conaffinity[a])  # fmt: skip

    pins = {b: [i for i in collide if model.geom_bodyid[i] == model.body(b).id] for b in PINION_BODIES}
    load_teeth = [i for i in collide if model.geom_bodyid[i] == load]
    assert can_collide(load_teeth[0], pins["pinion1"][0])
    assert not can_collide(pins["pinion1"][0], pins["pinion2"][0])
    assert not can_collide(pins["pinion1"][0], pins["pinion3"][0])


def test_positive_motor_angles_turn_the_load_positively(model) -> None:
    # Axis -z on the motor hinges: both bodies rotate so that the pitch points move together.
    assert np.allclose(model.jnt_axis[model.joint("motor1").id], [0, 0, -1])
    assert np.allclose(model.jnt_axis[model.joint(LOAD_NAME).id], [0, 0, 1])


def _contact_at(model, data, motor: str, z: float) -> bool:
    """Any tooth contact with the load at 0 and pinion ``motor`` at z (load side)."""
    data.qpos[:] = 0.0
    data.qpos[model.jnt_qposadr[model.joint(motor).id]] = z * GearTrainSpec().gear_ratio
    mujoco.mj_forward(model, data)
    return data.ncon > 0


@pytest.mark.parametrize("motor", MOTOR_NAMES)
def test_zero_angles_are_mid_gap(model, motor: str) -> None:
    """z_i = motor_angle/n - load_angle = 0 is the middle of the gap: the flanks are touched at
    z = +e and z = -e with the same e, close to alpha."""
    g = GearTrainSpec()
    data = mujoco.MjData(model)
    assert not _contact_at(model, data, motor, 0.0)
    edges = []
    for sign in (+1.0, -1.0):
        lo, hi = 0.0, 2.0 * g.backlash_half_width
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if _contact_at(model, data, motor, sign * mid) else (mid, hi)
        edges.append(hi)
    assert edges[0] == pytest.approx(edges[1], rel=1e-3)
    assert edges[0] == pytest.approx(g.backlash_half_width, rel=0.2)


def test_geometry_changes_reach_the_model() -> None:
    g = GearTrainSpec(circular_backlash=1.0e-3, load_inertia=2.0, physics_timestep=0.25e-3)
    m = build_model(g, proxies=False)
    assert m.numeric("backlash").data[0] == pytest.approx(g.backlash_angle)
    assert m.opt.timestep == 0.25e-3
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_PGS
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.geom_solref[m.geom("pinion1_tooth00").id][0] == pytest.approx(2 * 0.25e-3)
    data = mujoco.MjData(m)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_forward(m, data)
    mujoco.mj_fullM(m, data, full)
    load = m.jnt_dofadr[m.joint(LOAD_NAME).id]
    motor = m.jnt_dofadr[m.joint("motor1").id]
    assert full[load, load] == pytest.approx(2.0)
    assert full[motor, motor] == pytest.approx(g.motor_inertia)
    assert full[load, motor] == 0.0


def _saved(m: mujoco.MjModel) -> bytes:
    buffer = np.zeros(mujoco.mj_sizeModel(m), dtype=np.uint8)
    mujoco.mj_saveModel(m, None, buffer)
    return buffer.tobytes()


def test_build_model_compiles_once_per_geometry_and_hands_out_copies_of_their_own() -> None:
    from mms_twin.plant import mjcf

    g = GearTrainSpec(circular_backlash=0.7e-3)
    hits = mjcf._compiled.cache_info().hits
    first, second = build_model(g, proxies=False), build_model(g, proxies=False)
    assert mjcf._compiled.cache_info().hits >= hits + 1  # the second came from the cache
    assert first is not second
    # same bits as a fresh compile (with the pre-test polygons written, plant/pretest.py)
    assert _saved(first) == _saved(second) == _saved(mjcf._compiled.__wrapped__(g))
    first.opt.timestep = 1e-3  # a caller's edit stays in its copy
    first.geom_friction[:] = 0.0
    third = build_model(g, proxies=False)
    assert third.opt.timestep == g.physics_timestep and third.geom_friction.any()
    assert _saved(build_model(GearTrainSpec(circular_backlash=0.8e-3), proxies=False)) != _saved(third)


def test_tooth_contacts_stay_above_the_cut_root_of_the_collision_teeth() -> None:
    """The collision teeth leave out the root below the lowest point a mating tip reaches
    (GearTrainSpec.collision_profile); under a reversing drive that turns the load through many
    pitches every contact lies on the kept flanks, well above the cut."""
    from mms_twin.plant.mjcf import LOAD_BODY as load_body

    g = GearTrainSpec()
    m = build_model(g)
    d = mujoco.MjData(m)
    pinion_body = {m.body(b).id: i for i, b in enumerate(PINION_BODIES)}
    lowest = {"load": np.inf, "pinion": np.inf}
    seen = 0
    for k in range(1200):  # 0.6 s: the load turns through several pitches both ways
        d.ctrl[:] = 2.5 if (k // 300) % 2 == 0 else -2.5
        mujoco.mj_step(m, d)
        for c in d.contact[: d.ncon] if d.ncon else []:
            seen += 1
            for geom in (c.geom1, c.geom2):
                body = int(m.geom_bodyid[geom])
                centre = d.xpos[body]
                r = float(np.hypot(*(c.pos[:2] - centre[:2])))
                side = "load" if body == m.body(load_body).id else "pinion"
                assert side == "load" or body in pinion_body
                lowest[side] = min(lowest[side], r)
    assert seen > 100
    for side in ("load", "pinion"):
        cut = g.collision_start_radius(side)
        assert lowest[side] > cut + 0.5 * (g.active_profile_radius(side) - cut), side


def test_baseline_model_is_the_frozen_pre_speed_work_default() -> None:
    from mms_twin.plant.mjcf import baseline_model

    m = baseline_model()
    assert m.opt.timestep == pytest.approx(0.5e-3) and m.opt.iterations == 100
    for name in (LOAD_NAME, *MOTOR_NAMES):
        assert m.joint(name).type == mujoco.mjtJoint.mjJNT_HINGE
        assert name == LOAD_NAME or m.actuator(name).trntype == mujoco.mjtTrn.mjTRN_JOINT
