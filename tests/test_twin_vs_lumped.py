"""The MuJoCo twin and the lumped plant of METHOD.md §1, with the parameters identified on the
twin, fed the same open-loop torques, give the same load trajectory and the same backlash motion.

Profile: tau_i(t) = A_i·cos(2π·2 Hz·t), A = 2.5·(1.0, 0.9, 1.1, 1.0) N·m (half the rated torque,
unequal so the meshes share the load unevenly), 1.5 s: six torque reversals, at each of which
every pinion crosses its whole gap, and three reversals of the load's motion.

Tolerances, and why they are the right ones
-------------------------------------------
* **Load angle within 1.5 % of its travel** (measured ~0.9 % frictionless, ~0.5 % with
  friction). Under open-loop torque drive the load angle integrates every momentum difference
  twice, so it is the most demanding comparison there is. The twin loses momentum, while its
  teeth are loaded, at a rate proportional to speed that the identified bearing dampings do
  not carry (the contact damping acting on the faceted flanks' normal motion, ours; a fit
  gives ≈0.012 N·m·s/rad load-referred, and adding it to the lumped model brings the error
  down to ~0.26 %). Its flanks also transmit at a slightly varying instantaneous ratio. Both
  effects are unidentified twin physics, not lumped-model errors, and they set the floor.
* **Load angle cannot test the backlash**: with torque drive, the gap moves the load by only
  ~α·4J_i/J_total ≈ 0.2 mrad, 0.03 % of the travel. So the backlash is checked where it shows:
  the mesh states z_i = θ_i − θ_m agree within α/2 (measured 0.34 α), where a gearless lumped
  model (α = 0, otherwise identical) is off by more than α; and each crossing of the gap's
  middle happens within two control periods (the sampling) of the twin's, where the gearless
  model crosses ≥ 5 ms early.
* **Load velocity within 3 % of its peak** (measured ~1.8 %): the same momentum floor, plus the
  impact transient at each re-engagement, whose shape depends on the twin's contact model
  (one fitted damping c stands for it in the lumped model).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mms_twin.plant.base import LumpedParams
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.identify import DEFAULT_IDENTIFIED_PATH, identify, load_identified
from mms_twin.plant.lumped import LumpedPlant
from mms_twin.plant.sensors import SensorSpec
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
def geometry_and_params() -> tuple[GearTrainSpec, LumpedParams]:
    geometry = GearTrainSpec()
    if DEFAULT_IDENTIFIED_PATH.is_file():
        report = load_identified(DEFAULT_IDENTIFIED_PATH)
        if report.geometry_spec() == geometry:
            return geometry, report.lumped
    return geometry, identify(geometry).lumped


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
def test_twin_and_identified_lumped_plant_agree(geometry_and_params, friction):
    geometry, params = geometry_and_params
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
    alpha = params.backlash_half_width

    travel = np.ptp(twin[:, 0])
    assert travel > 0.3
    assert np.max(np.abs(lumped[:, 0] - twin[:, 0])) < 0.015 * travel

    peak_speed = np.max(np.abs(twin[:, 1]))
    assert np.max(np.abs(lumped[:, 1] - twin[:, 1])) < 0.03 * peak_speed

    # Every pinion really crossed its gap at every torque reversal.
    assert np.max(twin[:, 2:]) > alpha and np.min(twin[:, 2:]) < -alpha
    assert np.max(np.abs(lumped[:, 2:] - twin[:, 2:])) < 0.5 * alpha
    assert np.max(np.abs(gearless[:, 2:] - twin[:, 2:])) > alpha

    for t_twin, t_lumped, t_gearless in zip(
        _middle_crossings(twin[:, 2:]),
        _middle_crossings(lumped[:, 2:]),
        _middle_crossings(gearless[:, 2:]),
        strict=True,
    ):
        assert len(t_twin) == 6
        assert len(t_lumped) == len(t_twin)
        assert np.max(np.abs(t_lumped - t_twin)) <= 2
        assert len(t_gearless) == len(t_twin) and np.min(np.abs(t_gearless - t_twin)) >= 5
