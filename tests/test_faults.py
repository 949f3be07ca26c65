"""Fault injection: windows, actuator faults, frozen encoders, validation."""

from __future__ import annotations

import numpy as np
import pytest

from mms_twin.control.base import Measurement
from mms_twin.run.faults import (
    EncoderFreezeFault,
    FaultSchedule,
    LoadTorqueFault,
    MotorGainFault,
    MotorLossFault,
)


def _meas(t: float, value: float) -> Measurement:
    return Measurement(t, np.full(4, value), np.full(4, 1.0), value / 5, 0.2)


def test_load_torque_acts_only_inside_its_window():
    sched = FaultSchedule([LoadTorqueFault(kind="load_torque", start=1.0, end=2.0, torque=3.0)])
    assert [sched.load_torque(t) for t in (0.99, 1.0, 1.5, 2.0)] == [0.0, 3.0, 3.0, 0.0]


def test_motor_faults_change_only_their_motor_and_never_the_command():
    sched = FaultSchedule([
        MotorLossFault(kind="motor_loss", start=0.0, motor="motor2"),
        MotorGainFault(kind="motor_gain", start=0.0, motor="motor4", gain=0.5),
    ])
    command = np.array([1.0, 2.0, 3.0, 4.0])
    applied = sched.actuate(0.5, command)
    assert applied.tolist() == [1.0, 0.0, 3.0, 2.0]
    assert command.tolist() == [1.0, 2.0, 3.0, 4.0]


def test_no_active_fault_passes_the_command_through_unchanged():
    sched = FaultSchedule([MotorLossFault(kind="motor_loss", start=5.0, motor="motor1")])
    command = np.ones(4)
    assert sched.actuate(1.0, command) is command


def test_frozen_encoder_holds_its_last_reading_and_reports_zero_velocity():
    sched = FaultSchedule([EncoderFreezeFault(kind="encoder_freeze", start=1.0, end=2.0, sensor="motor3")])
    sched.sense(_meas(0.999, 1.0))
    frozen = sched.sense(_meas(1.5, 7.0))
    assert frozen.motor_angles.tolist() == [7.0, 7.0, 1.0, 7.0]
    assert frozen.motor_velocities[2] == 0.0 and frozen.load_angle == 7.0 / 5
    assert sched.sense(_meas(2.0, 9.0)).motor_angles.tolist() == [9.0] * 4


@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: MotorLossFault(kind="motor_loss", start=0.0, motor="motor5"), r"faults\[\].motor must be one of motor1, motor2, motor3, motor4, got 'motor5'"),
        (lambda: LoadTorqueFault(kind="load_torque", start=2.0, end=1.0, torque=1.0), r"faults\[\].end must be > start=2.0, got 1.0"),
        (lambda: EncoderFreezeFault(kind="encoder_freeze", start=0.0, sensor="tacho"), r"faults\[\].sensor must be one of load"),
    ],
)
def test_bad_faults_are_refused(factory, match):
    with pytest.raises(ValueError, match=match):
        factory()
