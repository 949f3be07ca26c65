"""Reference signals: derivatives consistent with the angle, continuity, validation."""

from __future__ import annotations

import numpy as np
import pytest

from mms_twin.run.reference import (
    MultiSineReference,
    RampHoldReference,
    SCurveReference,
    SineReference,
)

T = np.arange(0.0, 8.0, 1e-4)
ALL = [SineReference(), MultiSineReference(), SCurveReference(), RampHoldReference()]


@pytest.mark.parametrize("ref", ALL, ids=lambda r: r.kind)
def test_velocity_is_the_derivative_of_the_angle(ref):
    angle, velocity, _ = ref.sample(T)
    # integrate the velocity back (trapezoids) and compare with the angle itself
    rebuilt = angle[0] + np.concatenate(([0.0], np.cumsum(0.5 * (velocity[1:] + velocity[:-1]) * 1e-4)))
    assert np.max(np.abs(rebuilt - angle)) < 1e-6


@pytest.mark.parametrize("ref", ALL, ids=lambda r: r.kind)
def test_acceleration_is_the_derivative_of_the_velocity(ref):
    _, velocity, acceleration = ref.sample(T)
    rebuilt = velocity[0] + np.concatenate(
        ([0.0], np.cumsum(0.5 * (acceleration[1:] + acceleration[:-1]) * 1e-4))
    )
    assert np.max(np.abs(rebuilt - velocity)) < 1e-4


def test_paper_sine_is_half_sin_pi_t_over_two():
    angle, velocity, _ = SineReference().sample(T)
    assert np.allclose(angle, 0.5 * np.sin(np.pi * T / 2))
    assert np.allclose(velocity, 0.5 * np.pi / 2 * np.cos(np.pi * T / 2))


def test_scurve_reaches_each_position_and_rests_there():
    ref = SCurveReference(positions=(0.0, 0.4, -0.1), move_starts=(1.0, 4.0), move_time=1.5)
    angle, velocity, acceleration = ref.sample(np.array([0.5, 2.5, 3.9, 5.5, 7.0]))
    assert np.allclose(angle, [0.0, 0.4, 0.4, -0.1, -0.1])
    assert np.allclose(velocity[[0, 1, 2, 4]], 0.0) and np.allclose(acceleration[[0, 1, 2, 4]], 0.0)


def test_ramp_hold_passes_through_its_holds_and_bounds_acceleration():
    ref = RampHoldReference(times=(0.5, 2.0, 4.0, 5.5), angles=(0.0, 0.3, 0.3, 0.0), blend=0.2)
    angle, velocity, acceleration = ref.sample(T)
    hold = (T > 2.2) & (T < 3.8)
    assert np.allclose(angle[hold], 0.3) and np.allclose(velocity[hold], 0.0)
    ramp_speed = 0.3 / 1.5
    assert np.max(np.abs(velocity)) == pytest.approx(ramp_speed, rel=1e-9)
    assert np.max(np.abs(acceleration)) <= ramp_speed / 0.2 + 1e-9


@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: SineReference(frequency=0.0), r"reference.frequency must be > 0, got 0.0"),
        (lambda: MultiSineReference(amplitudes=(1.0,), frequencies=(1.0, 2.0)), r"equal length, got 1 and 2"),
        (lambda: SCurveReference(positions=(0.0, 1.0), move_starts=(0.0, 1.0)), r"one more entry"),
        (lambda: SCurveReference(move_starts=(0.5, 1.0), move_time=1.5), r"at least move_time=1.5 s apart"),
        (lambda: RampHoldReference(times=(0.0, 0.1), angles=(0.0, 1.0), blend=0.2), r"increase by at least blend"),
    ],
)
def test_bad_references_are_refused_with_the_field_named(factory, match):
    with pytest.raises(ValueError, match=match):
        factory()
