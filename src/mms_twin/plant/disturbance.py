"""External disturbance torques T_d of docs/method.md §1: constant + sinusoid on load and motors, and
band-limited random torque on the load.

Model (ours; the paper leaves T_d unspecified)::

    T_load(t)    = load_constant  + load_amplitude ·sin(2π·load_frequency·t  + phi_m) + w(t)
    T_motor_i(t) = motor_constant + motor_amplitude·sin(2π·motor_frequency·t + phi_i)

phi_m, phi_1..phi_4 are uniform on [0, 2π) from the reset rng. w is white noise through a
first-order low-pass of corner ``noise_bandwidth`` (an Ornstein–Uhlenbeck process), sampled
exactly at the call times: w_k+1 = a·w_k + sqrt(1 - a²)·noise_std·N(0, 1), a = exp(-2π·f_c·Δt),
so ``noise_std`` is the stationary standard deviation of the torque whatever the call rate.

Sign: positive along +angle; the caller ADDS these torques. Load torque is load side, motor
torques are motor side (each motor's own shaft).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

from mms_twin.interface import N_MOTORS


@dataclasses.dataclass(frozen=True, slots=True)
class DisturbanceSpec:
    """Disturbance torques (all zero by default).

    Attributes
    ----------
    load_constant : float
        Constant load torque, N·m, load side.
    load_amplitude : float
        Sinusoidal load torque amplitude, N·m, >= 0.
    load_frequency : float
        Its frequency, Hz, >= 0.
    motor_constant : float
        Constant torque on each motor, N·m, motor side.
    motor_amplitude : float
        Sinusoidal torque amplitude on each motor, N·m, >= 0 (each motor its own phase).
    motor_frequency : float
        Its frequency, Hz, >= 0.
    noise_std : float
        Stationary std of the band-limited random load torque, N·m, >= 0.
    noise_bandwidth : float
        Corner frequency of its first-order filter, Hz, > 0.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    load_constant: float = 0.0
    load_amplitude: float = 0.0
    load_frequency: float = 0.0
    motor_constant: float = 0.0
    motor_amplitude: float = 0.0
    motor_frequency: float = 0.0
    noise_std: float = 0.0
    noise_bandwidth: float = 50.0

    def __post_init__(self) -> None:
        for name in ("load_constant", "motor_constant"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"disturbance.{name} must be finite, got {value}")
        for name in (
            "load_amplitude",
            "load_frequency",
            "motor_amplitude",
            "motor_frequency",
            "noise_std",
        ):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"disturbance.{name} must be >= 0, got {value}")
        if not (self.noise_bandwidth > 0 and math.isfinite(self.noise_bandwidth)):
            raise ValueError(
                f"disturbance.noise_bandwidth must be > 0, got {self.noise_bandwidth}"
            )


class Disturbance:
    """Evaluates :class:`DisturbanceSpec` once per control period.

    Call :meth:`reset` before the first :meth:`torques`; times must not decrease.
    """

    def __init__(self, spec: DisturbanceSpec) -> None:
        self.spec = spec
        self._omega_load = 2.0 * math.pi * spec.load_frequency
        self._omega_motor = 2.0 * math.pi * spec.motor_frequency
        self._rng: np.random.Generator | None = None
        self._phase_load = 0.0
        self._phase_motor = np.zeros(N_MOTORS)
        self._noise = 0.0
        self._last_time: float | None = None

    def reset(self, rng: np.random.Generator) -> None:
        """Draw the phases and the initial noise state from ``rng`` (same draws whatever the spec,
        so the stream position does not depend on which terms are on)."""
        self._rng = rng
        phases = rng.uniform(0.0, 2.0 * math.pi, size=1 + N_MOTORS)
        self._phase_load = float(phases[0])
        self._phase_motor = phases[1:].copy()
        # Start in the stationary distribution, so there is no start-up transient.
        self._noise = self.spec.noise_std * float(rng.standard_normal())
        self._last_time = None

    def torques(self, time: float) -> tuple[float, npt.NDArray[np.float64]]:
        """Disturbance at ``time`` (s): ``(load_torque, motor_torques)``.

        Returns
        -------
        load_torque : float
            N·m, load side.
        motor_torques : ndarray, shape (4,)
            N·m, motor side, order motor1..motor4 (a new array).
        """
        if self._rng is None:
            raise RuntimeError("Disturbance.reset(rng) must be called before torques()")
        spec = self.spec
        if spec.noise_std > 0.0 and self._last_time is not None:
            dt = time - self._last_time
            if dt < 0.0:
                raise ValueError(f"disturbance time must not decrease, got {time} after {self._last_time}")
            if dt > 0.0:
                a = math.exp(-2.0 * math.pi * spec.noise_bandwidth * dt)
                self._noise = a * self._noise + math.sqrt(1.0 - a * a) * spec.noise_std * float(
                    self._rng.standard_normal()
                )
        self._last_time = time
        load = spec.load_constant + self._noise
        if spec.load_amplitude:
            load += spec.load_amplitude * math.sin(self._omega_load * time + self._phase_load)
        if spec.motor_amplitude:
            motor = spec.motor_constant + spec.motor_amplitude * np.sin(
                self._omega_motor * time + self._phase_motor
            )
        else:
            motor = np.full(N_MOTORS, spec.motor_constant)
        return load, motor

    def block(self, times: list[float]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """:meth:`torques` at each of ``times`` in turn: ``(load (n,), motor (n, 4))``, the same
        bits and the same generator draws as n calls. Without the filtered noise or a motor
        sine (the terms that draw or call ``np.sin`` per period) the load term is evaluated here
        as :meth:`torques` evaluates it, one float expression per time; otherwise by n calls."""
        n = len(times)
        spec = self.spec
        if spec.noise_std > 0.0 or spec.motor_amplitude or self._rng is None:
            load, motor = np.empty(n), np.empty((n, N_MOTORS))
            for j, t in enumerate(times):
                load[j], motor[j] = self.torques(t)
            return load, motor
        base = spec.load_constant + self._noise
        if spec.load_amplitude:
            amplitude, omega, phase, sin = spec.load_amplitude, self._omega_load, self._phase_load, math.sin
            load = np.array([base + amplitude * sin(omega * t + phase) for t in times])
        else:
            load = np.full(n, base)
        if n:
            self._last_time = times[-1]
        return load, np.full((n, N_MOTORS), spec.motor_constant)

    def snapshot(self) -> tuple:
        """The state :meth:`restore` puts back: generator, filtered noise, last time."""
        rng = self._rng
        return (None if rng is None else rng.bit_generator.state, self._noise, self._last_time)

    def restore(self, state: tuple) -> None:
        """Back to a :meth:`snapshot` of this disturbance (same generator)."""
        bits, self._noise, self._last_time = state
        if bits is not None and self._rng is not None:
            self._rng.bit_generator.state = bits
