"""Load reference signals y_d(t) with their first two derivatives, sampled on the control grid.

Every reference is a frozen spec with a ``kind`` tag (the scenario's ``[reference]`` table) and a
vectorised :meth:`sample` returning ``(angle, velocity, acceleration)`` arrays in rad, rad/s,
rad/s². The runner samples the whole run once before the loop, so the hot path only indexes.

Kinds
-----
``sine``
    y_d = offset + A·sin(2πft + φ). The paper's load tracking case is A = 0.5 rad, f = 0.25 Hz
    (0.5·sin(πt/2)).
``multisine``
    A sum of sines (amplitudes, frequencies, phases given element-wise).
``scurve``
    Point-to-point moves with a minimum-jerk (quintic) profile, ours: position, velocity and
    acceleration are continuous, which a servo reference must be for the DSC chain.
``ramp_hold``
    Piecewise-linear waypoints (time, angle) whose corners are rounded by a moving average of
    width ``blend`` s; velocity is then trapezoidal and acceleration bounded.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

FloatArray = npt.NDArray[np.float64]
Sampled = tuple[FloatArray, FloatArray, FloatArray]

_FORBID = ConfigDict(extra="forbid")


def _positive(section: str, name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"{section}.{name} must be > 0, got {value}")


MAX_POINTS = 1000
"""Most components (multisine) or waypoints (scurve, ramp_hold) of one reference: sampling
costs ticks × points."""


def _at_most(name: str, values: tuple[float, ...]) -> None:
    if len(values) > MAX_POINTS:
        raise ValueError(f"{name} must have at most {MAX_POINTS} values, got {len(values)}")


@dataclasses.dataclass(frozen=True)
class SineReference:
    """y_d = offset + amplitude·sin(2π·frequency·t + phase).

    Attributes
    ----------
    amplitude : float
        A, rad.
    frequency : float
        f, Hz.
    phase : float
        φ, rad.
    offset : float
        rad.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["sine"] = "sine"
    amplitude: float = 0.5
    frequency: float = 0.25
    phase: float = 0.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        _positive("reference", "frequency", self.frequency)

    def sample(self, time: FloatArray) -> Sampled:
        w = 2.0 * math.pi * self.frequency
        arg = w * time + self.phase
        return (
            self.offset + self.amplitude * np.sin(arg),
            self.amplitude * w * np.cos(arg),
            -self.amplitude * w * w * np.sin(arg),
        )


@dataclasses.dataclass(frozen=True)
class MultiSineReference:
    """y_d = offset + Σ_j A_j·sin(2π f_j t + φ_j).

    Attributes
    ----------
    amplitudes : list of float
        A_j, rad; at most 1000 components.
    frequencies : list of float
        f_j, Hz, same length.
    phases : list of float
        φ_j, rad, same length or empty (all zero).
    offset : float
        rad.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["multisine"] = "multisine"
    amplitudes: tuple[float, ...] = (0.3, 0.1)
    frequencies: tuple[float, ...] = (0.2, 0.7)
    phases: tuple[float, ...] = ()
    offset: float = 0.0

    def __post_init__(self) -> None:
        _at_most("reference.amplitudes", self.amplitudes)
        if len(self.amplitudes) != len(self.frequencies) or not self.amplitudes:
            raise ValueError(
                "reference.amplitudes and reference.frequencies must be non-empty and of equal "
                f"length, got {len(self.amplitudes)} and {len(self.frequencies)}"
            )
        if self.phases and len(self.phases) != len(self.amplitudes):
            raise ValueError(
                f"reference.phases must be empty or of length {len(self.amplitudes)}, "
                f"got {len(self.phases)}"
            )
        for f in self.frequencies:
            _positive("reference", "frequencies[]", f)

    def sample(self, time: FloatArray) -> Sampled:
        angle = np.full_like(time, self.offset)
        velocity = np.zeros_like(time)
        acceleration = np.zeros_like(time)
        phases = self.phases or (0.0,) * len(self.amplitudes)
        for a, f, p in zip(self.amplitudes, self.frequencies, phases):
            w = 2.0 * math.pi * f
            arg = w * time + p
            angle += a * np.sin(arg)
            velocity += a * w * np.cos(arg)
            acceleration -= a * w * w * np.sin(arg)
        return angle, velocity, acceleration


@dataclasses.dataclass(frozen=True)
class SCurveReference:
    """Point-to-point moves through ``positions`` (rad), one move starting at each of
    ``move_starts`` (s) and lasting ``move_time`` (s); minimum-jerk profile
    s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ (Flash & Hogan 1985), so ẏ_d and ÿ_d are continuous.

    Attributes
    ----------
    positions : list of float
        Rest positions, rad: the start, then one per move (at most 1000).
    move_starts : list of float
        Start time of each move, s, at least ``move_time`` apart.
    move_time : float
        Duration of each move, s.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["scurve"] = "scurve"
    positions: tuple[float, ...] = (0.0, 0.5, 0.0)
    move_starts: tuple[float, ...] = (0.5, 4.0)
    move_time: float = 1.5

    def __post_init__(self) -> None:
        _positive("reference", "move_time", self.move_time)
        _at_most("reference.positions", self.positions)
        if len(self.positions) != len(self.move_starts) + 1:
            raise ValueError(
                "reference.positions must have one more entry than reference.move_starts, got "
                f"{len(self.positions)} and {len(self.move_starts)}"
            )
        starts = list(self.move_starts)
        for a, b in zip(starts, starts[1:]):
            if b < a + self.move_time:
                raise ValueError(
                    f"reference.move_starts must be at least move_time={self.move_time} s apart, "
                    f"got {a} and {b}"
                )

    def sample(self, time: FloatArray) -> Sampled:
        angle = np.full_like(time, self.positions[0])
        velocity = np.zeros_like(time)
        acceleration = np.zeros_like(time)
        T = self.move_time
        for start, y0, y1 in zip(self.move_starts, self.positions, self.positions[1:]):
            tau = np.clip((time - start) / T, 0.0, 1.0)
            moving = (time > start) & (time < start + T)
            d = y1 - y0
            angle += d * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
            velocity += np.where(moving, d / T * (30 * tau**2 - 60 * tau**3 + 30 * tau**4), 0.0)
            acceleration += np.where(moving, d / T**2 * (60 * tau - 180 * tau**2 + 120 * tau**3), 0.0)
        return angle, velocity, acceleration


@dataclasses.dataclass(frozen=True)
class RampHoldReference:
    """Piecewise-linear waypoints ``times`` (s) → ``angles`` (rad), held before the first and
    after the last, corners rounded by a centred moving average of width ``blend`` (s).

    With the moving average M_b, y_d = M_b[y], ẏ_d = (y(t+b/2) − y(t−b/2))/b and
    ÿ_d = (ẏ(t+b/2) − ẏ(t−b/2))/b, all exact for piecewise-linear y.

    Attributes
    ----------
    times : list of float
        Waypoint times, s, increasing by at least ``blend`` (at most 1000).
    angles : list of float
        Waypoint angles, rad.
    blend : float
        Corner rounding width, s.
    """

    __pydantic_config__ = _FORBID
    kind: Literal["ramp_hold"] = "ramp_hold"
    times: tuple[float, ...] = (0.5, 2.0, 4.0, 5.5)
    angles: tuple[float, ...] = (0.0, 0.3, 0.3, 0.0)
    blend: float = 0.2

    def __post_init__(self) -> None:
        _positive("reference", "blend", self.blend)
        _at_most("reference.times", self.times)
        if len(self.times) != len(self.angles) or len(self.times) < 2:
            raise ValueError(
                "reference.times and reference.angles must have equal length >= 2, got "
                f"{len(self.times)} and {len(self.angles)}"
            )
        if any(b - a < self.blend for a, b in zip(self.times, self.times[1:])):
            raise ValueError(
                f"reference.times must increase by at least blend={self.blend} s, got {list(self.times)}"
            )

    def _pieces(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """y, ẏ and the antiderivative ∫y of the unblended piecewise-linear signal."""
        tk = np.asarray(self.times, dtype=float)
        yk = np.asarray(self.angles, dtype=float)
        slopes = np.diff(yk) / np.diff(tk)
        # antiderivative at the waypoints (trapezoids), extended by constant holds outside
        area = np.concatenate(([0.0], np.cumsum(0.5 * (yk[1:] + yk[:-1]) * np.diff(tk))))
        idx = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 2)
        dt = t - tk[idx]
        before, after = t < tk[0], t >= tk[-1]
        slope = np.where(before | after, 0.0, slopes[idx])
        y = np.where(before, yk[0], np.where(after, yk[-1], yk[idx] + slopes[idx] * dt))
        integral = np.where(
            before,
            yk[0] * (t - tk[0]),
            np.where(
                after,
                area[-1] + yk[-1] * (t - tk[-1]),
                area[idx] + yk[idx] * dt + 0.5 * slopes[idx] * dt * dt,
            ),
        )
        return y, slope, integral

    def sample(self, time: FloatArray) -> Sampled:
        h = 0.5 * self.blend
        y_hi, v_hi, i_hi = self._pieces(time + h)
        y_lo, v_lo, i_lo = self._pieces(time - h)
        return (i_hi - i_lo) / self.blend, (y_hi - y_lo) / self.blend, (v_hi - v_lo) / self.blend


ReferenceSpec = SineReference | MultiSineReference | SCurveReference | RampHoldReference
