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
import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

from mms_twin import MOTOR_NAMES
from mms_twin.control.base import Measurement

_FORBID = ConfigDict(extra="forbid")
SENSOR_NAMES = ("load", *MOTOR_NAMES)


def _check_window(start: float, end: float | None) -> None:
    if start < 0:
        raise ValueError(f"faults[].start must be >= 0, got {start}")
    if end is not None and end <= start:
        raise ValueError(f"faults[].end must be > start={start}, got {end}")


def _check_motor(motor: str) -> None:
    if motor not in MOTOR_NAMES:
        raise ValueError(f"faults[].motor must be one of {', '.join(MOTOR_NAMES)}, got {motor!r}")


@dataclasses.dataclass(frozen=True)
class LoadTorqueFault:
    """External load torque ``torque`` N·m on [start, end) s.

    Attributes
    ----------
    start : float
        s, the fault acts from here.
    end : float or None
        s, the fault ends here (omitted: lasts to the end of the run).
    torque : float
        N·m, load side, + along +load_angle.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["load_torque"]
    start: float
    torque: float
    end: float | None = None

    def __post_init__(self) -> None:
        _check_window(self.start, self.end)


@dataclasses.dataclass(frozen=True)
class MotorLossFault:
    """Drive ``motor`` delivers no torque on [start, end) s.

    Attributes
    ----------
    start : float
        s, the fault acts from here.
    end : float or None
        s, the fault ends here (omitted: lasts to the end of the run).
    motor : str
        motor1..motor4.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["motor_loss"]
    start: float
    motor: str
    end: float | None = None

    def __post_init__(self) -> None:
        _check_window(self.start, self.end)
        _check_motor(self.motor)


@dataclasses.dataclass(frozen=True)
class MotorGainFault:
    """Drive ``motor`` delivers ``gain`` × command on [start, end) s.

    Attributes
    ----------
    start : float
        s, the fault acts from here.
    end : float or None
        s, the fault ends here (omitted: lasts to the end of the run).
    motor : str
        motor1..motor4.
    gain : float
        Factor on the commanded torque, >= 0.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["motor_gain"]
    start: float
    motor: str
    gain: float
    end: float | None = None

    def __post_init__(self) -> None:
        _check_window(self.start, self.end)
        _check_motor(self.motor)
        if self.gain < 0:
            raise ValueError(f"faults[].gain must be >= 0, got {self.gain}")


@dataclasses.dataclass(frozen=True)
class EncoderFreezeFault:
    """Encoder ``sensor`` repeats its last reading on [start, end) s.

    Attributes
    ----------
    start : float
        s, the fault acts from here.
    end : float or None
        s, the fault ends here (omitted: lasts to the end of the run).
    sensor : str
        "load" or motor1..motor4.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["encoder_freeze"]
    start: float
    sensor: str
    end: float | None = None

    def __post_init__(self) -> None:
        _check_window(self.start, self.end)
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

    @staticmethod
    def _active(fault: FaultSpec, time: float) -> bool:
        end = math.inf if fault.end is None else fault.end
        return fault.start <= time < end

    def load_torque(self, time: float) -> float:
        """Sum of active external load torques, N·m."""
        return sum(
            f.torque for f in self._faults if isinstance(f, LoadTorqueFault) and self._active(f, time)
        )

    def actuate(self, time: float, motor_torque: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Torques that reach the plant: the command after drive faults (a copy if changed)."""
        out = motor_torque
        for f in self._faults:
            if isinstance(f, (MotorLossFault, MotorGainFault)) and self._active(f, time):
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
            if isinstance(f, EncoderFreezeFault) and self._active(f, measurement.time)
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
