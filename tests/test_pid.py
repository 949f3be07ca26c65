"""The ``pid`` baseline: tracking, anti-windup, derivative on measurement, same command to all."""

from __future__ import annotations

import numpy as np
import pytest
from _control_plant import ReducedPlant, ReducedPlantSpec, run_closed_loop

from mms_twin.control.base import Measurement, Reference
from mms_twin.control.pid import PIDController, PIDParams

T = 1.0e-3
STIFF = ReducedPlantSpec(mesh_stiffness=1e6, mesh_damping=50.0, physics_timestep=2e-5)


def _pid(spec=STIFF, **kw):
    return PIDController(PIDParams(**kw), design=spec.design(), control_period=T)


def test_tracks_the_sine_with_the_same_command_on_every_motor():
    run = run_closed_loop(_pid(), ReducedPlant(STIFF), 4.0)
    late = run.window(1.0)
    assert np.sqrt(np.mean(run.error[late] ** 2)) < 1e-3
    assert np.all(run.motor_torque == run.motor_torque[:, :1])
    assert np.all(run.bias_torque == 0.0)


def _step(reference_angle):
    return lambda t: Reference(angle=reference_angle, velocity=0.0, acceleration=0.0)


def test_back_calculation_limits_windup_under_saturation():
    # A 0.3 rad step with a weak drive saturates for a long time; without anti-windup
    # (huge tracking time) the integrator winds up and the load overshoots far more.
    spec = ReducedPlantSpec(mesh_stiffness=1e6, mesh_damping=50.0, physics_timestep=2e-5,
                            torque_limit=0.5)
    overshoot = {}
    for tt in (0.02, 1e9):
        run = run_closed_loop(_pid(spec, tracking_time=tt), ReducedPlant(spec), 3.0,
                              reference=_step(0.3))
        assert run.signals["saturated"].max() == 1.0
        overshoot[tt] = -np.min(run.error)  # error = θ_m − y_d
    assert overshoot[0.02] < 0.5 * overshoot[1e9]


def test_a_reference_angle_step_gives_no_derivative_kick():
    c = _pid()
    m = Measurement(time=0.0, motor_angles=np.zeros(4), motor_velocities=np.zeros(4),
                    load_angle=0.0, load_velocity=0.0)
    c.step(m, Reference(0.0, 0.0))
    out = c.step(m, Reference(0.01, 0.0))
    assert out.signals["error_rate"] == 0.0
    # the step enters only through Kp (the integral has seen one tick of it, the derivative none)
    kp = PIDParams().kp
    assert out.signals["command"] == pytest.approx(kp * 0.01, rel=1e-9)


def test_reset_restarts_identically():
    c = _pid()
    a = run_closed_loop(c, ReducedPlant(STIFF), 0.5)
    b = run_closed_loop(c, ReducedPlant(STIFF), 0.5)
    np.testing.assert_array_equal(a.motor_torque, b.motor_torque)


def test_invalid_gain_is_rejected():
    with pytest.raises(ValueError) as err:
        PIDParams(kp=-1.0)
    assert str(err.value) == "pid.kp must be >= 0, got -1.0"
