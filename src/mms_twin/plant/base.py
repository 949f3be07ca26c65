"""The plant interface shared by the MuJoCo twin and the lumped model.

A plant advances one control period at a time under four motor-side torques held constant
(zero-order hold), sub-stepping at its own physics timestep, and returns what the rig's sensors
would read (:class:`mms_twin.interface.Measurement`). Ground truth for logging and metrics is
available separately through :meth:`Plant.state`, which the controller never sees.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from mms_twin.interface import Measurement


class PlantDivergedError(RuntimeError):
    """The simulation left its valid region (non-finite state, solver warnings, teeth through
    each other). ``time`` is the simulated time, s, at which it was detected; ``where`` names the
    part (e.g. ``"motor3 mesh"``, ``"qpos"``)."""

    def __init__(self, message: str, *, time: float, where: str) -> None:
        super().__init__(message)
        self.time = time
        self.where = where


@dataclasses.dataclass(frozen=True, slots=True)
class PlantState:
    """Ground truth at the end of a control period (for logs and metrics only).

    Attributes
    ----------
    time : float
        Simulated time, s.
    load_angle, load_velocity : float
        True load angle (rad) and velocity (rad/s).
    motor_angles, motor_velocities : ndarray, shape (4,)
        True motor-shaft angles (rad) and velocities (rad/s), motor side.
    motor_torque : ndarray, shape (4,)
        Torque actually applied by each motor over the last period after limits and faults, N·m,
        motor side.
    backlash : ndarray, shape (4,)
        z_i = motor_angle_i / n - load_angle, rad, load side; zero is the middle of the gap.
    mesh_torque : ndarray, shape (4,)
        Torque each mesh transmits to the load, N·m, load side (from contact forces on the twin,
        from the dead-zone law on the lumped plant).
    penetration : float
        Deepest tooth penetration in the last period, m (0 for the lumped plant).
    """

    time: float
    load_angle: float
    load_velocity: float
    motor_angles: npt.NDArray[np.float64]
    motor_velocities: npt.NDArray[np.float64]
    motor_torque: npt.NDArray[np.float64]
    backlash: npt.NDArray[np.float64]
    mesh_torque: npt.NDArray[np.float64]
    penetration: float


@dataclasses.dataclass(frozen=True, slots=True)
class LumpedParams:
    """Parameters of the lumped model of docs/method.md §1, load-referred, as identified on the twin.

    Attributes
    ----------
    gear_ratio : float
        n, pinion turns per load turn (measured).
    motor_inertia : float
        J_i, kg·m^2, load-referred (n^2 times rotor + pinion inertia).
    load_inertia : float
        J_m, kg·m^2.
    mesh_stiffness : float
        k, N·m/rad, load-referred, one mesh in contact.
    mesh_damping : float
        c, N·m·s/rad, load-referred, one mesh in contact.
    backlash_half_width : float
        alpha, rad, load side (free play of one pinion is 2*alpha).
    motor_damping, load_damping : float
        Viscous damping, N·m·s/rad, load-referred (motor) and load side: the bearings, and on
        the motor side also the viscous equivalent of the loss in a loaded mesh (identified on
        the twin under reversing drive; ``plant/identify.py`` says why it sits there).
    """

    gear_ratio: float
    motor_inertia: float
    load_inertia: float
    mesh_stiffness: float
    mesh_damping: float
    backlash_half_width: float
    motor_damping: float = 0.0
    load_damping: float = 0.0

    def __post_init__(self) -> None:
        for name in ("gear_ratio", "motor_inertia", "load_inertia", "mesh_stiffness"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"lumped.{name} must be > 0, got {value}")
        for name in ("mesh_damping", "backlash_half_width", "motor_damping", "load_damping"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"lumped.{name} must be >= 0, got {value}")


@runtime_checkable
class Plant(Protocol):
    """A four-motor gear train driven one control period at a time.

    Attributes
    ----------
    gear_ratio : float
        n, pinion turns per load turn.
    backlash : float
        Total load-side backlash angle 2*alpha, rad, as declared by the geometry.
    physics_timestep : float
        Integration step, s (the control period is a whole multiple of it).
    control_period : float
        s.
    """

    gear_ratio: float
    backlash: float
    physics_timestep: float
    control_period: float

    def reset(self, rng: np.random.Generator) -> Measurement:
        """Return to the initial state; all randomness (noise, disturbance phases) from ``rng``."""
        ...

    def step(
        self, motor_torque: npt.NDArray[np.float64], *, extra_load_torque: float = 0.0
    ) -> Measurement:
        """Apply ``motor_torque`` (shape (4,), N·m, motor side) for one control period.

        ``extra_load_torque`` (N·m, load side, positive along +load_angle) is an external torque
        on the load for this period on top of the plant's own disturbance model (fault injection).

        Raises :class:`PlantDivergedError` if the state becomes invalid.
        """
        ...

    def state(self) -> PlantState:
        """Ground truth at the current time."""
        ...
