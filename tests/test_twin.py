"""TwinPlant: the MuJoCo gear train as a Plant, measured by running it."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from _plant_contract import check_plant_contract

from mms_twin import MOTOR_NAMES
from mms_twin.plant.base import PlantDivergedError
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.friction import Friction, FrictionSpec
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import LOAD_BODY, PINION_BODIES
from mms_twin.plant.sensors import SensorSpec
from mms_twin.plant.twin import TwinPlant

PERIOD = 1e-3


def make(geometry: GearTrainSpec | None = None, **kw) -> TwinPlant:
    args = dict(
        control_period=PERIOD,
        friction_motor=FrictionSpec(),
        friction_load=FrictionSpec(),
        disturbance=DisturbanceSpec(),
        sensors=SensorSpec(),
        torque_limit=5.0,
    )
    args.update(kw)
    return TwinPlant(GearTrainSpec() if geometry is None else geometry, **args)


def square(t: float, freqs: np.ndarray, amp: float) -> np.ndarray:
    return amp * np.sign(np.sin(2 * math.pi * freqs * t + np.arange(4) * 0.7) + 1e-12)


def test_keeps_the_plant_contract_with_declared_numbers() -> None:
    p = make()
    check_plant_contract(p, torque_limit=5.0)
    g = p.geometry
    assert p.gear_ratio == g.gear_ratio and p.backlash == g.backlash_angle
    assert p.n_substeps == round(PERIOD / g.physics_timestep)
    assert p.model.opt.timestep == g.physics_timestep


def test_control_period_must_be_whole_multiple_of_timestep() -> None:
    with pytest.raises(ValueError, match=r"control_period must be a whole multiple of "
                       r"physics_timestep 0\.0005 s, got 0\.0012 s"):  # fmt: skip
        make(control_period=1.2e-3)


def test_torque_limit_must_be_positive() -> None:
    with pytest.raises(ValueError, match=r"plant\.torque_limit must be > 0, got 0"):
        make(torque_limit=0)


def test_reset_is_mid_gap_at_rest_and_step_needs_reset() -> None:
    p = make()
    with pytest.raises(RuntimeError, match="reset"):
        p.step(np.zeros(4))
    m = p.reset(np.random.default_rng(0))
    s = p.state()
    assert s.time == 0.0 and m.time == 0.0
    np.testing.assert_array_equal(s.backlash, np.zeros(4))
    np.testing.assert_array_equal(s.mesh_torque, np.zeros(4))
    assert set(p.qpos_named()) == {"load", *MOTOR_NAMES}


def test_torques_are_clipped_to_the_limit() -> None:
    p = make(torque_limit=2.0)
    p.reset(np.random.default_rng(0))
    p.step(np.array([9.0, -9.0, 1.0, -1.5]))
    np.testing.assert_array_equal(p.state().motor_torque, [2.0, -2.0, 1.0, -1.5])


def test_measurement_is_the_quantised_truth() -> None:
    sensors = SensorSpec()
    p = make(sensors=sensors)
    p.reset(np.random.default_rng(0))
    for _ in range(50):
        meas = p.step(np.full(4, 1.0))
    s = p.state()
    assert meas.time == pytest.approx(50 * PERIOD) and s.time == meas.time
    assert np.all(np.abs(meas.motor_angles - s.motor_angles) <= sensors.motor_resolution)
    assert abs(meas.load_angle - s.load_angle) <= sensors.load_resolution


def test_same_seed_same_run_different_seed_different_noise() -> None:
    def run(seed: int) -> np.ndarray:
        p = make(sensors=SensorSpec(motor_noise_std=1e-4, load_noise_std=1e-5),
                 disturbance=DisturbanceSpec(load_amplitude=1.0, load_frequency=3.0))  # fmt: skip
        out = [p.reset(np.random.default_rng(seed)).load_angle]
        for k in range(100):
            out.append(p.step(square(k * PERIOD, np.array([5.0, 7, 11, 13]), 1.0)).load_angle)
        return np.array(out)

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_smooth_drive_transmission_ratio_and_mesh_torque_balance() -> None:
    """Four motors driving together: motor travel / load travel = n within 0.5 %, and the mesh
    torques from the contact forces account for the load's acceleration."""
    p = make()
    p.reset(np.random.default_rng(0))
    g = p.geometry
    for _ in range(100):  # take up the backlash
        p.step(np.full(4, 0.5))
    s0 = p.state()
    mesh = []
    for _ in range(600):
        p.step(np.full(4, 0.5))
        mesh.append(p.state().mesh_torque)
        # The mesh torques are the contact forces' moments on the load: they are its
        # constraint force (exactly, up to rounding).
        assert mesh[-1].sum() == pytest.approx(p.data.qfrc_constraint[p.model.joint("load").dofadr[0]], rel=1e-9, abs=1e-9)
    s1 = p.state()
    ratio = np.mean(s1.motor_angles - s0.motor_angles) / (s1.load_angle - s0.load_angle)
    assert ratio == pytest.approx(g.gear_ratio, rel=5e-3)
    # Load: J_m * mean accel = sum of mean mesh torques - bearing damping (at mean velocity).
    accel = (s1.load_velocity - s0.load_velocity) / (s1.time - s0.time)
    damping = g.load_damping * 0.5 * (s1.load_velocity + s0.load_velocity)
    total = float(np.sum(np.mean(mesh, axis=0)))
    assert total > 0
    # 5 %: the facets' transmission error (~µrad) times k makes a mesh-torque ripple at the
    # tooth-passing frequency (std ~ 0.7 of the mean here) that once-per-period samples alias.
    assert total - damping == pytest.approx(g.load_inertia * accel, rel=0.05)
    # All four pinions drive: each on its driving flank, z_i >= alpha.
    assert np.all(s1.backlash > g.backlash_half_width * 0.99)


def test_load_friction_holds_the_load_below_breakaway() -> None:
    g = GearTrainSpec()
    friction = FrictionSpec(model="stribeck", coulomb=10.0, static=12.0, smoothing_velocity=0.01)
    p = make(friction_load=friction)
    p.reset(np.random.default_rng(0))
    for _ in range(300):  # 4 * n * 0.4 = 8 N·m load side < 10 N·m Coulomb
        p.step(np.full(4, 0.4))
    # Regularised stick: creep at v_eps·atanh(8/12) ~ 8 mrad/s.
    assert abs(p.state().load_velocity) < 0.02
    free = make()
    free.reset(np.random.default_rng(0))
    for _ in range(300):
        free.step(np.full(4, 0.4))
    assert free.state().load_velocity > 1.0
    assert g.gear_ratio == free.gear_ratio


def test_disturbance_and_extra_load_torque_push_the_load() -> None:
    for kw, extra in (({"disturbance": DisturbanceSpec(load_constant=-6.0)}, 0.0), ({}, -6.0)):
        p = make(**kw)
        p.reset(np.random.default_rng(0))
        for _ in range(200):
            p.step(np.zeros(4), extra_load_torque=extra)
        s = p.state()
        # The load drags all four pinions (z_i = +alpha: the load is ahead on the negative
        # side): J_total = J_m + 4 J_i.
        j_total = p.geometry.load_inertia + 4 * p.geometry.load_referred_motor_inertia
        assert s.load_velocity < 0
        assert s.load_velocity == pytest.approx(-6.0 * s.time / j_total, rel=0.05)
        assert np.all(s.backlash > 0.99 * p.geometry.backlash_half_width)


def test_divergence_is_detected_with_time_and_place() -> None:
    p = make(penetration_limit=1e-7)
    p.reset(np.random.default_rng(0))
    with pytest.raises(PlantDivergedError, match=r"tooth penetration .* in the motor1 mesh at t = ") as err:
        for _ in range(200):
            p.step(np.array([5.0, 0.0, 0.0, 0.0]))
    assert err.value.where == "motor1 mesh" and 0 < err.value.time <= 0.2

    q = make()
    q.reset(np.random.default_rng(0))
    q.step(np.zeros(4))
    with pytest.raises(PlantDivergedError, match=r"non-finite torque command for motor2") as err:
        q.step(np.array([0.0, np.nan, 0.0, 0.0]))
    assert err.value.where == "motor2 command" and err.value.time == pytest.approx(PERIOD)


def test_mujoco_warnings_are_divergence(monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT to the working directory
    p = make()
    p.reset(np.random.default_rng(0))
    p.data.qvel[0] = np.inf  # as if the integration had blown up
    with pytest.raises(PlantDivergedError, match=r"MuJoCo warning\(s\) mjWARN_BADQVEL at t = 0\.001 s"):
        p.step(np.zeros(4))


def _reversing_run(geometry: GearTrainSpec, seconds: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Four motors, square-wave reversing torque at half the 5 N·m limit, 1–20 Hz."""
    p = make(geometry)
    p.reset(np.random.default_rng(0))
    freqs = np.array([1.0, 3.3, 8.7, 20.0])
    z, load = [], []
    deepest = 0.0
    for k in range(round(seconds / PERIOD)):
        p.step(square(k * PERIOD, freqs, 2.5))
        s = p.state()
        z.append(s.backlash)
        load.append(s.load_angle)
        deepest = max(deepest, s.penetration)
    return np.array(z), np.array(load), deepest


@pytest.mark.slow
def test_no_tooth_skip_under_reversing_drive() -> None:
    g = GearTrainSpec()
    z, load, deepest = _reversing_run(g, 10.0)
    alpha = g.backlash_half_width
    # Inside the backlash plus the contact deflection: impacts at reversal compress the soft
    # contact by up to ~0.6 alpha here; a skipped tooth would show |z| near a pitch
    # (2 pi / N_load = 31 alpha) and never come back.
    assert np.max(np.abs(z)) < 2.0 * alpha
    assert deepest < 0.5 * g.circular_backlash
    # The pinions really crossed their gaps (both flanks used) and the load really moved.
    assert np.all(z.max(axis=0) > 0.9 * alpha) and np.all(z.min(axis=0) < -0.9 * alpha)
    assert np.ptp(load) > 0.1


def test_halving_the_timestep_keeps_the_load_trajectory() -> None:
    """The default timestep (0.5 ms) against 0.25 ms under the same reversing drive: the load
    trajectory agrees within 1 % of its travel over 1 s (ours: open-loop backlash impacts make
    small differences grow; closed loops correct them), the contact is stiffer at 0.25 ms."""
    g = GearTrainSpec()
    _, load_a, deep_a = _reversing_run(g, 1.0)
    _, load_b, deep_b = _reversing_run(GearTrainSpec(physics_timestep=0.25e-3), 1.0)
    assert np.max(np.abs(load_a - load_b)) < 0.01 * np.ptp(load_b)
    assert deep_b < deep_a


def _mesh_torque_reference(p: TwinPlant) -> np.ndarray:
    """Mesh torques the slow, obvious way: each contact's force from ``mj_contactForce`` (contact
    frame) turned to world, taken on the load tooth, moment about the load axis (world z)."""
    m, d = p.model, p.data
    load_body = m.body(LOAD_BODY).id
    pinion_of_body = {m.body(b).id: i for i, b in enumerate(PINION_BODIES)}
    out = np.zeros(4)
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
        pinion = pinion_of_body.get(b1, pinion_of_body.get(b2, -1))
        if pinion < 0:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        force = c.frame.reshape(3, 3).T @ f6[:3]  # on geom2, world frame
        on_load = force if b2 == load_body else -force
        out[pinion] += c.pos[0] * on_load[1] - c.pos[1] * on_load[0]
    return out


@pytest.mark.parametrize(
    "cone, jacobian",
    [("pyramidal", "dense"), ("elliptic", "dense"), ("pyramidal", "sparse")],
)
def test_mesh_torque_matches_contact_forces_with_tooth_friction(cone: str, jacobian: str) -> None:
    """With tooth friction (condim 3) the mesh torques from the constraint Jacobian equal the
    moments of the contact forces (mj_contactForce) on the load, for any cone and Jacobian."""
    p = make(GearTrainSpec(tooth_friction=0.2))
    opt = p.model.opt
    opt.cone = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL,
                "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}[cone]  # fmt: skip
    opt.jacobian = {"dense": mujoco.mjtJacobian.mjJAC_DENSE,
                    "sparse": mujoco.mjtJacobian.mjJAC_SPARSE}[jacobian]  # fmt: skip
    p.reset(np.random.default_rng(0))
    freqs = np.array([5.0, 7.0, 11.0, 13.0])
    compared = 0
    for k in range(150):
        p.step(square(k * PERIOD, freqs, 1.5))
        fast, ref = p.mesh_torque(), _mesh_torque_reference(p)
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(ref).max()))
        compared += bool(np.any(ref != 0))
        # Friction rows really are there (a frictionless-only check would pass trivially).
        assert np.all(p.data.contact.dim[: p.data.ncon] == 3)
    assert compared > 50


def test_friction_is_the_friction_module_law_per_substep() -> None:
    """One substep per period: the generalised forces the twin applied equal the disturbance
    minus :class:`Friction`'s torque at the velocity before the step, LuGre bristles included."""
    lugre_m = FrictionSpec(model="lugre", coulomb=0.02, static=0.03, stribeck_velocity=0.5,
                           viscous=1e-3, sigma0=50.0, sigma1=0.05)  # fmt: skip
    lugre_l = FrictionSpec(model="lugre", coulomb=0.8, static=1.2, stribeck_velocity=0.05,
                           viscous=0.5, sigma0=2.0e3, sigma1=1.0)  # fmt: skip
    g = GearTrainSpec()
    dist = DisturbanceSpec(load_constant=0.1, motor_constant=-0.01)
    p = make(control_period=g.physics_timestep, friction_motor=lugre_m, friction_load=lugre_l,
             disturbance=dist)  # fmt: skip
    ref_m = Friction(lugre_m, 4, inertia=g.motor_inertia)
    ref_l = Friction(lugre_l, 1, inertia=g.load_inertia)
    mdof = [p.model.joint(n).dofadr[0] for n in MOTOR_NAMES]
    ldof = p.model.joint("load").dofadr[0]
    for rep in range(2):  # the second pass checks that reset() relaxes the bristles
        p.reset(np.random.default_rng(0))
        ref_m.reset()
        ref_l.reset()
        for k in range(200):
            before = p.state()
            drive = square(k * g.physics_timestep, np.array([5.0, 7, 11, 13]), 1.0)
            p.step(drive, extra_load_torque=0.2)
            want_m = -0.01 - ref_m.torque(before.motor_velocities, g.physics_timestep)
            load_velocity = np.array([before.load_velocity])
            want_l = 0.1 + 0.2 - ref_l.torque(load_velocity, g.physics_timestep)[0]
            np.testing.assert_array_equal(p.data.qfrc_applied[mdof], want_m)
            assert p.data.qfrc_applied[ldof] == want_l
        assert np.any(ref_l.bristle_deflection != 0)


def test_friction_too_stiff_for_the_timestep_is_refused_when_built() -> None:
    stiff = FrictionSpec(model="stribeck", coulomb=10.0, static=12.0, smoothing_velocity=1e-4)
    with pytest.raises(ValueError, match=r"plant\.friction_load: friction timestep must be <= "
                       r".* s for explicit stability .*, got 0\.0005"):  # fmt: skip
        make(friction_load=stiff)
