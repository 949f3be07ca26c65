"""Build the objects of a run from a scenario: the plant, the design model, the controller.

The controller's nominal model comes from identification on the twin of the scenario's geometry
(``mms-twin model identify``), never from the twin's internals: the identified parameters shipped
with the package (``mms_twin/data/mms4.identified.json``) serve the default geometry, any other
geometry is identified on the spot (a few seconds) and cached for the process.
"""

from __future__ import annotations

import functools

import numpy as np

from mms_twin.control.base import Controller, DesignModel
from mms_twin.control.registry import make_controller
from mms_twin.plant.base import LumpedParams, Plant
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.identify import DEFAULT_IDENTIFIED_PATH, identify, load_identified
from mms_twin.plant.lumped import LumpedPlant
from mms_twin.plant.twin import TwinPlant
from mms_twin.run.scenario import Scenario


@functools.lru_cache(maxsize=8)
def identified_params(geometry: GearTrainSpec) -> LumpedParams:
    """Lumped parameters identified on the twin built from ``geometry`` (cached)."""
    if DEFAULT_IDENTIFIED_PATH.is_file():
        report = load_identified(DEFAULT_IDENTIFIED_PATH)
        if report.geometry_spec() == geometry:
            return report.lumped
    return identify(geometry).lumped


def design_model(scenario: Scenario) -> DesignModel:
    """The controller's nominal model: identified parameters, detuned by ``[design]`` scales."""
    p = identified_params(scenario.plant.geometry)
    d = scenario.design
    return DesignModel(
        gear_ratio=p.gear_ratio,
        motor_inertia=p.motor_inertia * d.motor_inertia_scale,
        load_inertia=p.load_inertia * d.load_inertia_scale,
        mesh_stiffness=p.mesh_stiffness * d.mesh_stiffness_scale,
        mesh_damping=p.mesh_damping,
        backlash_half_width=p.backlash_half_width * d.backlash_scale,
        torque_limit=scenario.plant.torque_limit,
    )


def make_plant(scenario: Scenario) -> Plant:
    """The plant the scenario asks for (``plant.kind``)."""
    cfg = scenario.plant
    common = dict(
        control_period=scenario.control_period,
        friction_motor=cfg.friction_motor,
        friction_load=cfg.friction_load,
        disturbance=cfg.disturbance,
        sensors=cfg.sensors,
        torque_limit=cfg.torque_limit,
    )
    if cfg.kind == "twin":
        extra = {} if cfg.penetration_limit is None else {"penetration_limit": cfg.penetration_limit}
        return TwinPlant(cfg.geometry, **common, **extra)
    return LumpedPlant(
        identified_params(cfg.geometry),
        physics_timestep=cfg.geometry.physics_timestep,
        **common,
    )


def build_controller(scenario: Scenario, *, rng: np.random.Generator) -> Controller:
    """The scenario's controller with its parameter table, designed on :func:`design_model`."""
    return make_controller(
        scenario.controller,
        scenario.controller_params(),
        design=design_model(scenario),
        control_period=scenario.control_period,
        rng=rng,
    )


def seeds(scenario: Scenario) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for the plant (noise, disturbance phases) and the controller
    (reservoirs), both from the scenario's one seed."""
    plant_seq, ctrl_seq = np.random.SeedSequence(scenario.seed).spawn(2)
    return np.random.default_rng(plant_seq), np.random.default_rng(ctrl_seq)


__all__ = ["build_controller", "design_model", "identified_params", "make_plant", "seeds"]
