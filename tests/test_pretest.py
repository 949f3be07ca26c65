"""The tooth-pair pre-test (plant/pretest.py): conservative, the same bits, and only where it applies."""

from __future__ import annotations

import ctypes

import mujoco
import numpy as np
import pytest

from mms_twin.plant import pretest
from mms_twin.plant.mjcf import build_model


@pytest.fixture
def installed():
    """The pre-test installed for the test, and MuJoCo's own rule put back after it."""
    assert pretest.install() == ""
    yield
    pretest.uninstall()


def teeth(model):
    return [g for g in range(model.ngeom) if model.geom_user[g, 0] == pretest.MAGIC]


def pose(data, body):
    x = data.xmat[body]
    return (data.xpos[body, 0], data.xpos[body, 1], x[0], x[1], x[3], x[4])


candidates = pretest.candidate_pairs


def reversing_drive(model, on, periods=8, steps=200):
    """±2.5 N·m on every motor, reversed every ``steps`` steps; the state and contacts after each
    block, with the pre-test installed or not."""
    if on:
        assert pretest.install() == ""
    else:
        pretest.uninstall()
    data = mujoco.MjData(model)
    out = []
    for k in range(periods):
        data.ctrl[:] = 2.5 * (1 if k % 2 == 0 else -1)
        for _ in range(steps):
            mujoco.mj_step(model, data)
        contacts = [(c.geom[0], c.geom[1], c.dist) for c in data.contact[: data.ncon]]
        out.append((data.qpos.copy(), data.qvel.copy(), data.qacc.copy(), contacts))
    return out


def test_the_superset_polygon_holds_every_point_and_hugs_the_hull():
    rng = np.random.default_rng(3)
    for _ in range(50):
        points = rng.normal(size=(60, 2)) * rng.uniform(0.1, 3.0, size=2)
        polygon = pretest.superset_polygon(points)
        row = pretest.polygon_rows(polygon)
        k = int(row[1])
        edges = row[pretest.HEADER : pretest.HEADER + 5 * k].reshape(k, 5)
        inside = points @ edges[:, 2:4].T - edges[:, 4]
        assert np.all(inside < 0), "a point outside the pre-test polygon would make it cull a touching pair"
        # and it is tight: every polygon vertex within a few per cent of the spread of the hull
        hull_reach = np.max(points @ edges[:, 2:4].T, axis=0)
        assert np.all(edges[:, 4] - hull_reach < 0.05 * np.ptp(points, axis=0).max())


@pytest.mark.parametrize("backlash", [0.71e-3, 1.4e-3])
def test_every_tooth_lies_inside_its_polygon(backlash):
    # the polygons are computed once per mesh and moved to each tooth: each must still hold
    # that tooth's own hull (mesh vertices placed by the geom's pose), strictly
    from mms_twin.plant.geometry import GearTrainSpec

    model = build_model(GearTrainSpec(circular_backlash=backlash), proxies=False)
    rotation = np.empty(9)
    for g in teeth(model):
        mesh = model.geom_dataid[g]
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        hull = model.mesh_vert[model.mesh_vertadr[mesh] : model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
        body = hull @ rotation.reshape(3, 3).T + model.geom_pos[g]
        k = int(model.geom_user[g, 1])
        edges = model.geom_user[g, pretest.HEADER : pretest.HEADER + 5 * k].reshape(k, 5)
        assert np.all(body[:, :2] @ edges[:, 2:4].T < edges[:, 4]), f"geom {g}"
    assert len(teeth(model)) == model.ngeom - sum(model.geom_contype == 0)


def test_a_pair_is_only_dropped_when_its_hulls_are_apart():
    model = build_model(proxies=False)
    data = mujoco.MjData(model)
    load, pinion = [g for g in teeth(model) if model.geom_bodyid[g] == 1], [
        g for g in teeth(model) if model.geom_bodyid[g] == 2]
    rng = np.random.default_rng(7)
    fromto = np.zeros(6)
    dropped = kept = 0
    for _ in range(60):
        data.qpos[:] = rng.uniform(-np.pi, np.pi, size=model.nq)
        mujoco.mj_kinematics(model, data)
        for g1, g2 in candidates(model, data):
            if g1 not in load + pinion or g2 not in load + pinion:
                continue
            gap = pretest.separation(model.geom_user[g1], pose(data, model.geom_bodyid[g1]),
                                     model.geom_user[g2], pose(data, model.geom_bodyid[g2]))
            distance = mujoco.mj_geomDistance(model, data, g1, g2, 0.05, fromto)
            if gap > 0:
                dropped += 1
                assert distance >= gap - 1e-9, f"pair {g1},{g2}: polygons {gap} apart, hulls {distance}"
            else:
                kept += 1
    assert dropped > 0 and kept > 0  # random angles: teeth apart and teeth run into each other


@pytest.mark.parametrize("override_margin", [None, 4e-4])
def test_the_compiled_filter_is_the_reference_rule(installed, override_margin):
    model = build_model(proxies=False)
    if override_margin is not None:  # MuJoCo's contact override: its o_margin for every pair
        model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_OVERRIDE
        model.opt.o_margin = override_margin
    data = mujoco.MjData(model)
    callback = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_int)(
        pretest._callback.address)
    data.ctrl[:] = 2.0
    seen = tooth_pairs = dropped = 0
    for _ in range(300):
        mujoco.mj_step(model, data)
        for g1, g2 in candidates(model, data):
            expected = int(pretest.drops(model, data, g1, g2))
            if model.geom_user[g1, 0] == pretest.MAGIC and model.geom_user[g2, 0] == pretest.MAGIC:
                tooth_pairs += 1
                dropped += expected
            assert callback(model._address, data._address, g1, g2) == expected
            seen += 1
    assert seen > 1000
    # in a driven mesh most candidate tooth pairs are teeth entering or leaving it
    assert dropped > (0.5 if override_margin is None else 0.2) * tooth_pairs


def test_the_twin_steps_to_the_same_bits_with_and_without_it():
    model = build_model(proxies=False)
    try:
        plain = reversing_drive(model, on=False)
        fast = reversing_drive(model, on=True)
    finally:
        pretest.uninstall()
    for (q0, v0, a0, c0), (q1, v1, a1, c1) in zip(plain, fast, strict=True):
        assert np.array_equal(q0, q1) and np.array_equal(v0, v1) and np.array_equal(a0, a1)
        assert c0 == c1


OTHER_XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body name="a" pos="0 0 0.3">
      <freejoint/>
      <geom type="box" size="0.05 0.05 0.05"/>
      <body name="child" pos="0.06 0 0">
        <joint type="hinge" axis="0 1 0"/>
        <geom type="capsule" size="0.02 0.05" euler="0 1.2 0"/>
      </body>
    </body>
    <body pos="0.02 0.01 0.5"><freejoint/><geom type="sphere" size="0.04" contype="2" conaffinity="2"/></body>
    <body pos="-0.03 0 0.7"><freejoint/><geom type="ellipsoid" size="0.03 0.04 0.05" contype="1" conaffinity="2"/></body>
  </worldbody>
</mujoco>
"""


def test_other_models_step_as_mujoco_steps_them():
    # A parent and its child touching, bitmask rules that differ per geom, free bodies falling
    # on a plane: with the pre-test installed MuJoCo's own rule applies to them unchanged.
    model = mujoco.MjModel.from_xml_string(OTHER_XML)
    runs = []
    for on in (False, True):
        if on:
            assert pretest.install() == ""
        data = mujoco.MjData(model)
        contacts = []
        for _ in range(400):
            mujoco.mj_step(model, data)
            contacts.append(tuple((c.geom[0], c.geom[1]) for c in data.contact[: data.ncon]))
        runs.append((data.qpos.copy(), contacts))
        pretest.uninstall()
    assert np.array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    assert any(runs[0][1]), "the model should make contacts"


def test_a_filter_someone_else_installed_is_kept():
    pretest.uninstall()
    theirs = mujoco.set_mjcb_contactfilter(lambda m, d, g1, g2: 0)
    try:
        reason = pretest.install()
        assert "another mjcb_contactfilter" in reason
        assert not pretest.installed()
        assert mujoco.get_mjcb_contactfilter() is not None
    finally:
        mujoco.set_mjcb_contactfilter(None)
        pretest.uninstall()
    del theirs


def test_offsets_that_disagree_with_the_bindings_keep_it_out(monkeypatch):
    from mms_twin.plant import _pretest_kernel

    pretest.uninstall()
    real = _pretest_kernel.offsets()
    monkeypatch.setattr(_pretest_kernel, "offsets", lambda: real[:3] + (real[3] + 8,) + real[4:])
    reason = pretest.install()
    assert "geom_bodyid offset disagrees" in reason and not pretest.installed()
    pretest.uninstall()


def test_a_twin_runs_with_it():
    from mms_twin.run.build import make_plant
    from mms_twin.run.scenario import parse_scenario

    plant = make_plant(parse_scenario({"name": "pretest", "duration": 0.01}))
    try:
        assert plant.pretest_reason == ""
        assert pretest.installed()
    finally:
        pretest.uninstall()


def test_listing_the_candidates_leaves_the_pretest_installed(installed):
    model = build_model(proxies=False)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert candidates(model, data)
    assert pretest.installed()


def test_a_stale_cached_filter_is_compiled_again(monkeypatch):
    # numba's cache keeps what was compiled in (offsets of another MuJoCo, constants before an
    # edit): a cached callback that reports other values is replaced by a fresh compile
    pretest.uninstall()
    real = pretest._compiled
    calls = []

    class Stale:
        address = 0

        @staticmethod
        def ctypes(m, d, g1, g2):
            return -7

    def compiled(cache):
        calls.append(cache)
        return Stale() if cache else real(cache=False)

    monkeypatch.setattr(pretest, "_compiled", compiled)
    try:
        assert pretest.install() == "" and pretest.installed()
        assert calls == [True, False]
    finally:
        pretest.uninstall()


def test_constants_that_disagree_keep_it_out(monkeypatch):
    from mms_twin.plant import _pretest_kernel

    pretest.uninstall()
    monkeypatch.setattr(_pretest_kernel, "constants", lambda: (3, 0, 0, 0))
    reason = pretest.install()
    assert "disagrees with mujoco.introspect's layout or pretest.py" in reason and not pretest.installed()
    pretest.uninstall()
