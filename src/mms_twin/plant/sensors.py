"""Shaft encoders: what the rig's drives report, computed from the true shaft angles.

Model (ours, that of an incremental/absolute optical encoder read by a drive)::

    count_k    = floor((angle_k + noise_k) / q),      q = 2π / counts_per_rev,  noise ~ N(0, std²)
    angle_meas = q·count_k
    vel_meas   = q·(count_k - count_k-1) / control_period

Noise is added to the shaft angle *before* the count: electrical or mechanical jitter shows up as
count jitter, and every reading stays a whole number of counts, as on a rig. Without noise the
reading lies in (angle - q, angle], so the error is below one count. Velocity is the count
difference over one control period (zero on the reset reading, which has no previous count).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

from mms_twin._jit import njit
from mms_twin.interface import N_MOTORS, Measurement

TWO_PI = 2.0 * math.pi


@dataclasses.dataclass(frozen=True, slots=True)
class SensorSpec:
    """Encoder resolution and noise.

    Attributes
    ----------
    motor_counts_per_rev : int
        Counts per motor-shaft revolution (> 0; default 17 bit).
    load_counts_per_rev : int
        Counts per load-shaft revolution (> 0; default 20 bit).
    motor_noise_std, load_noise_std : float
        Std of the angle noise added before counting, rad, >= 0.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    motor_counts_per_rev: int = 131072
    load_counts_per_rev: int = 1048576
    motor_noise_std: float = 0.0
    load_noise_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("motor_counts_per_rev", "load_counts_per_rev"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"sensors.{name} must be an integer > 0, got {value!r}")
        for name in ("motor_noise_std", "load_noise_std"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"sensors.{name} must be >= 0, got {value}")

    @property
    def motor_resolution(self) -> float:
        """q of the motor encoders, rad per count."""
        return TWO_PI / self.motor_counts_per_rev

    @property
    def load_resolution(self) -> float:
        """q of the load encoder, rad per count."""
        return TWO_PI / self.load_counts_per_rev


@njit(cache=True)
def _encode(
    motor_angles: npt.NDArray[np.float64],
    load_angle: float,
    scales: npt.NDArray[np.float64],
    previous: npt.NDArray[np.float64],
    out: npt.NDArray[np.float64],
) -> tuple[float, float]:
    """One reading of the module notes from the (noisy) angles, all five shafts in one call.

    ``scales`` = (1/q_m, 1/q_l, q_m, q_l, q_m/T, q_l/T); ``previous`` (5,) the last counts
    (motors, then load; updated in place); ``out`` (2, 4) receives the motor angles and
    velocities, rad and rad/s, motor side. Returns (load angle rad, load velocity rad/s). The
    same float operations in the same order as the numpy form, so readings are bit-identical.
    """
    for i in range(motor_angles.shape[0]):
        count = np.floor(motor_angles[i] * scales[0])
        out[0, i] = count * scales[2]
        out[1, i] = (count - previous[i]) * scales[4]
        previous[i] = count
    j = motor_angles.shape[0]
    count = np.floor(load_angle * scales[1])
    load_velocity = (count - previous[j]) * scales[5]
    previous[j] = count
    return count * scales[3], load_velocity


class Encoders:
    """Four motor-shaft encoders and one load-shaft encoder read once per control period.

    Parameters
    ----------
    spec : SensorSpec
    control_period : float
        s, > 0; the velocity is the count difference over it.
    """

    def __init__(self, spec: SensorSpec, control_period: float) -> None:
        if not control_period > 0:
            raise ValueError(f"sensors.control_period must be > 0, got {control_period}")
        self.spec = spec
        self.control_period = control_period
        self._m_q = spec.motor_resolution
        self._l_q = spec.load_resolution
        self._m_inv_q = 1.0 / self._m_q
        self._l_inv_q = 1.0 / self._l_q
        self._m_vel = self._m_q / control_period
        self._l_vel = self._l_q / control_period
        self._m_std = spec.motor_noise_std
        self._l_std = spec.load_noise_std
        self._rng: np.random.Generator | None = None
        self._scales = np.array([self._m_inv_q, self._l_inv_q, self._m_q, self._l_q, self._m_vel, self._l_vel])
        self._previous = np.zeros(N_MOTORS + 1)  # last counts: motors, then the load

    def _with_noise(
        self, motor_angles: npt.NDArray[np.float64], load_angle: float
    ) -> tuple[npt.NDArray[np.float64], float]:
        """The angles plus this reading's noise (drawn motors first, then the load)."""
        rng = self._rng
        if rng is None:
            raise RuntimeError("Encoders.reset(rng, ...) must be called before read()")
        if self._m_std > 0.0:
            motor_angles = motor_angles + self._m_std * rng.standard_normal(N_MOTORS)
        if self._l_std > 0.0:
            load_angle = load_angle + self._l_std * float(rng.standard_normal())
        return motor_angles, load_angle

    def _count(
        self, motor_angles: npt.NDArray[np.float64], load_angle: float
    ) -> tuple[npt.NDArray[np.float64], float]:
        """Counts (float64, exact integers up to 2^53) of the noisy angles; a new motor array."""
        motor_angles, load_angle = self._with_noise(motor_angles, load_angle)
        counts = motor_angles * self._m_inv_q
        np.floor(counts, out=counts)  # in place: read() runs every tick, temporaries cost
        return counts, math.floor(load_angle * self._l_inv_q)

    def reset(
        self,
        rng: np.random.Generator,
        *,
        time: float,
        motor_angles: npt.NDArray[np.float64],
        load_angle: float,
    ) -> Measurement:
        """Start counting at the given true angles (motor side rad, load rad); velocities 0."""
        self._rng = rng
        motor_count, load_count = self._count(np.asarray(motor_angles, dtype=np.float64), load_angle)
        self._previous[:N_MOTORS] = motor_count
        self._previous[N_MOTORS] = load_count
        return Measurement(
            time=time,
            motor_angles=motor_count * self._m_q,
            motor_velocities=np.zeros(N_MOTORS),
            load_angle=load_count * self._l_q,
            load_velocity=0.0,
        )

    @property
    def scales(self) -> npt.NDArray[np.float64]:
        """(1/q_m, 1/q_l, q_m, q_l, q_m/T, q_l/T), the numbers ``_encode`` reads with."""
        return self._scales

    @property
    def counts(self) -> npt.NDArray[np.float64]:
        """The last counts, motors then load, shape (5,) (the live array, updated by reads)."""
        return self._previous

    def keep_counts_in(self, buffer: npt.NDArray[np.float64]) -> None:
        """Keep the last counts in ``buffer`` (shape (5,), float64) from now on: a slice of the
        twin's compiled-period work array (plant/period.py), which reads the encoders itself."""
        buffer[:] = self._previous
        self._previous = buffer

    def draw_noise(self, out: npt.NDArray[np.float64]) -> None:
        """The noise :meth:`read` adds, drawn as it draws it: ``out[:4]`` = σ_m·N(0, 1)⁴ if
        σ_m > 0, then ``out[4]`` = σ_l·N(0, 1) if σ_l > 0 (rad; entries of a zero σ untouched)."""
        rng = self._rng
        if rng is None:
            raise RuntimeError("Encoders.reset(rng, ...) must be called before read()")
        if self._m_std > 0.0:
            out[:N_MOTORS] = self._m_std * rng.standard_normal(N_MOTORS)
        if self._l_std > 0.0:
            out[N_MOTORS] = self._l_std * float(rng.standard_normal())

    def draw_noise_block(self, out: npt.NDArray[np.float64]) -> None:
        """:meth:`draw_noise` for ``len(out)`` readings in turn, into the rows of ``out``
        (shape (n, 5)): the same draws in the same order (a generator's standard normals are
        drawn one at a time whatever the size asked for), the same products."""
        rng = self._rng
        if rng is None:
            raise RuntimeError("Encoders.reset(rng, ...) must be called before read()")
        n = len(out)
        if self._m_std > 0.0 and self._l_std > 0.0:
            draws = rng.standard_normal((n, N_MOTORS + 1))
            out[:, :N_MOTORS] = self._m_std * draws[:, :N_MOTORS]
            out[:, N_MOTORS] = self._l_std * draws[:, N_MOTORS]
        elif self._m_std > 0.0:
            out[:, :N_MOTORS] = self._m_std * rng.standard_normal((n, N_MOTORS))
        elif self._l_std > 0.0:
            out[:, N_MOTORS] = self._l_std * rng.standard_normal(n)

    def snapshot(self) -> dict | None:
        """The generator's state, for :meth:`restore`."""
        return None if self._rng is None else self._rng.bit_generator.state

    def restore(self, state: dict | None) -> None:
        """The generator back to a :meth:`snapshot`."""
        if state is not None and self._rng is not None:
            self._rng.bit_generator.state = state

    @property
    def noisy(self) -> tuple[bool, bool]:
        """Whether the motor and the load readings get noise."""
        return self._m_std > 0.0, self._l_std > 0.0

    def warm_up(self) -> None:
        """Load the compiled reading kernel now (numba's cache), not in the first timed read."""
        _encode(np.zeros(N_MOTORS), 0.0, self._scales, np.zeros(N_MOTORS + 1), np.empty((2, N_MOTORS)))

    def read(
        self, *, time: float, motor_angles: npt.NDArray[np.float64], load_angle: float
    ) -> Measurement:
        """Reading one control period after the previous one (see module notes).

        ``motor_angles`` shape (4,), rad, motor side; ``load_angle`` rad. The returned arrays are
        new (never views of the inputs or of internal state).
        """
        motor_angles, load_angle = self._with_noise(motor_angles, load_angle)
        if type(motor_angles) is not np.ndarray or motor_angles.dtype != np.float64:
            motor_angles = np.asarray(motor_angles, dtype=np.float64)
        out = np.empty((2, N_MOTORS))
        load_meas, load_velocity = _encode(motor_angles, float(load_angle), self._scales, self._previous, out)
        return Measurement(
            time=time,
            motor_angles=out[0],
            motor_velocities=out[1],
            load_angle=load_meas,
            load_velocity=load_velocity,
        )
