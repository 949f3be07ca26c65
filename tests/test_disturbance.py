"""Disturbance torques: the deterministic terms as specified, noise with the stated statistics,
randomness only from the reset rng."""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest

from mms_twin.plant.disturbance import Disturbance, DisturbanceSpec

PERIOD = 1e-3


def _run(spec: DisturbanceSpec, seed: int, n: int, dt: float = PERIOD):
    d = Disturbance(spec)
    d.reset(np.random.default_rng(seed))
    loads, motors = [], []
    for k in range(n):
        load, motor = d.torques(k * dt)
        loads.append(load)
        motors.append(motor)
    return np.array(loads), np.array(motors)


def test_default_spec_is_silent():
    loads, motors = _run(DisturbanceSpec(), 0, 100)
    assert np.all(loads == 0.0) and np.all(motors == 0.0)
    assert motors.shape == (100, 4)


def test_constant_and_sinusoid_have_the_specified_level_amplitude_and_period():
    spec = DisturbanceSpec(
        load_constant=0.3,
        load_amplitude=2.0,
        load_frequency=5.0,
        motor_constant=-0.1,
        motor_amplitude=0.4,
        motor_frequency=10.0,
    )
    loads, motors = _run(spec, 1, 1000)  # 1 s: 5 load periods, 10 motor periods
    assert loads.mean() == pytest.approx(0.3, abs=1e-9)
    assert (loads.max() - loads.min()) / 2 == pytest.approx(2.0, rel=1e-3)
    np.testing.assert_allclose(loads[200:], loads[:-200], atol=1e-9)  # 0.2 s period
    np.testing.assert_allclose(motors.mean(axis=0), -0.1, atol=1e-9)
    np.testing.assert_allclose((motors.max(axis=0) - motors.min(axis=0)) / 2, 0.4, rtol=1e-3)
    np.testing.assert_allclose(motors[100:], motors[:-100], atol=1e-9)
    # Each motor its own random phase.
    assert len(set(np.round(motors[0], 9))) == 4


def test_same_seed_same_torques_different_seed_different():
    spec = DisturbanceSpec(load_amplitude=1.0, load_frequency=3.0, motor_amplitude=1.0,
                           motor_frequency=3.0, noise_std=0.5)
    a = _run(spec, 7, 200)
    b = _run(spec, 7, 200)
    c = _run(spec, 8, 200)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])


@pytest.mark.parametrize("dt", [PERIOD, PERIOD / 10])
def test_noise_has_the_stated_std_and_bandwidth_at_any_call_rate(dt):
    spec = DisturbanceSpec(noise_std=0.5, noise_bandwidth=50.0)
    loads, _ = _run(spec, 3, 40000 if dt == PERIOD else 200000, dt)
    # ~12 000 correlation times in the record: the std is known to ~1 %.
    assert loads.std() == pytest.approx(0.5, rel=0.05)
    assert abs(loads.mean()) < 0.05
    lag = round(2e-3 / dt)  # first-order low-pass: autocorrelation exp(-2π f_c τ)
    rho = np.corrcoef(loads[:-lag], loads[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-2 * math.pi * 50.0 * 2e-3), abs=0.03)


def test_noise_is_on_the_load_only():
    _, motors = _run(DisturbanceSpec(noise_std=1.0), 0, 50)
    assert np.all(motors == 0.0)


def test_misuse_is_refused():
    d = Disturbance(DisturbanceSpec(noise_std=1.0))
    with pytest.raises(RuntimeError, match=r"reset\(rng\) must be called"):
        d.torques(0.0)
    d.reset(np.random.default_rng(0))
    d.torques(1.0)
    with pytest.raises(ValueError, match=r"^disturbance time must not decrease, got 0.5 after 1.0$"):
        d.torques(0.5)


def test_spec_validation_names_field_rule_and_value():
    with pytest.raises(ValueError, match=r"^disturbance\.load_amplitude must be >= 0, got -1\.0$"):
        DisturbanceSpec(load_amplitude=-1.0)
    with pytest.raises(ValueError, match=r"^disturbance\.noise_bandwidth must be > 0, got 0\.0$"):
        DisturbanceSpec(noise_bandwidth=0.0)
    with pytest.raises(ValueError, match=r"^disturbance\.load_constant must be finite, got nan$"):
        DisturbanceSpec(load_constant=float("nan"))
    with pytest.raises(pydantic.ValidationError, match="load_freq"):
        pydantic.TypeAdapter(DisturbanceSpec).validate_python({"load_freq": 1.0})


@pytest.mark.parametrize("spec", [
    DisturbanceSpec(),
    DisturbanceSpec(load_constant=0.1, motor_constant=-0.02),
    DisturbanceSpec(load_constant=0.05, load_amplitude=0.3, load_frequency=1.0),  # evaluated in the block
    DisturbanceSpec(load_amplitude=0.3, load_frequency=1.0, motor_amplitude=0.01, motor_frequency=3.0),
    DisturbanceSpec(load_amplitude=0.3, load_frequency=1.0, noise_std=0.05, noise_bandwidth=20.0),
])
def test_a_block_gives_the_bits_and_draws_of_one_call_per_period(spec):
    """What the compiled loop draws before a block of periods (run/fused.py) is what the
    periods would have drawn one by one, and the disturbance goes on from the same place."""
    one = Disturbance(spec)
    one.reset(np.random.default_rng(3))
    block = Disturbance(spec)
    block.reset(np.random.default_rng(3))
    times = [k * PERIOD for k in range(250)]
    singles = [one.torques(t) for t in times]
    load, motor = block.block(times)
    assert np.array_equal(load, [s[0] for s in singles])
    assert np.array_equal(motor, np.array([s[1] for s in singles]))
    after_one, after_block = one.torques(0.25), block.torques(0.25)
    assert after_one[0] == after_block[0] and np.array_equal(after_one[1], after_block[1])


def test_a_snapshot_puts_the_disturbance_and_its_generator_back():
    d = Disturbance(DisturbanceSpec(load_amplitude=0.3, load_frequency=1.0, noise_std=0.05))
    d.reset(np.random.default_rng(5))
    d.block([0.0, 0.001])
    saved = d.snapshot()
    first = d.block([0.002, 0.003])
    d.restore(saved)
    again = d.block([0.002, 0.003])
    assert np.array_equal(first[0], again[0]) and first[0][0] != first[0][1]
