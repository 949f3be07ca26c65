"""The five controllers, default parameters, on the lumped plant (docs/method.md §1) identified on the
twin, with the friction and load disturbance of ``scenarios/lumped_sine.toml``: each tracks the
paper's sine with bounded signals; ``proposed`` stays inside the default envelope."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mms_twin.control.base import DesignModel, Reference
from mms_twin.control.ppf import rho
from mms_twin.control.registry import CONTROLLER_NAMES, make_controller
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec
from mms_twin.plant.identify import DEFAULT_IDENTIFIED_PATH, load_identified
from mms_twin.plant.lumped import LumpedPlant
from mms_twin.plant.sensors import SensorSpec

T = 1.0e-3
DURATION = 6.0
ENVELOPE = (0.05, 2.0e-3, 2.0)  # rho0, rho_inf (rad), decay (1/s): the default scenario's
FRICTION_MOTOR = FrictionSpec(model="stribeck", coulomb=0.02, static=0.03, stribeck_velocity=0.5,
                              viscous=1e-3, smoothing_velocity=0.05)
FRICTION_LOAD = FrictionSpec(model="stribeck", coulomb=0.8, static=1.2, stribeck_velocity=0.05,
                             viscous=0.5, smoothing_velocity=0.005)
DISTURBANCE = DisturbanceSpec(load_amplitude=0.3, load_frequency=1.0)


def _reference(t: float) -> Reference:
    w = math.pi / 2
    return Reference(0.5 * math.sin(w * t), 0.5 * w * math.cos(w * t), -0.5 * w * w * math.sin(w * t))


@pytest.fixture(scope="module")
def lumped():
    return load_identified(DEFAULT_IDENTIFIED_PATH).lumped


def _run(name, lumped):
    plant = LumpedPlant(lumped, control_period=T, physics_timestep=5e-4,
                        friction_motor=FRICTION_MOTOR, friction_load=FRICTION_LOAD,
                        disturbance=DISTURBANCE, sensors=SensorSpec(), torque_limit=5.0)
    design = DesignModel(
        gear_ratio=lumped.gear_ratio, motor_inertia=lumped.motor_inertia,
        load_inertia=lumped.load_inertia, mesh_stiffness=lumped.mesh_stiffness,
        mesh_damping=lumped.mesh_damping, backlash_half_width=lumped.backlash_half_width,
        torque_limit=5.0,
    )
    controller = make_controller(name, None, design=design, control_period=T,
                                 rng=np.random.default_rng(1))
    meas = plant.reset(np.random.default_rng(1))
    n = int(round(DURATION / T))
    time, error = np.zeros(n), np.zeros(n)
    torque, bias = np.zeros((n, 4)), np.zeros((n, 4))
    signals_finite = True
    for k in range(n):
        out = controller.step(meas, _reference(meas.time))
        signals_finite &= all(math.isfinite(v) for v in out.signals.values())
        torque[k], bias[k] = out.motor_torque, out.bias_torque
        meas = plant.step(out.motor_torque)
        s = plant.state()
        time[k], error[k] = s.time, s.load_angle - _reference(s.time).angle
    return time, error, torque, bias, signals_finite


@pytest.fixture(scope="module")
def runs(lumped):
    return {name: _run(name, lumped) for name in CONTROLLER_NAMES}


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_tracks_the_sine_with_bounded_signals(runs, name):
    time, error, torque, _, finite = runs[name]
    late = time >= 1.0
    assert finite
    assert np.all(np.abs(torque) <= 5.0)
    assert np.sqrt(np.mean(error[late] ** 2)) < 1.0e-3  # well inside rho_inf = 2 mrad
    assert np.max(np.abs(error[late])) < 2.0e-3


def test_proposed_stays_inside_the_envelope_for_the_whole_run(runs):
    time, error, *_ = runs["proposed"]
    envelope = np.array([rho(t, *ENVELOPE) for t in time])
    assert np.all(np.abs(error) < envelope)


def test_switching_bias_uses_far_less_bias_impulse_than_constant(runs):
    energy = {n: np.sum(np.abs(runs[n][3])) * T for n in ("proposed", "dsc-chd-cbias")}
    assert 0 < energy["proposed"] < 0.3 * energy["dsc-chd-cbias"]
