"""The exact tooth-pair narrow phase (plant/narrow.py): MuJoCo's contacts, exactly, and MuJoCo's
own narrow phase wherever it does not apply."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mms_twin.plant import narrow
from mms_twin.plant.mjcf import build_model


@pytest.fixture
def restored():
    """The exact narrow phase installed again after the test (as every twin expects it)."""
    yield
    narrow.uninstall()
    assert narrow.install() == ""


def contacts(model, data, exact):
    """(geom pair, dist, pos, normal) of every contact at ``data``'s positions."""
    if exact:
        assert narrow.install() == ""
    else:
        narrow.uninstall()
    mujoco.mj_collision(model, data)
    return [((int(c.geom[0]), int(c.geom[1])), c.dist, c.pos.copy(), c.frame[:3].copy()) for c in data.contact[: data.ncon]]


def test_the_exact_contacts_are_mujocos_over_a_driven_mesh(restored):
    # four pinions driven back and forth through several pitches and two reversals: every
    # sampled state has the same contact pairs in the same order, the same depth and position
    # (to rounding) and the normal to EPA's tolerance; the numpy reference agrees with the kernel
    model = build_model(proxies=False)
    data = mujoco.MjData(model)
    compared = 0
    for step in range(2400):
        data.ctrl[:] = 2.5 if (step // 400) % 2 == 0 else -2.5
        mujoco.mj_step(model, data)
        if step % 20:
            continue
        theirs, ours = contacts(model, data, exact=False), contacts(model, data, exact=True)
        assert [c[0] for c in ours] == [c[0] for c in theirs]
        for (pair, dist, pos, normal), (_, dist0, pos0, normal0) in zip(ours, theirs, strict=True):
            assert abs(dist - dist0) < 1e-12
            assert np.abs(pos[:2] - pos0[:2]).max() < 1e-12
            assert np.abs(normal - normal0).max() < 1e-6
            ref_dist, ref_pos, ref_normal = narrow.contact(model, data, *pair)
            assert abs(ref_dist - dist) < 1e-13 and np.abs(ref_pos - pos).max() < 1e-13
            assert np.abs(ref_normal - normal).max() < 1e-12
            compared += 1
    assert compared > 500


def test_touching_is_not_a_contact(restored):
    # MuJoCo makes a contact only below zero distance. Bisected onto the held load's flank, a
    # pinion's first touch has only penetrating contacts, and one float before it none (a
    # contact at zero distance would be excluded by the solver: the identification's step from
    # rest on the flank would start in free flight)
    from mms_twin.plant import identify

    rig = identify._Rig(identify.GearTrainSpec(), single_mesh=True)
    assert narrow.install() == ""
    touch = identify._touch_angle(rig, 0, 1.0)
    rig.touching(0, touch)
    found = contacts(rig.m, rig.d, exact=True)
    assert found and all(dist < 0.0 for _, dist, _, _ in found)
    for exact in (True, False):
        rig.touching(0, touch - 1e-13)
        assert contacts(rig.m, rig.d, exact) == []


def test_other_meshes_collide_as_mujoco_collides_them(restored):
    # free meshes falling onto each other and a plane, and the twin with a pinion tilted off the
    # z axis: every pair goes to MuJoCo's own narrow phase, to the same bits
    xml = """
    <mujoco><asset><mesh name="m" vertex="0 0 0  .1 0 0  0 .1 0  0 0 .1  .1 .1 .1"/></asset>
      <worldbody><geom type="plane" size="1 1 .1"/>
        <body pos="0 0 .2"><freejoint/><geom type="mesh" mesh="m"/></body>
        <body pos=".03 .02 .45" euler="20 30 40"><freejoint/><geom type="mesh" mesh="m"/></body>
      </worldbody></mujoco>"""
    runs = []
    for exact in (True, False):
        if exact:
            assert narrow.install() == ""
        else:
            narrow.uninstall()
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        mujoco.mj_step(model, data, nstep=600)
        runs.append((data.qpos.copy(), data.qvel.copy(), data.ncon))
    assert runs[0][2] > 0 and np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])

    model = build_model(proxies=False)
    pinion = model.geom_bodyid[next(g for g in range(model.ngeom) if model.geom_user[g, 0] == narrow.MAGIC)]
    model.body_quat[pinion] = [np.cos(5e-4), np.sin(5e-4), 0.0, 0.0]  # tilted by 1 mrad about x
    data = mujoco.MjData(model)
    data.ctrl[:] = 2.5
    mujoco.mj_step(model, data, nstep=100)
    theirs, ours = contacts(model, data, exact=False), contacts(model, data, exact=True)
    tilted = {g for g in range(model.ngeom) if model.geom_bodyid[g] == pinion}
    assert any(pair[0] in tilted or pair[1] in tilted for pair, *_ in ours)
    for (pair, dist, pos, normal), (pair0, dist0, pos0, normal0) in zip(ours, theirs, strict=True):
        assert pair == pair0
        if pair[0] in tilted or pair[1] in tilted:
            assert dist == dist0 and np.array_equal(pos, pos0) and np.array_equal(normal, normal0)


def test_with_a_margin_pairs_apart_are_mujocos(restored):
    # a contact margin makes MuJoCo report teeth apart by less than it (their Euclidean
    # distance, which the separating axes do not give): those come from MuJoCo, the same bits;
    # penetrating pairs are the exact ones (MuJoCo's EPA on hulls inflated by the margin is off
    # by up to ~6 % of the depth there; without a margin it agrees to rounding, test above)
    model = build_model(proxies=False)
    data = mujoco.MjData(model)
    data.ctrl[:] = 2.5
    mujoco.mj_step(model, data, nstep=300)  # loaded meshes, without a margin
    model.geom_margin[:] = 1e-3  # more than the free play's gap at the idle flanks
    theirs, ours = contacts(model, data, exact=False), contacts(model, data, exact=True)
    assert [c[0] for c in ours] == [c[0] for c in theirs]
    apart = [(c, c0) for c, c0 in zip(ours, theirs, strict=True) if c0[1] > 0.0]
    assert apart and all(c[1] == c0[1] and np.array_equal(c[2], c0[2]) for c, c0 in apart)
    penetrating = [c for c in ours if c[1] < 0.0]
    assert penetrating
    for pair, dist, pos, normal in penetrating:
        ref_dist, ref_pos, ref_normal = narrow.contact(model, data, *pair)
        assert abs(ref_dist - dist) < 1e-13 and np.abs(ref_pos - pos).max() < 1e-13


def test_a_twin_runs_with_it():
    from mms_twin.run.build import make_plant
    from mms_twin.run.scenario import parse_scenario

    plant = make_plant(parse_scenario({"name": "narrow", "duration": 0.01}))
    assert plant.narrow_reason == "" and narrow.installed()


def test_a_function_someone_else_installed_is_kept(restored):
    import ctypes

    narrow.uninstall()
    slot = narrow._slot()
    signature = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                 ctypes.c_int, ctypes.c_int, ctypes.c_double)
    convex = signature(narrow._mjc_convex())
    theirs = signature(lambda m, d, con, g1, g2, margin: convex(m, d, con, g1, g2, margin))
    slot.value = ctypes.cast(theirs, ctypes.c_void_p).value
    try:
        reason = narrow.install()
        assert "replaced by someone else" in reason and not narrow.installed()
        assert slot.value == ctypes.cast(theirs, ctypes.c_void_p).value
    finally:
        slot.value = narrow._mjc_convex()


def test_uninstall_puts_mujocos_function_back(restored):
    assert narrow.install() == "" and narrow._slot().value != narrow._mjc_convex()
    narrow.uninstall()
    assert narrow._slot().value == narrow._mjc_convex() and not narrow.installed()


def test_a_stale_cached_function_is_compiled_again(restored, monkeypatch):
    # numba's cache keeps what was compiled in: a cached function that reports other values is
    # replaced by a fresh compile
    narrow.uninstall()
    real = narrow._compiled
    calls = []

    class Stale:
        address = 0

        @staticmethod
        def ctypes(m, d, con, g1, g2, margin):
            return -7

    def compiled(cache):
        calls.append(cache)
        return Stale() if cache else real(cache=False)

    monkeypatch.setattr(narrow, "_compiled", compiled)
    assert narrow.install() == "" and narrow.installed()
    assert calls == [True, False]


def test_constants_or_offsets_that_disagree_keep_it_out(restored, monkeypatch):
    from mms_twin.plant import _narrow_kernel

    narrow.uninstall()
    monkeypatch.setattr(_narrow_kernel, "constants", lambda: (3, 0, 0, 0, 0))
    reason = narrow.install()
    assert "disagrees with mujoco.introspect's layout or narrow.py" in reason and not narrow.installed()
    narrow.uninstall()
    monkeypatch.undo()
    offsets = list(_narrow_kernel.offsets())
    offsets[2] += 8
    monkeypatch.setattr(_narrow_kernel, "offsets", lambda: tuple(offsets))
    assert "geom_user offset disagrees" in narrow.install() and not narrow.installed()


def test_polygons_are_the_teeth_swept_along_z():
    # every tooth's exact polygon holds its own hull's vertices on its edges (the row is computed
    # once per mesh and moved to each tooth), and its z range is its faces'
    model = build_model(proxies=False)
    rotation = np.empty(9)
    checked = 0
    for g in range(model.ngeom):
        if model.geom_user[g, 0] != narrow.MAGIC:
            continue
        row = model.geom_user[g, narrow.EXACT : narrow.USER_SIZE]
        k = int(row[0])
        part = row[narrow.EXACT_HEADER : narrow.EXACT_HEADER + narrow.STRIDE * k].reshape(k, narrow.STRIDE)
        mesh = model.geom_dataid[g]
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        vertices = model.mesh_vert[model.mesh_vertadr[mesh] : model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
        body = vertices.astype(float) @ rotation.reshape(3, 3).T + model.geom_pos[g]
        inside = body[:, :2] @ part[:, 2:4].T - part[:, 4]
        assert inside.max() < 1e-12, "a hull vertex outside the polygon"
        assert np.all(np.abs(inside).min(axis=0) < 1e-12), "an edge no hull vertex lies on"
        assert abs(row[1] - body[:, 2].min()) < 1e-12 and abs(row[2] - body[:, 2].max()) < 1e-12
        checked += 1
    assert checked == 180
