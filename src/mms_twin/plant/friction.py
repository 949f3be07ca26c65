"""Bearing/drive friction: Coulomb + viscous + Stribeck (regularised), or LuGre.

One spec, one set of equations, used by both plants: the MuJoCo twin calls :class:`Friction`
per physics step; the lumped plant calls the same compiled kernel :func:`friction_kernel`
inside its numba loop, with the numbers packed by :func:`pack`. Units are those of the side the
friction acts on (motor friction: motor-side N·m and rad/s; load friction: load side).

Equations
---------
Stribeck, tanh-regularised (Armstrong-Hélouvry, Dupont & Canudas de Wit 1994, eq. 2.3 form;
the tanh is ours, so explicit integrators stay stable)::

    g(v) = Tc + (Ts - Tc)·exp(-(v/vs)^2)
    T(v) = g(v)·tanh(v/v_eps) + b·v

LuGre (Canudas de Wit, Olsson, Åström & Lischinsky 1995, eqs. 2–4)::

    dz/dt = v - sigma0·|v|/g(v)·z
    T     = sigma0·z + sigma1·dz/dt + b·v

The bristle ODE is stiff (rate sigma0·|v|/g); with v held over the step it is linear in z and is
integrated exactly: z+ = z_ss + (z - z_ss)·exp(-sigma0·|v|·dt/g), z_ss = g·sign(v)/sigma0.

Stability of explicit integration (ours)
----------------------------------------
Near v = 0 the regularised law acts as a viscous damper of slope Ts/v_eps + b (LuGre: a spring
sigma0 and a damper sigma1 + b while sticking). On an inertia J integrated with an explicit
(or semi-implicit Euler) velocity update, the step is stable only while::

    dt·(Ts/v_eps + b)/J < 2        (and, for LuGre, dt·sqrt(sigma0/J) < 2, dt·(sigma1 + b)/J < 2)

i.e. ``dt·T/(v_eps·J)`` must stay well below 1. :func:`explicit_timestep_limit` returns the dt at
which the largest of these numbers reaches 1 (a factor 2 of margin); :class:`Friction` checks it
when given the inertia it acts on.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import numpy.typing as npt
from mms_twin._jit import njit
from pydantic import ConfigDict

FrictionModel = Literal["none", "stribeck", "lugre"]

# Codes used inside compiled code (numba has no string literals in the hot path).
MODEL_CODES: dict[str, int] = {"none": 0, "stribeck": 1, "lugre": 2}
N_PACKED = 8  # length of the array :func:`pack` returns


@dataclasses.dataclass(frozen=True, slots=True)
class FrictionSpec:
    """Friction law of one side (motor or load), numbers in that side's units.

    Attributes
    ----------
    model : {"none", "stribeck", "lugre"}
        ``"none"``: no friction torque at all (bearing damping lives in the plant parameters).
        ``"stribeck"``: regularised Coulomb + Stribeck + viscous. Coulomb + viscous only is
        ``static == coulomb``. ``"lugre"``: LuGre with the same g(v) and viscous term.
    coulomb : float
        Tc, Coulomb (kinetic) friction torque, N·m, >= 0.
    static : float
        Ts, static (breakaway) friction torque, N·m, >= coulomb.
    stribeck_velocity : float
        vs, rad/s, > 0: speed over which friction falls from Ts to Tc.
    viscous : float
        b, N·m·s/rad, >= 0.
    smoothing_velocity : float
        v_eps, rad/s, > 0: tanh regularisation of sign(v) (Stribeck only). Keep v_eps << vs for a
        visible Stribeck dip, and dt·(Ts/v_eps + b)/J < 1 for the integrator (module notes).
    sigma0 : float
        LuGre bristle stiffness, N·m/rad, > 0 (presliding displacement ≈ Ts/sigma0).
    sigma1 : float
        LuGre bristle damping, N·m·s/rad, >= 0.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    model: FrictionModel = "none"
    coulomb: float = 0.0
    static: float = 0.0
    stribeck_velocity: float = 0.1
    viscous: float = 0.0
    smoothing_velocity: float = 0.01
    sigma0: float = 1.0e3
    sigma1: float = 1.0

    def __post_init__(self) -> None:
        if self.model not in MODEL_CODES:
            raise ValueError(
                f"friction.model must be one of {sorted(MODEL_CODES)}, got {self.model!r}"
            )
        for name in ("coulomb", "viscous", "sigma1"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"friction.{name} must be >= 0, got {value}")
        for name in ("stribeck_velocity", "smoothing_velocity", "sigma0"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"friction.{name} must be > 0, got {value}")
        if not self.static >= self.coulomb:
            raise ValueError(
                f"friction.static must be >= friction.coulomb ({self.coulomb}), got {self.static}"
            )


def pack(spec: FrictionSpec) -> npt.NDArray[np.float64]:
    """The spec as the float64 array the compiled kernel reads.

    Layout: ``[model_code, coulomb, static, stribeck_velocity, viscous, smoothing_velocity,
    sigma0, sigma1]`` (shape (8,)).
    """
    return np.array(
        [
            MODEL_CODES[spec.model],
            spec.coulomb,
            spec.static,
            spec.stribeck_velocity,
            spec.viscous,
            spec.smoothing_velocity,
            spec.sigma0,
            spec.sigma1,
        ],
        dtype=np.float64,
    )


@njit(cache=True, inline="always")
def friction_kernel(p: npt.NDArray[np.float64], v: float, z: float, dt: float) -> tuple[float, float]:
    """Resisting torque at velocity ``v`` over a step ``dt``; returns ``(torque, z_next)``.

    ``p`` is :func:`pack`'s array, ``z`` the LuGre bristle deflection (rad; ignored and returned
    unchanged by the other models). The torque has the sign of ``v`` (the caller subtracts it).
    Equations in the module docstring.
    """
    code = p[0]
    if code == 0.0:
        return 0.0, z
    tc = p[1]
    ts = p[2]
    vs = p[3]
    b = p[4]
    r = v / vs
    g = tc + (ts - tc) * math.exp(-r * r)
    if code == 1.0:
        return g * math.tanh(v / p[5]) + b * v, z
    # LuGre, exact bristle update with v held over dt.
    sigma0 = p[6]
    sigma1 = p[7]
    if g <= 0.0:
        # No Coulomb/static level: bristles carry nothing, only viscous friction remains.
        return b * v, 0.0
    av = abs(v)
    if av == 0.0:
        z_next = z
    else:
        z_ss = g / sigma0 if v > 0.0 else -g / sigma0
        z_next = z_ss + (z - z_ss) * math.exp(-sigma0 * av * dt / g)
    z_dot = (z_next - z) / dt if dt > 0.0 else 0.0
    return sigma0 * z_next + sigma1 * z_dot + b * v, z_next


@njit(cache=True)
def _friction_vector(
    p: npt.NDArray[np.float64],
    velocity: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64],
    dt: float,
    out: npt.NDArray[np.float64],
) -> None:
    for i in range(velocity.shape[0]):
        t, z[i] = friction_kernel(p, velocity[i], z[i], dt)
        out[i] = t


def explicit_timestep_limit(spec: FrictionSpec, inertia: float) -> float:
    """Largest dt (s) at which friction on ``inertia`` (kg·m², same side) keeps the explicit
    stability numbers of the module notes at 1 (half the stability bound); ``inf`` for "none".
    """
    if not inertia > 0:
        raise ValueError(f"friction inertia must be > 0, got {inertia}")
    if spec.model == "none":
        return math.inf
    if spec.model == "stribeck":
        rate = spec.static / spec.smoothing_velocity + spec.viscous
        return inertia / rate if rate > 0 else math.inf
    limits = [1.0 / math.sqrt(spec.sigma0 / inertia)]
    damping = spec.sigma1 + spec.viscous
    if damping > 0:
        limits.append(inertia / damping)
    return min(limits)


class Friction:
    """Friction on ``n_channels`` shafts sharing one spec (e.g. the four motors).

    Parameters
    ----------
    spec : FrictionSpec
    n_channels : int
        Number of shafts; ``torque`` takes and returns arrays of this length.
    inertia : float, optional
        Inertia (kg·m², same side) each channel acts on. When given, :meth:`torque` refuses a
        ``dt`` above :func:`explicit_timestep_limit` (explicit integration would go unstable).
    """

    def __init__(self, spec: FrictionSpec, n_channels: int, *, inertia: float | None = None) -> None:
        if n_channels < 1:
            raise ValueError(f"friction.n_channels must be >= 1, got {n_channels}")
        self.spec = spec
        self.n_channels = n_channels
        self._packed = pack(spec)
        self._z = np.zeros(n_channels)
        self._dt_limit = math.inf if inertia is None else explicit_timestep_limit(spec, inertia)
        self._dt_checked = -1.0

    @property
    def bristle_deflection(self) -> npt.NDArray[np.float64]:
        """LuGre bristle state z, rad, shape (n_channels,) (a copy; zeros for other models)."""
        return self._z.copy()

    def reset(self) -> None:
        """Relax the bristles (z = 0)."""
        self._z[:] = 0.0

    def torque(self, velocity: npt.NDArray[np.float64], dt: float) -> npt.NDArray[np.float64]:
        """Resisting torque, N·m, shape (n_channels,), same sign as ``velocity`` (rad/s).

        ``dt`` (s) is the step the torque will be held for; LuGre integrates its bristles over it.
        The caller subtracts the result from the drive torque.
        """
        if dt != self._dt_checked:
            if dt > self._dt_limit:
                raise ValueError(
                    f"friction timestep must be <= {self._dt_limit:.3g} s for explicit stability "
                    f"(dt·(Ts/v_eps + b)/J < 1), got {dt}"
                )
            self._dt_checked = dt
        out = np.empty(self.n_channels)
        _friction_vector(self._packed, np.asarray(velocity, dtype=np.float64), self._z, dt, out)
        return out
