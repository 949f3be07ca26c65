"""What every :class:`mms_twin.plant.base.Plant` must do, checked by running it (a runtime
Protocol check only looks at attribute names). Used by the twin's and the lumped plant's tests."""

from __future__ import annotations

import numpy as np

from mms_twin.control.base import Measurement
from mms_twin.plant.base import PlantState


def _measurements(plant, torques, *, seed: int, extra: float = 0.0) -> list[Measurement]:
    out = [plant.reset(np.random.default_rng(seed))]
    out += [plant.step(t, extra_load_torque=extra) for t in torques]
    return out


def check_plant_contract(plant, *, torque_limit: float, ticks: int = 40) -> None:
    """Run ``plant`` a few control periods and check the Plant protocol's promises.

    - ``control_period`` is a whole multiple of ``physics_timestep``; ``backlash`` > 0.
    - ``reset(rng)`` starts at t = 0 at rest, mid-gap; ``step`` advances one control period and
      returns the sensors' :class:`Measurement` (shape-(4,) motor arrays).
    - ``state()`` is the ground truth: ``motor_torque`` is the command clipped to the limit,
      ``backlash`` is motor_angle/n - load_angle.
    - A positive torque on every motor turns the load positively; a positive
      ``extra_load_torque`` adds to that.
    - All randomness comes from the generator given to ``reset``: the same seed replays the same
      measurements exactly.
    """
    ratio = plant.control_period / plant.physics_timestep
    assert ratio >= 1 and abs(ratio - round(ratio)) < 1e-9
    assert plant.backlash > 0 and plant.gear_ratio > 0

    first = plant.reset(np.random.default_rng(0))
    assert isinstance(first, Measurement) and first.time == 0.0
    rest = plant.state()
    assert isinstance(rest, PlantState) and rest.load_velocity == 0.0
    np.testing.assert_array_equal(rest.motor_velocities, 0.0)
    assert np.all(np.abs(rest.backlash) < plant.backlash / 2)

    command = np.array([0.4, 0.3, 0.5, 2.0]) * torque_limit  # motor 4 beyond the limit
    drive = [command] * ticks
    ms = [first] + [plant.step(t) for t in drive]
    state = plant.state()
    assert ms[-1].time == state.time
    np.testing.assert_allclose(state.time, ticks * plant.control_period, rtol=1e-12)
    for m in ms:
        assert m.motor_angles.shape == (4,) and m.motor_velocities.shape == (4,)
    np.testing.assert_array_equal(state.motor_torque, np.clip(command, -torque_limit, torque_limit))
    np.testing.assert_allclose(
        state.backlash, state.motor_angles / plant.gear_ratio - state.load_angle, rtol=0, atol=1e-12
    )
    assert state.load_angle > 0 and state.load_velocity > 0
    pushed_angle = state.load_angle

    again = _measurements(plant, drive, seed=0)
    assert [m.load_angle for m in again] == [m.load_angle for m in ms]
    assert all(np.array_equal(a.motor_angles, b.motor_angles) for a, b in zip(again, ms, strict=True))

    _measurements(plant, drive, seed=0, extra=5.0 * torque_limit)
    assert plant.state().load_angle > pushed_angle
