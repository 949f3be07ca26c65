"""The industrial baseline ``pid``: one PID on the load error, the same command to all motors.

Law (docs/method.md §6; load-referred total torque U, N·m)
------------------------------------------------------
::

    e   = y_d − θ_m                       (rad; positive: the load lags)
    ė_f = ẏ_d − low-pass(θ̇_m, τ_d)        (rad/s: derivative on the filtered measured velocity,
                                           with the reference's own velocity, so a reference step
                                           gives no derivative kick)
    U   = Kp·e + Ki·∫e dt + Kd·ė_f + J_tot·ÿ_d·f_ff
    u_i = U/4,   τ_i = clip(u_i/n, ±τ_max)

Anti-windup by back-calculation (Åström & Hägglund 2006, §3.5): the integrator receives
(U_sat − U)/(Ki·T_t) on top of e, with tracking time T_t, so it stops winding while the motors
saturate. f_ff ∈ [0, 1] (``acceleration_feedforward``, default 0: a plain PID) adds the rigid
train's inertia times the reference acceleration, J_tot = J_m + 4·J.

Inside this module e = y_d − θ_m (positive gains act on a lagging load); the logged signals
follow the package's one convention e = θ_m − y_d (the trace's ``error`` column, the DSC's e1):
``ctrl.error`` = θ_m − y_d, ``ctrl.error_rate`` = low-pass(θ̇_m) − ẏ_d, ``ctrl.integral`` = ∫(θ_m − y_d)dt.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydantic import ConfigDict

from mms_twin.control.base import N_MOTORS, ControlOutput, DesignModel, Measurement, Reference


@dataclasses.dataclass(frozen=True, slots=True)
class PIDParams:
    """Gains of the load PID (load-referred total torque on the load, N·m).

    Attributes
    ----------
    kp : float
        Kp, N·m/rad, >= 0.
    ki : float
        Ki, N·m/(rad·s), >= 0.
    kd : float
        Kd, N·m·s/rad, >= 0.
    derivative_filter_time : float
        τ_d, s, >= 0: first-order low-pass of the measured load velocity (0: none).
    tracking_time : float
        T_t, s, > 0: back-calculation anti-windup time constant.
    acceleration_feedforward : float
        f_ff in [0, 1]: fraction of J_tot·ÿ_d added to the command (0: plain PID).
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    kp: float = 4000.0
    ki: float = 80000.0
    kd: float = 160.0
    derivative_filter_time: float = 2.0e-3
    tracking_time: float = 0.02
    acceleration_feedforward: float = 1.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "derivative_filter_time"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"pid.{name} must be >= 0, got {value}")
        if not self.tracking_time > 0:
            raise ValueError(f"pid.tracking_time must be > 0, got {self.tracking_time}")
        if not 0 <= self.acceleration_feedforward <= 1:
            raise ValueError(
                f"pid.acceleration_feedforward must be in [0, 1], got {self.acceleration_feedforward}"
            )


SIGNAL_NAMES: tuple[str, ...] = (
    "error",
    "error_rate",
    "integral",
    "command",
    "saturated",
)
"""Signals of ``pid``: θ_m − y_d (rad), its filtered rate (rad/s) and integral (rad·s), U (N·m
load side), saturation flag. The error signs are the trace's (e = θ_m − y_d), the opposite of
the law's internal e."""


class PIDController:
    """One PID on the load error; every motor gets U/4 (module notes).

    The class is its own registry factory (:mod:`mms_twin.control.registry`): it is called as
    ``PIDController(design=..., control_period=..., rng=..., params=...)`` like any plugin, and
    :attr:`Params` is the type ``[controllers.pid]`` validates into.

    Parameters
    ----------
    params : PIDParams, optional
        Gains (default: :class:`PIDParams` defaults).
    design : DesignModel
        Gear ratio, inertias (for the optional feedforward) and torque limit.
    control_period : float
        T, s, > 0.
    rng : numpy.random.Generator, optional
        Unused (the PID draws nothing); accepted for the factory contract.
    """

    name = "pid"
    Params = PIDParams

    def __init__(
        self,
        params: PIDParams | None = None,
        *,
        design: DesignModel,
        control_period: float,
        rng: np.random.Generator | None = None,
    ) -> None:
        params = PIDParams() if params is None else params
        if not control_period > 0:
            raise ValueError(f"control_period must be > 0, got {control_period}")
        self.params = params
        self.design = design
        self.control_period = float(control_period)
        self.signal_names = SIGNAL_NAMES
        tau = params.derivative_filter_time
        self._vel_gain = 1.0 if tau <= 0 else 1.0 - math.exp(-control_period / tau)
        self._inertia = design.load_inertia + N_MOTORS * design.motor_inertia
        self._bias = np.zeros(N_MOTORS)
        self.reset()

    def reset(self) -> None:
        """Integrator and velocity filter back to zero / unstarted."""
        self._integral = 0.0
        self._velocity: float | None = None

    def step(self, measurement: Measurement, reference: Reference) -> ControlOutput:
        """One tick of the module's law; returns τ_i = U/(4n) for every motor.

        Parameters
        ----------
        measurement : Measurement
            Only the load encoder (angle, velocity) is used.
        reference : Reference
            y_d, ẏ_d and ÿ_d (the last only with ``acceleration_feedforward`` > 0).
        """
        p = self.params
        d = self.design
        x = float(measurement.load_angle)
        v = float(measurement.load_velocity)
        if self._velocity is None:
            self._velocity = v
        self._velocity += self._vel_gain * (v - self._velocity)
        e = reference.angle - x
        de = reference.velocity - self._velocity
        command = (
            p.kp * e
            + p.ki * self._integral
            + p.kd * de
            + p.acceleration_feedforward * self._inertia * reference.acceleration
        )
        limit_total = N_MOTORS * d.gear_ratio * d.torque_limit
        clipped = min(max(command, -limit_total), limit_total)
        saturated = 1.0 if clipped != command else 0.0
        # Back-calculation anti-windup: bleed the integrator by the excess over the limit.
        windup = 0.0 if p.ki <= 0 else (clipped - command) / (p.ki * p.tracking_time)
        self._integral += self.control_period * (e + windup)
        tau = np.full(N_MOTORS, clipped / (N_MOTORS * d.gear_ratio))
        return ControlOutput(
            motor_torque=tau,
            bias_torque=self._bias.copy(),
            signals={
                "error": -e,
                "error_rate": -de,
                "integral": -self._integral,
                "command": clipped,
                "saturated": saturated,
            },
        )


__all__ = ["SIGNAL_NAMES", "PIDController", "PIDParams"]
