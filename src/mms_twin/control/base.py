"""The controller side of the interface: the design model and the :class:`Controller` protocol.

What goes in and out at each tick (:class:`Measurement`, :class:`Reference`,
:class:`ControlOutput`) and the motor count live in :mod:`mms_twin.interface`, shared with the
plant; they are re-exported here so controllers import one module. Sign and side conventions:
:mod:`mms_twin.interface`.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

from mms_twin.interface import N_MOTORS, ControlOutput, Measurement, Reference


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


__all__ = ["N_MOTORS", "ControlOutput", "Controller", "DesignModel", "Measurement", "Reference"]
