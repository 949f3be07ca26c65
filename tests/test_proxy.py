"""Gear proxies (plant/proxy.py): one box per gear and its teeth as data, the tooth model's bits."""

from __future__ import annotations

import ctypes

import mujoco
import numpy as np
import pytest

from mms_twin.plant import mjcf, proxy
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import LOAD_BODY, PINION_BODIES, build_model


@pytest.fixture
def restored():
    """Leave the proxy function installed after a test that uninstalls it (the twin needs it)."""
    yield
    if proxy._slot().value != proxy._mjc_boxbox() and not proxy.installed():
        proxy._slot().value = proxy._mjc_boxbox()
    proxy.uninstall()
    assert proxy.install() == ""


def drive(model: mujoco.MjModel, data: mujoco.MjData, step: int, amplitude: float) -> None:
    """Square waves of ±amplitude N·m at four frequencies, one per motor: every pinion reverses
    through its free play, at its own times."""
    t = step * model.opt.timestep
    data.ctrl[:] = amplitude * np.sign(np.sin(2 * np.pi * np.array([1.0, 3.3, 8.7, 20.0]) * t + np.arange(4) * 0.7) + 1e-12)


def contacts(data: mujoco.MjData) -> np.ndarray:
    c = data.contact
    return np.concatenate([c.dist[:, None], c.pos, c.frame, c.includemargin[:, None]], axis=1)


@pytest.mark.parametrize("geometry, amplitude, steps", [
    (GearTrainSpec(), 5.0, 3000),  # rated torque, ~1.5 s of reversals
    (GearTrainSpec(tooth_friction=0.1), 2.5, 800),  # condim 3: the contact frames matter
    (GearTrainSpec(load_teeth=72, pinion_teeth=18, circular_backlash=1.0e-3, n_profile_points=12), 2.5, 800),
])
def test_the_proxy_model_steps_the_bits_of_the_tooth_model(geometry, amplitude, steps) -> None:
    teeth, proxies = build_model(geometry, proxies=False), build_model(geometry, proxies=True)
    assert proxies.ngeom < teeth.ngeom // 5
    a, b = mujoco.MjData(teeth), mujoco.MjData(proxies)
    touching = most = 0
    for k in range(steps):
        drive(teeth, a, k, amplitude)
        drive(proxies, b, k, amplitude)
        mujoco.mj_step(teeth, a)
        mujoco.mj_step(proxies, b)
        assert a.ncon == b.ncon, k
        assert np.array_equal(a.qpos, b.qpos) and np.array_equal(a.qvel, b.qvel), k
        assert np.array_equal(contacts(a), contacts(b)), k
        assert np.array_equal(a.efc_force, b.efc_force), k
        # the same pinion per contact: a tooth contact's bodies are its proxies' bodies
        assert np.array_equal(teeth.geom_bodyid[a.contact.geom], proxies.geom_bodyid[b.contact.geom]), k
        touching += a.ncon > 0
        most = max(most, b.ncon)
    assert touching > 0.8 * steps and most >= 5  # the teeth carried load, several pairs at once


def test_contacts_name_the_proxies_and_the_teeth_are_hidden_data() -> None:
    model = build_model()
    assert mjcf.proxy_reason() == ""
    boxes = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    assert [model.geom(g).name for g in boxes] == [mjcf.proxy_geom_name(b) for b in (LOAD_BODY, *PINION_BODIES)]
    assert all(model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX and model.geom_group[g] == 3 for g in boxes)
    g = GearTrainSpec()
    assert model.numeric(mjcf.proxy_teeth_name(LOAD_BODY)).data.size == g.load_teeth * proxy.TOOTH_SIZE
    data = mujoco.MjData(model)
    data.ctrl[:] = 2.0
    mujoco.mj_step(model, data, nstep=200)
    assert data.ncon >= 4 and set(data.contact.geom[:, 0]) == {boxes[0]}
    assert set(data.contact.geom[:, 1]) == set(boxes[1:])


def test_the_visual_gear_mesh_is_the_teeth_it_replaces() -> None:
    # what the viewer and the recording draw: each body of the proxy model shows the same
    # teeth as the tooth model's tooth geoms, at the same angles
    from mms_twin.io.rerun_sink import body_meshes

    def tips(vertices: np.ndarray) -> np.ndarray:
        """The angles of the vertices at the tip radius, rounded to 1 mrad."""
        radius = np.hypot(vertices[:, 0], vertices[:, 1])
        return np.unique(np.round(np.arctan2(vertices[:, 1], vertices[:, 0])[radius > 0.99 * radius.max()], 3))

    bodies = (LOAD_BODY, *PINION_BODIES)
    g = GearTrainSpec(load_teeth=72, pinion_teeth=18)  # 90° is 4.5 pinion pitches: each pinion turned its own way
    teeth, proxies = body_meshes(build_model(g, proxies=False), bodies), body_meshes(build_model(g), bodies)
    for body in bodies:
        a, b = teeth[body][0], proxies[body][0]
        assert np.allclose(a.min(axis=0), b.min(axis=0), atol=1e-6) and np.allclose(a.max(axis=0), b.max(axis=0), atol=1e-6), body
        assert np.allclose(tips(a), tips(b), atol=2e-3), body


def test_a_margin_keeps_every_tooth_a_geom() -> None:
    g = GearTrainSpec(contact_margin=1e-5)
    assert "contact_margin" in mjcf.proxy_reason(g)
    model = build_model(g)
    assert model.ngeom > g.load_teeth  # the tooth model
    with pytest.raises(ValueError, match="contact_margin"):
        build_model(g, proxies=True)


def test_without_the_function_build_model_makes_the_tooth_model(restored) -> None:
    proxy.uninstall()
    # someone else's box : box function in the slot: kept, and the twin steps its teeth
    signature = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                 ctypes.c_int, ctypes.c_int, ctypes.c_double)
    boxbox = signature(proxy._mjc_boxbox())
    theirs = signature(lambda m, d, con, g1, g2, margin: boxbox(m, d, con, g1, g2, margin))
    proxy._slot().value = ctypes.cast(theirs, ctypes.c_void_p).value
    try:
        assert "replaced by someone else" in mjcf.proxy_reason()
        assert build_model().ngeom > GearTrainSpec().load_teeth
    finally:
        proxy._slot().value = proxy._mjc_boxbox()


BOXES = """
<mujoco>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body pos="0 0 0.2" euler="0.3 0.2 0.1"><freejoint/><geom type="box" size="0.05 0.04 0.03"/></body>
    <body pos="0.02 0.01 0.35" euler="0.1 0.5 0.2"><freejoint/><geom type="box" size="0.04 0.05 0.03"/></body>
  </worldbody>
</mujoco>
"""


def test_other_boxes_collide_as_mujoco_collides_them(restored) -> None:
    model = mujoco.MjModel.from_xml_string(BOXES)

    def fall() -> tuple[np.ndarray, int]:
        data = mujoco.MjData(model)
        touched = 0
        for _ in range(600):
            mujoco.mj_step(model, data)
            touched = max(touched, sum(1 for c in data.contact[: data.ncon] if c.geom1 and c.geom2))
        return data.qpos.copy(), touched

    assert proxy.install() == ""
    ours, touched = fall()
    proxy.uninstall()
    theirs, _ = fall()
    assert touched > 0  # the two boxes met
    assert np.array_equal(ours, theirs)


def test_a_stale_cached_function_is_compiled_again(restored, monkeypatch) -> None:
    proxy.uninstall()
    real, calls = proxy._compiled, []

    class Stale:
        address = 0

        @staticmethod
        def ctypes(m, d, con, g1, g2, margin):
            return -7

    def compiled(cache):
        calls.append(cache)
        return Stale() if cache else real(cache=False)

    monkeypatch.setattr(proxy, "_compiled", compiled)
    assert proxy.install() == "" and proxy.installed()
    assert calls == [True, False]


def test_offsets_that_disagree_keep_it_out(restored, monkeypatch) -> None:
    from mms_twin.plant import _proxy_kernel

    proxy.uninstall()
    offsets = list(_proxy_kernel.offsets())
    offsets[3] += 8
    monkeypatch.setattr(_proxy_kernel, "offsets", lambda: tuple(offsets))
    assert "numeric_adr offset disagrees" in proxy.install() and not proxy.installed()


def test_a_gear_too_coarse_for_a_window_is_refused() -> None:
    teeth = np.zeros((6, proxy.TOOTH_SIZE))
    teeth[:, :3] = [0.05, 0.0, 0.01]
    with pytest.raises(ValueError, match="too coarse"):
        proxy.proxy_row(0, teeth, 0.0, other_reach=0.06, centre_distance=0.1)


def test_a_twin_run_is_the_same_bits_on_either_model(monkeypatch) -> None:
    from importlib import resources

    from mms_twin.data import DEFAULT_SCENARIO
    from mms_twin.plant import twin
    from mms_twin.run.runner import execute
    from mms_twin.run.scenario import load_scenario

    with resources.as_file(DEFAULT_SCENARIO) as path:
        scenario = load_scenario(path).model_copy(update={"duration": 0.6})
    fast = execute(scenario, out_dir=None, quiet=True, recording=False)
    monkeypatch.setattr(twin, "build_model", lambda geometry: build_model(geometry, proxies=False))
    monkeypatch.setattr(twin, "proxy_reason", lambda geometry: "each tooth a geom (this test)")
    slow = execute(scenario, out_dir=None, quiet=True, recording=False)
    assert fast.trace.keys() == slow.trace.keys()
    for key in fast.trace:
        assert np.array_equal(fast.trace[key], slow.trace[key], equal_nan=True), key
    assert np.abs(fast.trace["mesh1_torque"]).max() > 0.1


def test_no_tooth_outside_its_window_can_reach_the_other_gear() -> None:
    # the kernel looks only at each gear's window of teeth about the line of centres; every tooth
    # whose bounding circle reaches into the other gear's circle must be in it, at any rotation
    # (the window as _proxy_kernel._window computes it, here in numpy)
    model = build_model()
    g = GearTrainSpec()
    rng = np.random.default_rng(3)
    for body, other_body in [(LOAD_BODY, PINION_BODIES[1]), (PINION_BODIES[2], LOAD_BODY)]:
        row = model.geom_user[model.geom(mjcf.proxy_geom_name(body)).id, : proxy.PROXY_SIZE]
        other = model.geom_user[model.geom(mjcf.proxy_geom_name(other_body)).id, : proxy.PROXY_SIZE]
        n, pitch, first, half, other_reach = int(row[2]), row[3], row[4], int(row[5]), other[6]
        teeth = model.numeric(mjcf.proxy_teeth_name(body)).data.reshape(n, proxy.TOOTH_SIZE)
        centre, far = model.body(body).pos[:2], model.body(other_body).pos[:2]
        toward = np.arctan2(*(far - centre)[::-1])
        widest = 0
        for turned in rng.uniform(-np.pi, np.pi, 2000):
            c, s = np.cos(turned), np.sin(turned)
            world = centre + teeth[:, :2] @ np.array([[c, s], [-s, c]])
            reaching = np.flatnonzero(np.linalg.norm(world - far, axis=1) < other_reach + teeth[:, 2])
            middle = int(np.floor((toward - turned - first) / pitch + 0.5)) % n
            offsets = (reaching - middle + n // 2) % n - n // 2
            assert len(reaching) and np.abs(offsets).max() <= half, (body, turned)
            widest = max(widest, int(np.abs(offsets).max()))
        assert widest >= half - 1  # and the window is not wider than it needs to be
    assert g.load_teeth > 2 * half + 1


def test_an_edit_of_a_callee_changes_what_the_compiled_function_must_report(tmp_path, monkeypatch) -> None:
    # numba's cache of the C function watches only its own file; the checksum of the files it
    # calls into is compiled in and compared at install, so an edited callee is compiled again
    from mms_twin.plant import _narrow_kernel, _proxy_kernel

    before = _proxy_kernel.constants()
    edited = tmp_path / "_narrow_kernel.py"
    edited.write_bytes(open(_narrow_kernel.__file__, "rb").read() + b"\n# edited\n")
    monkeypatch.setattr(_narrow_kernel, "__file__", str(edited))
    after = _proxy_kernel.constants()
    assert before[:-1] == after[:-1] and before[-1] != after[-1]
    assert _proxy_kernel._CALLEES == before[-1]  # what this process compiled in
