"""Encoders: whole counts, error below one count, noise with the stated std, velocity from counts,
determinism from the rng, copies out."""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest

from mms_twin.plant.sensors import Encoders, SensorSpec

PERIOD = 1e-3


def _encoders(spec: SensorSpec = SensorSpec(), seed: int = 0) -> Encoders:
    e = Encoders(spec, PERIOD)
    e.reset(np.random.default_rng(seed), time=0.0, motor_angles=np.zeros(4), load_angle=0.0)
    return e


def test_noise_free_reading_is_whole_counts_within_one_count_below_truth():
    spec = SensorSpec()
    e = _encoders(spec)
    rng = np.random.default_rng(1)
    for k in range(500):
        motor = rng.uniform(-300.0, 300.0, 4)
        load = float(rng.uniform(-60.0, 60.0))
        m = e.read(time=k * PERIOD, motor_angles=motor, load_angle=load)
        q_m, q_l = spec.motor_resolution, spec.load_resolution
        err_m = motor - m.motor_angles
        err_l = load - m.load_angle
        assert np.all(err_m > -1e-9 * q_m) and np.all(err_m < q_m * (1 + 1e-9))
        assert -1e-9 * q_l < err_l < q_l * (1 + 1e-9)
        counts = m.motor_angles / q_m
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
        assert m.load_angle / q_l == pytest.approx(round(m.load_angle / q_l), abs=1e-6)


def test_noise_has_the_stated_std():
    spec = SensorSpec(motor_noise_std=1e-3, load_noise_std=2e-4)
    e = _encoders(spec, seed=2)
    motor = np.array([0.1, -2.0, 3.3, 40.0])
    readings = [e.read(time=k * PERIOD, motor_angles=motor, load_angle=0.7) for k in range(20000)]
    err_m = np.array([r.motor_angles for r in readings]) - motor
    err_l = np.array([r.load_angle for r in readings]) - 0.7
    # Noise before the floor: std adds the count's uniform q²/12, mean shifts by -q/2.
    q_m, q_l = spec.motor_resolution, spec.load_resolution
    np.testing.assert_allclose(err_m.std(axis=0), math.hypot(1e-3, q_m / math.sqrt(12)), rtol=0.03)
    assert err_l.std() == pytest.approx(math.hypot(2e-4, q_l / math.sqrt(12)), rel=0.03)
    np.testing.assert_allclose(err_m.mean(axis=0), -q_m / 2, atol=4 * 1e-3 / math.sqrt(20000))


def test_velocity_is_count_difference_over_the_period():
    spec = SensorSpec()
    e = _encoders(spec)
    speed = np.array([1.0, -3.0, 0.01, 250.0])  # motor side, rad/s
    readings = [
        e.read(time=k * PERIOD, motor_angles=speed * k * PERIOD, load_angle=0.2 * k * PERIOD)
        for k in range(1, 1001)
    ]
    vel = np.array([r.motor_velocities for r in readings])
    angles = np.array([r.motor_angles for r in readings])
    np.testing.assert_allclose(vel[1:], np.diff(angles, axis=0) / PERIOD, rtol=1e-12, atol=1e-9)
    # Each reading within one count per period of the truth; the mean exact to a count per run.
    assert np.all(np.abs(vel - speed) <= spec.motor_resolution / PERIOD * (1 + 1e-9))
    np.testing.assert_allclose(vel.mean(axis=0), speed, atol=spec.motor_resolution / (1000 * PERIOD) * 1.01)
    load_vel = np.array([r.load_velocity for r in readings])
    assert abs(load_vel.mean() - 0.2) <= spec.load_resolution / (1000 * PERIOD) * 1.01


def test_reset_reading_has_zero_velocity():
    e = Encoders(SensorSpec(), PERIOD)
    m = e.reset(np.random.default_rng(0), time=0.5, motor_angles=np.full(4, 1.0), load_angle=0.2)
    assert m.time == 0.5 and np.all(m.motor_velocities == 0.0) and m.load_velocity == 0.0
    assert np.all(np.abs(m.motor_angles - 1.0) < SensorSpec().motor_resolution)


def test_same_seed_same_readings_different_seed_different():
    spec = SensorSpec(motor_noise_std=1e-4, load_noise_std=1e-5)

    def run(seed):
        e = _encoders(spec, seed)
        return np.array(
            [
                np.append(r.motor_angles, r.load_angle)
                for r in (e.read(time=k * PERIOD, motor_angles=np.full(4, 0.3), load_angle=0.06) for k in range(50))
            ]
        )

    np.testing.assert_array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))


def test_readings_are_copies():
    e = _encoders()
    motor = np.array([0.1, 0.2, 0.3, 0.4])
    first = e.read(time=PERIOD, motor_angles=motor, load_angle=0.0)
    kept = first.motor_angles.copy()
    motor += 1.0
    second = e.read(time=2 * PERIOD, motor_angles=motor, load_angle=0.0)
    np.testing.assert_array_equal(first.motor_angles, kept)
    for a in (second.motor_angles, second.motor_velocities):
        assert not np.shares_memory(a, motor)
        assert not np.shares_memory(a, first.motor_angles)
        assert not np.shares_memory(a, first.motor_velocities)


def test_read_before_reset_is_refused():
    with pytest.raises(RuntimeError, match=r"reset\(rng, \.\.\.\) must be called"):
        Encoders(SensorSpec(), PERIOD).read(time=0.0, motor_angles=np.zeros(4), load_angle=0.0)


def test_spec_validation_names_field_rule_and_value():
    with pytest.raises(ValueError, match=r"^sensors\.motor_counts_per_rev must be an integer > 0, got 0$"):
        SensorSpec(motor_counts_per_rev=0)
    with pytest.raises(ValueError, match=r"^sensors\.load_counts_per_rev must be an integer > 0, got 1000\.5$"):
        SensorSpec(load_counts_per_rev=1000.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^sensors\.load_noise_std must be >= 0, got -1e-06$"):
        SensorSpec(load_noise_std=-1e-6)
    with pytest.raises(ValueError, match=r"^sensors\.control_period must be > 0, got 0\.0$"):
        Encoders(SensorSpec(), 0.0)
    with pytest.raises(pydantic.ValidationError, match="motor_counts"):
        pydantic.TypeAdapter(SensorSpec).validate_python({"motor_counts": 10})


@pytest.mark.parametrize("motor_std, load_std", [(2e-5, 3e-6), (2e-5, 0.0), (0.0, 3e-6), (0.0, 0.0)])
def test_noise_for_a_block_of_readings_is_drawn_as_reading_by_reading(motor_std, load_std):
    """The compiled loop draws a block's encoder noise at once (run/fused.py): the same values
    as one draw_noise per reading, and the generator left where those would leave it."""
    spec = SensorSpec(motor_noise_std=motor_std, load_noise_std=load_std)
    one, block = Encoders(spec, 1e-3), Encoders(spec, 1e-3)
    for enc in (one, block):
        enc.reset(np.random.default_rng(11), time=0.0, motor_angles=np.zeros(4), load_angle=0.0)
    singles = np.zeros((40, 5))
    for row in singles:
        one.draw_noise(row)
    drawn = np.zeros((40, 5))
    block.draw_noise_block(drawn)
    assert np.array_equal(drawn, singles)
    assert (np.count_nonzero(drawn[:, :4]) > 0) == (motor_std > 0) and (np.count_nonzero(drawn[:, 4]) > 0) == (load_std > 0)
    saved = block.snapshot()
    later = block._rng.standard_normal(2)
    block.restore(saved)
    assert np.array_equal(block._rng.standard_normal(2), later)
    assert np.array_equal(one._rng.standard_normal(2), later)
