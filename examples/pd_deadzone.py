"""An example plugin controller for mms-twin: a load PD with a backlash dead-zone inverse.

Not part of the package: it lives here to show the plugin door (docs/contracts.md, "Python").
Run it from anywhere with this folder on the path::

    PYTHONPATH=examples mms-twin run scenarios/paper_sine.toml --controller pd_deadzone:DeadZonePD
    PYTHONPATH=examples mms-twin compare scenarios/paper_sine.toml --controllers proposed,pid,pd_deadzone:DeadZonePD

or name it in a scenario, with its parameters in the table of the same name::

    controller = "pd_deadzone:DeadZonePD"
    [controllers."pd_deadzone:DeadZonePD"]
    kp = 3000.0

Law (load-referred, N·m and rad; n the gear ratio, k the mesh stiffness, α the half gap, all
from the design model the twin identified)::

    U    = kp·e + kd·ė_f + f_ff·J_tot·ÿ_d           e = y_d − θ_m, ė_f = ẏ_d − lowpass(θ̇_m)
    z*   = U/(4k) + α·tanh(U/U_s)                    dead-zone inverse: the pinion's place in its
                                                     gap that transmits U/4 (docs/method.md §1)
    u_i  = U/4 + k_in·(θ_m + z* − θ_i) − d_in·(θ̇_i − θ̇_m)     pinion i pushed onto that flank
    τ_i  = clip(u_i / n, ±τ_max)                     motor side

The only thing mms-twin asks of it: ``DeadZonePD(design=..., control_period=..., rng=...,
params=...)`` returns an object with ``name``, ``signal_names``, ``reset()`` and
``step(measurement, reference) -> ControlOutput``; ``Params`` is the dataclass its table
validates into (unknown keys, wrong types and the ranges below are refused with the field path).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mms_twin import N_MOTORS, ControlOutput, DesignModel, Measurement, Reference


@dataclasses.dataclass(frozen=True)
class PDParams:
    """Gains (load-referred).

    Attributes
    ----------
    kp : float
        N·m/rad, > 0.
    kd : float
        N·m·s/rad, >= 0.
    velocity_filter_time : float
        s, >= 0: low-pass of the measured load velocity.
    acceleration_feedforward : float
        f_ff in [0, 1].
    inner_stiffness : float
        k_in, N·m/rad, >= 0: how hard each pinion is pulled to its flank.
    inner_damping : float
        d_in, N·m·s/rad, >= 0: damping of the pinion against the load.
    sign_torque : float
        U_s, N·m, > 0: width of the smooth flank switch.
    """

    kp: float = 4000.0
    kd: float = 150.0
    velocity_filter_time: float = 2.0e-3
    acceleration_feedforward: float = 1.0
    inner_stiffness: float = 4500.0
    inner_damping: float = 20.0
    sign_torque: float = 0.5

    def __post_init__(self) -> None:
        if not self.kp > 0:
            raise ValueError(f"kp must be > 0, got {self.kp}")
        for name in ("kd", "velocity_filter_time", "inner_stiffness", "inner_damping"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.acceleration_feedforward <= 1:
            raise ValueError(f"acceleration_feedforward must be in [0, 1], got {self.acceleration_feedforward}")
        if not self.sign_torque > 0:
            raise ValueError(f"sign_torque must be > 0, got {self.sign_torque}")


class DeadZonePD:
    """The controller; the class is its own factory (module notes)."""

    Params = PDParams
    name = "pd-deadzone"
    signal_names = ("error", "command", "gap_target")

    def __init__(self, *, design: DesignModel, control_period: float,
                 rng: np.random.Generator | None = None, params: PDParams | None = None) -> None:
        self.p = params or PDParams()
        self.d = design
        tau = self.p.velocity_filter_time
        self._gain = 1.0 if tau <= 0 else 1.0 - math.exp(-control_period / tau)
        self._inertia = design.load_inertia + N_MOTORS * design.motor_inertia
        self.reset()

    def reset(self) -> None:
        self._velocity: float | None = None

    def step(self, measurement: Measurement, reference: Reference) -> ControlOutput:
        p, d = self.p, self.d
        n = d.gear_ratio
        v = measurement.load_velocity
        self._velocity = v if self._velocity is None else self._velocity + self._gain * (v - self._velocity)
        e = reference.angle - measurement.load_angle
        command = (p.kp * e + p.kd * (reference.velocity - self._velocity)
                   + p.acceleration_feedforward * self._inertia * reference.acceleration)
        gap = command / (N_MOTORS * d.mesh_stiffness) + d.backlash_half_width * math.tanh(command / p.sign_torque)
        theta = measurement.motor_angles / n          # pinion angles, load side
        omega = measurement.motor_velocities / n
        u = (command / N_MOTORS
             + p.inner_stiffness * (measurement.load_angle + gap - theta)
             - p.inner_damping * (omega - measurement.load_velocity))
        torque = np.clip(u / n, -d.torque_limit, d.torque_limit)
        return ControlOutput(motor_torque=torque, bias_torque=np.zeros(N_MOTORS),
                             signals={"error": e, "command": command, "gap_target": gap})
