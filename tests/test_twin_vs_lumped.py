"""The MuJoCo twin and the lumped plant of docs/method.md §1, with the parameters identified on the
twin, fed the same open-loop torques, give the same load trajectory and the same backlash motion.

Profile: tau_i(t) = A_i·cos(2π·2 Hz·t), A = 2.5·(1.0, 0.9, 1.1, 1.0) N·m (half the rated torque,
unequal so the meshes share the load unevenly), 1.5 s: six torque reversals, at each of which
every pinion crosses its whole gap, and three reversals of the load's motion.

Tolerances, and why they are the right ones
-------------------------------------------
Measured with the committed identification (b_x = 0.0093 N·m·s/rad of loaded-mesh loss in
``motor_damping``, :mod:`mms_twin.plant.identify`), frictionless / Stribeck.

* **Load angle within 0.5 % of its travel** (measured 0.31 % / 0.17 %). Under open-loop torque
  drive the load angle integrates every momentum difference twice, so it is the most
  demanding comparison there is. What is left is twin physics one viscous number cannot
  carry: the meshes' loss grows with the torque they carry rather than with speed alone (its
  equivalent is fitted on an equal-torque drive, this profile shares the load unevenly and
  adds friction), and the faceted flanks transmit at a slightly varying instantaneous ratio.
  0.5 % leaves ~1.6x room over the worst case for the chaotic detail of the contact, and is
  what the lumped model reaches only with the identified loss: **without it (bearing damping
  alone) the error is 0.88 % / 0.52 %**, so the test also asserts that dropping it makes the
  error at least 1.5x larger (measured 2.8x / 3.1x).
* **Load angle cannot test the backlash**: with torque drive, the gap moves the load by only
  ~α·4J_i/J_total ≈ 0.2 mrad, 0.03 % of the travel (a gearless lumped model is at 0.34 % /
  0.23 %). So the backlash is checked where it shows: the mesh states z_i = θ_i − θ_m agree
  within 0.4·α (measured 0.33·α / 0.26·α), where the gearless model is off by more than α
  (1.27·α); and each crossing of the gap's middle happens within one control period (the
  sampling; measured at most 1) of the twin's, where the gearless model crosses ≥ 5 ms early
  (measured 11 ms).
* **Load velocity within 2.5 % of its peak** (measured 1.84 % / 1.77 %, the same with or without
  the mesh loss): the impact transient at each re-engagement, whose shape depends on the
  twin's contact model (one fitted damping c stands for it in the lumped model); ~1.4x room.

Randomness: both plants spawn a disturbance and a sensor generator from the reset rng in the
same order, so with one seed they feed the same disturbance torques and encoder noise
(checked on what each plant feeds, not on trajectories, which differ by the tolerances above).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mms_twin.plant.disturbance import Disturbance, DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.identify import (
    DEFAULT_IDENTIFIED_PATH,
    IdentificationReport,
    identify,
    load_identified,
)
from mms_twin.plant.lumped import LumpedPlant
from mms_twin.plant.sensors import Encoders, SensorSpec
from mms_twin.plant.twin import TwinPlant

PERIOD = 1e-3
N_PERIODS = 1500
AMPLITUDE = 2.5 * np.array([1.0, 0.9, 1.1, 1.0])
FREQUENCY = 2.0

FRICTIONS = {
    "frictionless": (FrictionSpec(), FrictionSpec()),
    "stribeck": (
        FrictionSpec(model="stribeck", coulomb=0.02, static=0.03, viscous=1e-3, smoothing_velocity=0.05),
        FrictionSpec(model="stribeck", coulomb=0.3, static=0.45, viscous=1e-2, smoothing_velocity=0.05),
    ),
}


@pytest.fixture(scope="module")
def identified() -> tuple[GearTrainSpec, IdentificationReport]:
    geometry = GearTrainSpec()
    if DEFAULT_IDENTIFIED_PATH.is_file():
        report = load_identified(DEFAULT_IDENTIFIED_PATH)
        if report.geometry_spec() == geometry:
            return geometry, report
    return geometry, identify(geometry)


def _run(plant) -> np.ndarray:
    """Rows (load_angle, load_velocity, z_1..z_4) at the end of each control period."""
    plant.reset(np.random.default_rng(0))
    rows = np.empty((N_PERIODS, 6))
    for k in range(N_PERIODS):
        plant.step(AMPLITUDE * math.cos(2 * math.pi * FREQUENCY * k * PERIOD))
        s = plant.state()
        rows[k, 0] = s.load_angle
        rows[k, 1] = s.load_velocity
        rows[k, 2:] = s.backlash
    return rows


def _middle_crossings(z: np.ndarray) -> list[np.ndarray]:
    """Per motor, the control periods at which z_i changes sign (crosses the gap's middle)."""
    return [np.nonzero(np.diff(np.sign(z[:, i])) != 0)[0] for i in range(z.shape[1])]


@pytest.mark.parametrize("friction", list(FRICTIONS))
def test_twin_and_identified_lumped_plant_agree(identified, friction):
    geometry, report = identified
    params = report.lumped
    friction_motor, friction_load = FRICTIONS[friction]
    common = dict(
        control_period=PERIOD,
        friction_motor=friction_motor,
        friction_load=friction_load,
        disturbance=DisturbanceSpec(),
        sensors=SensorSpec(),
        torque_limit=5.0,
    )
    twin = _run(TwinPlant(geometry, **common))
    lumped = _run(LumpedPlant(params, physics_timestep=geometry.physics_timestep, **common))
    gearless = _run(
        LumpedPlant(
            dataclasses.replace(params, backlash_half_width=0.0),
            physics_timestep=geometry.physics_timestep,
            **common,
        )
    )
    lossless = _run(  # bearing damping only: the loaded meshes' loss left out
        LumpedPlant(
            dataclasses.replace(params, motor_damping=report.bearing_motor_damping),
            physics_timestep=geometry.physics_timestep,
            **common,
        )
    )
    alpha = params.backlash_half_width

    travel = np.ptp(twin[:, 0])
    assert travel > 0.3
    angle_error = np.max(np.abs(lumped[:, 0] - twin[:, 0]))
    assert angle_error < 0.005 * travel
    assert np.max(np.abs(lossless[:, 0] - twin[:, 0])) > 1.5 * angle_error

    peak_speed = np.max(np.abs(twin[:, 1]))
    assert np.max(np.abs(lumped[:, 1] - twin[:, 1])) < 0.025 * peak_speed

    # Every pinion really crossed its gap at every torque reversal.
    assert np.max(twin[:, 2:]) > alpha and np.min(twin[:, 2:]) < -alpha
    assert np.max(np.abs(lumped[:, 2:] - twin[:, 2:])) < 0.4 * alpha
    assert np.max(np.abs(gearless[:, 2:] - twin[:, 2:])) > alpha

    for t_twin, t_lumped, t_gearless in zip(
        _middle_crossings(twin[:, 2:]),
        _middle_crossings(lumped[:, 2:]),
        _middle_crossings(gearless[:, 2:]),
        strict=True,
    ):
        assert len(t_twin) == 6
        assert len(t_lumped) == len(t_twin)
        assert np.max(np.abs(t_lumped - t_twin)) <= 1
        assert len(t_gearless) == len(t_twin) and np.min(np.abs(t_gearless - t_twin)) >= 5


class _RecordingGenerator:
    """Passes every draw of ``rng`` through, keeping the normal draws (the encoder noise)."""

    def __init__(self, rng: np.random.Generator, log: list[np.ndarray]) -> None:
        self._rng = rng
        self._log = log

    def standard_normal(self, size=None):
        value = self._rng.standard_normal(size)
        self._log.append(np.atleast_1d(np.copy(value)))
        return value

    def __getattr__(self, name):
        return getattr(self._rng, name)


def _fed(plant, monkeypatch, seed: int, n_periods: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """(disturbance torques, encoder noise draws) ``plant`` feeds itself over ``n_periods``
    zero-torque periods after ``reset(default_rng(seed))``: rows (load, motor1..4) N·m, and
    the standard-normal draws the encoders took, in order."""
    torques: list[np.ndarray] = []
    noise: list[np.ndarray] = []
    original_torques, original_reset = Disturbance.torques, Encoders.reset

    def recording_torques(self, time):
        load, motor = original_torques(self, time)
        torques.append(np.r_[load, motor])
        return load, motor

    def recording_reset(self, rng, **kwargs):
        return original_reset(self, _RecordingGenerator(rng, noise), **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(Disturbance, "torques", recording_torques)
        patch.setattr(Encoders, "reset", recording_reset)
        plant.reset(np.random.default_rng(seed))
        for _ in range(n_periods):
            plant.step(np.zeros(4))
    return np.array(torques), np.concatenate(noise)


def test_same_seed_same_disturbance_and_sensor_noise_on_both_plants(identified, monkeypatch):
    """Reset with one seed, the twin and the lumped plant feed themselves the same disturbance
    torques (random phases and band-limited noise) and the same encoder noise draws; another
    seed changes both (so the comparison can fail)."""
    geometry, report = identified
    common = dict(
        control_period=PERIOD,
        friction_motor=FrictionSpec(),
        friction_load=FrictionSpec(),
        disturbance=DisturbanceSpec(
            load_amplitude=0.3, load_frequency=3.0, motor_amplitude=0.05, motor_frequency=7.0,
            noise_std=0.2, noise_bandwidth=50.0,
        ),
        sensors=SensorSpec(motor_noise_std=1e-4, load_noise_std=1e-5),
        torque_limit=5.0,
    )  # fmt: skip
    twin = TwinPlant(geometry, **common)
    lumped = LumpedPlant(report.lumped, physics_timestep=geometry.physics_timestep, **common)
    twin_torques, twin_noise = _fed(twin, monkeypatch, seed=7)
    lumped_torques, lumped_noise = _fed(lumped, monkeypatch, seed=7)
    assert twin_torques.shape == (30, 5) and twin_noise.size == 31 * 5  # reset + 30 reads
    np.testing.assert_array_equal(twin_torques, lumped_torques)
    np.testing.assert_array_equal(twin_noise, lumped_noise)
    other_torques, other_noise = _fed(lumped, monkeypatch, seed=8)
    assert not np.any(other_torques == twin_torques)
    assert not np.any(other_noise == twin_noise)
