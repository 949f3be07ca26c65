"""Lumped plant (docs/method.md §1): rigid limit, free play, energy, stability at the twin's stiffness,
friction and disturbances in the compiled loop, limits, timing checks, determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _plant_contract import check_plant_contract

from mms_twin.plant.base import LumpedParams, PlantDivergedError
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec
from mms_twin.plant.lumped import LumpedPlant, internal_timestep_limit
from mms_twin.plant.sensors import SensorSpec

PERIOD = 1e-3
N = 5.0
ALPHA = 2.5e-3
# The twin's order of magnitude: k ~ 1e6 N·m/rad load-referred, J_i = 25·0.002, J_m = 1.
TWIN_LIKE = LumpedParams(
    gear_ratio=N,
    motor_inertia=0.05,
    load_inertia=1.0,
    mesh_stiffness=1e6,
    mesh_damping=50.0,
    backlash_half_width=ALPHA,
)


def _plant(params: LumpedParams = TWIN_LIKE, **overrides) -> LumpedPlant:
    kwargs = dict(
        control_period=PERIOD,
        physics_timestep=5e-4,  # the geometry's default MuJoCo timestep
        friction_motor=FrictionSpec(),
        friction_load=FrictionSpec(),
        disturbance=DisturbanceSpec(),
        sensors=SensorSpec(),
        torque_limit=10.0,
    )
    kwargs.update(overrides)
    return LumpedPlant(params, **kwargs)


def _energy(plant: LumpedPlant) -> float:
    """Kinetic + mesh potential energy, J (load-referred; the dead-zone spring stores k·D_α²/2)."""
    p = plant.params
    s = plant.state()
    w = s.motor_velocities / p.gear_ratio
    z = s.backlash
    a = p.backlash_half_width
    d = np.where(z >= a, z - a, np.where(z <= -a, z + a, 0.0))
    return float(
        0.5 * p.motor_inertia * np.sum(w**2)
        + 0.5 * p.load_inertia * s.load_velocity**2
        + 0.5 * p.mesh_stiffness * np.sum(d**2)
    )


def test_keeps_the_plant_contract():
    plant = _plant()
    check_plant_contract(plant, torque_limit=10.0)
    assert plant.backlash == pytest.approx(2 * ALPHA) and plant.gear_ratio == N


def test_zero_backlash_stiff_mesh_reproduces_the_rigid_gearless_reference():
    """With α = 0 and k = 1e6 the train is one body: (4·J_i + J_m)·θ̈ = Σ n·τ_i, integrated
    exactly under the zero-order hold. The remaining difference is the mesh deflection
    (~T/k ≈ 1e-5 rad), so 1e-4 of the travel is tight yet far below what one wrong inertia
    or a gear-ratio slip would give (≥ 4 % of it)."""
    params = dataclasses.replace(TWIN_LIKE, backlash_half_width=0.0)
    plant = _plant(params)
    plant.reset(np.random.default_rng(0))
    amp = np.array([1.0, 2.0, -0.5, 1.5])  # unequal: the meshes must share the load
    phase = np.array([0.0, 1.0, 2.0, 3.0])
    j_total = 4 * params.motor_inertia + params.load_inertia
    angle = speed = 0.0
    errors, angles, ratios = [], [], []
    for k in range(2000):
        tau = amp * np.sin(2 * math.pi * k * PERIOD + phase)
        plant.step(tau)
        acc = N * tau.sum() / j_total
        angle += speed * PERIOD + 0.5 * acc * PERIOD**2
        speed += acc * PERIOD
        s = plant.state()
        errors.append(s.load_angle - angle)
        angles.append(angle)
        ratios.append(s.motor_angles / N - s.load_angle)
    travel = np.ptp(angles)
    assert travel > 0.5
    assert np.max(np.abs(errors)) < 1e-4 * travel
    assert np.max(np.abs(ratios)) < 1e-4 * travel  # motor side = n × load side


def test_free_play_of_one_motor_with_the_load_held_is_two_alpha():
    """Load held by a huge inertia; motor 1 creeps slowly (viscous bearing) to one flank, then
    the other. Between its two rest positions lies 2α plus the elastic deflection 2·n·τ/k."""
    params = dataclasses.replace(TWIN_LIKE, load_inertia=1e6, motor_damping=1.0)
    plant = _plant(params)
    plant.reset(np.random.default_rng(0))
    tau = 0.01
    rest_z, rest_phi = [], []
    for sign in (1.0, -1.0):
        for _ in range(400):  # 0.05 rad/s: crosses the 5 mrad gap in 0.1 s, then rests
            m = plant.step(np.array([sign * tau, 0.0, 0.0, 0.0]))
        s = plant.state()
        assert abs(s.motor_velocities[0]) < 1e-5
        rest_z.append(s.backlash[0])
        rest_phi.append(m.motor_angles[0])
    deflection = 2 * N * tau / params.mesh_stiffness
    assert rest_z[0] - rest_z[1] - deflection == pytest.approx(2 * ALPHA, rel=1e-6)
    # What the encoder shows, motor side: n·2α to within two counts.
    q = SensorSpec().motor_resolution
    assert abs((rest_phi[0] - rest_phi[1]) - N * (2 * ALPHA + deflection)) <= 2 * q
    # The other pinions never touched a flank.
    assert np.all(np.abs(plant.state().backlash[1:]) < ALPHA)


def _kick_then_coast(plant: LumpedPlant, n_coast: int) -> np.ndarray:
    plant.reset(np.random.default_rng(0))
    for _ in range(20):  # unequal torques: rattle in the gaps, impacts, mesh oscillation
        plant.step(np.array([5.0, -3.0, 2.0, 4.0]))
    energies = [_energy(plant)]
    for _ in range(n_coast):
        plant.step(np.zeros(4))
        energies.append(_energy(plant))
    return np.array(energies)


def test_unforced_damped_train_never_gains_energy_and_loses_it():
    params = dataclasses.replace(TWIN_LIKE, mesh_damping=20.0, motor_damping=0.01, load_damping=0.01)
    e = _kick_then_coast(_plant(params), 3000)
    assert e[0] > 0.1
    assert np.max(np.diff(e)) <= 1e-6 * e[0]
    assert e[-1] < 0.8 * e[0]


def test_undamped_train_keeps_its_energy():
    """No damping anywhere: the symplectic step keeps the energy within a fraction of a per cent
    over 3000 mesh periods of impacts (explicit Euler would grow it without bound)."""
    params = dataclasses.replace(TWIN_LIKE, mesh_damping=0.0)
    e = _kick_then_coast(_plant(params), 3000)
    assert np.max(np.abs(e / e[0] - 1.0)) < 0.01


def test_no_blow_up_at_the_twin_stiffness_and_default_timestep():
    """Full-limit reversing torque sweeping 1→20 Hz for 2 s through the backlash: the state stays
    finite and no mesh deflects further than the spring could be compressed by the work a motor
    does across the whole gap (n·τ_max·2α) plus twice the static deflection of its torque."""
    plant = _plant()
    plant.reset(np.random.default_rng(0))
    assert plant.internal_timestep * math.sqrt(1e6 * (1 / 0.05 + 4 / 1.0)) <= 0.1 + 1e-12
    phase = np.array([0.0, 0.5, 1.0, 1.5])
    worst = 0.0
    for k in range(2000):
        t = k * PERIOD
        freq_phase = 2 * math.pi * (1.0 * t + 0.5 * 19.0 * t**2 / 2.0)  # 1 → 20 Hz over 2 s
        plant.step(10.0 * np.sin(freq_phase + phase))
        worst = max(worst, float(np.max(np.abs(plant.state().backlash) - ALPHA)))
    assert np.all(np.isfinite(plant.state().backlash))
    load_torque = N * 10.0
    k = TWIN_LIKE.mesh_stiffness
    bound = math.sqrt(2 * load_torque * 2 * ALPHA / k) + 2 * load_torque / k
    assert 0.0 < worst < bound


def test_divergence_is_reported_with_time_and_place():
    plant = _plant()
    plant.reset(np.random.default_rng(0))
    plant.step(np.zeros(4))
    with pytest.raises(PlantDivergedError, match=r"diverged by t=0\.002000 s at motor1 mesh") as info:
        plant.step(np.array([np.nan, 0.0, 0.0, 0.0]))
    assert info.value.time == pytest.approx(2e-3) and info.value.where == "motor1 mesh"


def test_torque_limit_clips_the_command():
    a, b = _plant(torque_limit=2.0), _plant(torque_limit=2.0)
    a.reset(np.random.default_rng(0))
    b.reset(np.random.default_rng(0))
    for _ in range(50):
        a.step(np.array([100.0, -100.0, 2.0, -0.5]))
        b.step(np.array([2.0, -2.0, 2.0, -0.5]))
    np.testing.assert_array_equal(a.state().motor_torque, [2.0, -2.0, 2.0, -0.5])
    np.testing.assert_array_equal(a.state().motor_angles, b.state().motor_angles)


@pytest.mark.parametrize("model", ["stribeck", "lugre"])
def test_motor_friction_in_the_loop_sets_the_motor_side_steady_speed(model):
    """A free motor (gap wider than its travel) under τ > T_c settles at φ̇ = (τ − T_c)/b,
    motor side: the friction is evaluated on the motor side inside the compiled loop."""
    params = dataclasses.replace(TWIN_LIKE, backlash_half_width=100.0)
    friction = FrictionSpec(model=model, coulomb=0.05, static=0.08, viscous=0.01)
    plant = _plant(params, friction_motor=friction)
    plant.reset(np.random.default_rng(0))
    for _ in range(2000):  # 10 time constants J_rotor/b = 0.2 s
        plant.step(np.array([0.09, -0.09, 0.03, 0.0]))
    s = plant.state()
    np.testing.assert_allclose(s.motor_velocities[:2], [4.0, -4.0], rtol=1e-3)
    # Below breakaway: LuGre sticks, the regularised law creeps slower than v_eps.
    assert abs(s.motor_velocities[2]) < friction.smoothing_velocity
    assert s.load_velocity == 0.0


def test_load_friction_and_extra_load_torque_set_the_load_steady_speed():
    params = dataclasses.replace(TWIN_LIKE, backlash_half_width=100.0, load_inertia=0.1)
    friction = FrictionSpec(model="stribeck", coulomb=0.5, static=0.8, viscous=0.25)
    plant = _plant(params, friction_load=friction)
    plant.reset(np.random.default_rng(0))
    for _ in range(4000):
        plant.step(np.zeros(4), extra_load_torque=1.0)
    assert plant.state().load_velocity == pytest.approx((1.0 - 0.5) / 0.25, rel=1e-3)


def test_disturbances_are_added_on_their_own_side():
    """A motor disturbance acts exactly like the same motor-side command; a load disturbance
    exactly like the same extra load torque."""
    disturbed = _plant(disturbance=DisturbanceSpec(motor_constant=0.3, load_constant=-0.7))
    commanded = _plant()
    disturbed.reset(np.random.default_rng(0))
    commanded.reset(np.random.default_rng(0))
    for _ in range(300):
        disturbed.step(np.zeros(4))
        commanded.step(np.full(4, 0.3), extra_load_torque=-0.7)
    np.testing.assert_allclose(disturbed.state().motor_angles, commanded.state().motor_angles, rtol=1e-12)
    assert disturbed.state().load_angle == pytest.approx(commanded.state().load_angle, rel=1e-12)
    assert np.all(disturbed.state().motor_angles > 0)


def test_same_seed_same_run_different_seed_different_and_reset_repeats():
    plant = _plant(
        disturbance=DisturbanceSpec(noise_std=0.5, load_amplitude=0.2, load_frequency=3.0),
        sensors=SensorSpec(motor_noise_std=1e-4, load_noise_std=1e-5),
    )

    def run(seed):
        plant.reset(np.random.default_rng(seed))
        out = [plant.step(np.full(4, 0.2)) for _ in range(100)]
        return np.array([np.append(m.motor_angles, m.load_angle) for m in out])

    first = run(1)
    np.testing.assert_array_equal(first, run(1))
    assert not np.array_equal(first, run(2))


def test_unilateral_contact_never_pulls():
    plant = _plant(unilateral_contact=True)
    plant.reset(np.random.default_rng(0))
    for k in range(500):
        plant.step(10.0 * np.sign(np.sin(2 * math.pi * 10 * k * PERIOD + np.arange(4))))
        s = plant.state()
        assert np.all(s.mesh_torque * s.backlash >= 0.0)


def test_internal_step_resolves_the_mesh_mode_and_divides_the_physics_step():
    plant = _plant()
    limit = internal_timestep_limit(
        TWIN_LIKE, friction_motor=FrictionSpec(), friction_load=FrictionSpec()
    )
    assert plant.internal_timestep <= limit
    m = plant.physics_timestep / plant.internal_timestep
    assert m == pytest.approx(round(m)) and plant.internal_timestep > limit * (1 - 1 / m) - 1e-15
    # Halving the internal step leaves the trajectory where it was (it is resolved).
    fine = _plant(physics_timestep=PERIOD / 2 / round(2 * m))
    assert fine.internal_timestep < 0.51 * plant.internal_timestep
    for p in (plant, fine):
        p.reset(np.random.default_rng(0))
        for k in range(300):
            p.step(5.0 * np.sin(2 * math.pi * 5 * k * PERIOD + np.arange(4)))
    assert plant.state().load_angle == pytest.approx(fine.state().load_angle, rel=1e-3)


def test_timing_and_limits_are_checked():
    with pytest.raises(
        ValueError,
        match=r"^control_period must be a whole multiple of physics_timestep, got "
        r"control_period=0\.001 and physics_timestep=0\.0003$",
    ):
        _plant(physics_timestep=3e-4)
    with pytest.raises(ValueError, match=r"^lumped\.torque_limit must be > 0, got 0\.0$"):
        _plant(torque_limit=0.0)
    plant = _plant()
    with pytest.raises(RuntimeError, match=r"reset\(rng\) must be called"):
        plant.step(np.zeros(4))
    plant.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"^motor_torque must have shape \(4,\), got \(3,\)$"):
        plant.step(np.zeros(3))
