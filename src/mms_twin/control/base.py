"""The controller interface: what goes in (encoder readings, reference), what comes out (torques).

This is the boundary that would run on the real rig, so it stays small and typed. Sign and side
conventions (see ``docs/method.md``):

* motor-side quantities (``motor_angles``, ``motor_torque``) are what encoders and drives see;
* load-referred quantities (``theta_i = motor_angle / n``, ``u_i = n * motor_torque``) are what
  the design model of docs/method.md §1 uses; controllers convert internally with ``DesignModel``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

N_MOTORS = 4


@dataclasses.dataclass(frozen=True, slots=True)
class Measurement:
    """What the rig's sensors report at one control tick.

    Attributes
    ----------
    time : float
        Controller clock, s.
    motor_angles : ndarray, shape (4,)
        Motor-shaft encoder angles, rad, motor side, order ``motor1..motor4``.
    motor_velocities : ndarray, shape (4,)
        Motor-shaft velocities from the encoder (count difference over one control period), rad/s.
    load_angle : float
        Load-shaft encoder angle, rad.
    load_velocity : float
        Load-shaft velocity from the encoder, rad/s.
    """

    time: float
    motor_angles: npt.NDArray[np.float64]
    motor_velocities: npt.NDArray[np.float64]
    load_angle: float
    load_velocity: float


@dataclasses.dataclass(frozen=True, slots=True)
class Reference:
    """Load reference at one tick: y_d (rad), dy_d/dt (rad/s), d2y_d/dt2 (rad/s^2)."""

    angle: float
    velocity: float
    acceleration: float = 0.0


@dataclasses.dataclass(frozen=True, slots=True)
class ControlOutput:
    """What a controller commands at one tick.

    Attributes
    ----------
    motor_torque : ndarray, shape (4,)
        Total commanded motor torque, N·m, motor side (bias included).
    bias_torque : ndarray, shape (4,)
        The bias part of ``motor_torque``, N·m, motor side (zeros for controllers without bias).
    signals : mapping str -> float
        Internal signals worth logging (virtual controls, surface errors, CHD estimates, WESN
        outputs and weight norms, bias activation, preload). Keys are the controller's
        ``signal_names``; values are plain floats.
    """

    motor_torque: npt.NDArray[np.float64]
    bias_torque: npt.NDArray[np.float64]
    signals: Mapping[str, float]


@dataclasses.dataclass(frozen=True, slots=True)
class DesignModel:
    """Nominal plant parameters a controller is designed with (docs/method.md §1), load-referred.

    These come from identification on the twin (``mms-twin model identify``), never from the
    twin's internals at run time.

    Attributes
    ----------
    gear_ratio : float
        n, pinion turns per load turn (N_load / N_pinion).
    motor_inertia : float
        J_i = n^2 * J_rotor, kg·m^2, load-referred inertia of one motor + pinion.
    load_inertia : float
        J_m, kg·m^2.
    mesh_stiffness : float
        k, N·m/rad, load-referred, one mesh.
    mesh_damping : float
        c, N·m·s/rad, load-referred, one mesh.
    backlash_half_width : float
        alpha, rad, load side: half of the total load-side backlash angle.
    torque_limit : float
        Motor torque limit, N·m, motor side.
    """

    gear_ratio: float
    motor_inertia: float
    load_inertia: float
    mesh_stiffness: float
    mesh_damping: float
    backlash_half_width: float
    torque_limit: float

    def __post_init__(self) -> None:
        for name in ("gear_ratio", "motor_inertia", "load_inertia", "mesh_stiffness", "torque_limit"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"design.{name} must be > 0, got {value}")
        for name in ("mesh_damping", "backlash_half_width"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"design.{name} must be >= 0, got {value}")


@runtime_checkable
class Controller(Protocol):
    """A discrete-time controller ticking at a fixed control period.

    Contract: ``reset()`` puts it in its initial state (same state for the same construction
    seed); ``step`` is called once per control period with the latest measurement and the
    reference at the same time, and returns the torques to hold until the next tick.
    """

    name: str
    signal_names: tuple[str, ...]

    def reset(self) -> None: ...

    def step(self, measurement: Measurement, reference: Reference) -> ControlOutput: ...
