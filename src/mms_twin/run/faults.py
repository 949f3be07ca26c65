"""Fault injection between the controller and the plant (actuators) and on the sensors.

A scenario's ``[[faults]]`` array lists events, each active on ``start <= t < end`` (``end``
omitted: to the end of the run). The runner asks a :class:`FaultSchedule` once per tick; faults
change what reaches the plant or the controller, never the controller's code.

Kinds
-----
``load_torque``
    An external torque ``torque`` (N·m, load side, + along +load_angle) on the load: a gust, a
    cutting force, a payload change.
``motor_loss``
    The drive of ``motor`` trips: its applied torque is 0 whatever is commanded.
``motor_gain``
    The drive of ``motor`` delivers ``gain`` times the command (demagnetisation, current limit).
``encoder_freeze``
    The encoder ``sensor`` (``"load"`` or ``"motor1".."motor4"``) repeats its last reading.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

from mms_twin.interface import MOTOR_NAMES
from mms_twin.interface import Measurement

_FORBID = ConfigDict(extra="forbid")
SENSOR_NAMES = ("load", *MOTOR_NAMES)


def _check_motor(motor: str) -> None:
    if motor not in MOTOR_NAMES:
        raise ValueError(f"faults[].motor must be one of {', '.join(MOTOR_NAMES)}, got {motor!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class _Window:
    """The time window [start, end) of a fault, s.

    Attributes
    ----------
    start : float
        s, the fault acts from here.
    end : float or None
        s, the fault ends here (omitted: lasts to the end of the run).
    """

    __pydantic_config__ = _FORBID
    start: float
    end: float | None = None

    def __post_init__(self) -> None:
        if self.start < 0:
            raise ValueError(f"faults[].start must be >= 0, got {self.start}")
        if self.end is not None and self.end <= self.start:
            raise ValueError(f"faults[].end must be > start={self.start}, got {self.end}")

    def active(self, time: float) -> bool:
        """Whether the fault acts at ``time`` (s)."""
        return self.start <= time and (self.end is None or time < self.end)


@dataclasses.dataclass(frozen=True, kw_only=True)
class LoadTorqueFault(_Window):
    """External load torque ``torque`` N·m on [start, end) s.

    Attributes
    ----------
    torque : float
        N·m, load side, + along +load_angle.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["load_torque"]
    torque: float


@dataclasses.dataclass(frozen=True, kw_only=True)
class MotorLossFault(_Window):
    """Drive ``motor`` delivers no torque on [start, end) s.

    Attributes
    ----------
    motor : str
        motor1..motor4.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["motor_loss"]
    motor: str

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_motor(self.motor)


@dataclasses.dataclass(frozen=True, kw_only=True)
class MotorGainFault(_Window):
    """Drive ``motor`` delivers ``gain`` × command on [start, end) s.

    Attributes
    ----------
    motor : str
        motor1..motor4.
    gain : float
        Factor on the commanded torque, >= 0.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["motor_gain"]
    motor: str
    gain: float

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_motor(self.motor)
        if self.gain < 0:
            raise ValueError(f"faults[].gain must be >= 0, got {self.gain}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class EncoderFreezeFault(_Window):
    """Encoder ``sensor`` repeats its last reading on [start, end) s.

    Attributes
    ----------
    sensor : str
        "load" or motor1..motor4.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["encoder_freeze"]
    sensor: str

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sensor not in SENSOR_NAMES:
            raise ValueError(
                f"faults[].sensor must be one of {', '.join(SENSOR_NAMES)}, got {self.sensor!r}"
            )


FaultSpec = LoadTorqueFault | MotorLossFault | MotorGainFault | EncoderFreezeFault


class FaultSchedule:
    """Applies a list of fault specs; cheap when no fault is active (the common case)."""

    def __init__(self, faults: Sequence[FaultSpec]) -> None:
        self._faults = tuple(faults)
        self._frozen: Measurement | None = None

    def __bool__(self) -> bool:
        return bool(self._faults)

    def load_torque(self, time: float) -> float:
        """Sum of active external load torques, N·m."""
        return sum(
            f.torque for f in self._faults if isinstance(f, LoadTorqueFault) and f.active(time)
        )

    def actuate(self, time: float, motor_torque: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Torques that reach the plant: the command after drive faults (a copy if changed)."""
        out = motor_torque
        for f in self._faults:
            if isinstance(f, (MotorLossFault, MotorGainFault)) and f.active(time):
                if out is motor_torque:
                    out = motor_torque.copy()
                out[MOTOR_NAMES.index(f.motor)] *= 0.0 if isinstance(f, MotorLossFault) else f.gain
        return out

    def sense(self, measurement: Measurement) -> Measurement:
        """What the controller reads: ``measurement`` with frozen encoders held at their last
        good value (velocity 0, as a drive reports a stalled encoder)."""
        frozen = [
            f.sensor
            for f in self._faults
            if isinstance(f, EncoderFreezeFault) and f.active(measurement.time)
        ]
        if not frozen or self._frozen is None:
            self._frozen = measurement
            return measurement
        held = self._frozen
        motor_angles = measurement.motor_angles.copy()
        motor_velocities = measurement.motor_velocities.copy()
        load_angle, load_velocity = measurement.load_angle, measurement.load_velocity
        for name in frozen:
            if name == "load":
                load_angle, load_velocity = held.load_angle, 0.0
            else:
                i = MOTOR_NAMES.index(name)
                motor_angles[i], motor_velocities[i] = held.motor_angles[i], 0.0
        out = Measurement(
            time=measurement.time,
            motor_angles=motor_angles,
            motor_velocities=motor_velocities,
            load_angle=load_angle,
            load_velocity=load_velocity,
        )
        self._frozen = out
        return out
