"""Prescribed performance function and the non-singular error transformation, docs/method.md §5.

Equations
---------
Prescribed performance function (Bechlioulis & Rovithakis 2008; the exponential form of Wang,
Ren et al. 2016)::

    ρ(t) = (ρ0 − ρ∞)·exp(−l·t) + ρ∞,      dρ/dt = −l·(ρ0 − ρ∞)·exp(−l·t)

Error transformation (Han & Lee 2013a, non-singular): with η = e/ρ constrained to (−δ, δ̄)::

    ξ(η) = ½·ln(η + δ) − ½·ln(δ̄ − η)
    dξ/dη = ½·( 1/(η + δ) + 1/(δ̄ − η) ) > 0
    η(ξ) = (δ̄·exp(2ξ) − δ) / (1 + exp(2ξ))          (inverse)

ξ is finite exactly while e stays inside its funnel (−δ·ρ, δ̄·ρ), strictly increasing, and
ξ(0) = ½·ln(δ/δ̄) (zero for a symmetric funnel δ = δ̄). Outside the funnel :func:`transform`
returns ∓inf.

Units: ρ, e in the unit of the constrained error (rad here); η, ξ, δ, δ̄ dimensionless; l 1/s.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict


@dataclasses.dataclass(frozen=True, slots=True)
class PPFParams:
    """A prescribed performance funnel ρ(t) and its bounds (docs/method.md §5).

    The defaults are those of the bias engagement funnel (rad): wide enough at switch-on for a
    motor on the far flank of a 1 mrad half-gap, down to a few encoder counts.

    Attributes
    ----------
    rho0 : float
        ρ(0), > 0, in the constrained error's unit (rad).
    rho_inf : float
        ρ∞, 0 < ρ∞ <= ρ0, same unit.
    decay : float
        l, 1/s, >= 0.
    delta_lower : float
        δ, > 0: the error may go down to −δ·ρ(t).
    delta_upper : float
        δ̄, > 0: the error may go up to δ̄·ρ(t).
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    rho0: float = 4.0e-3
    rho_inf: float = 2.0e-4
    decay: float = 50.0
    delta_lower: float = 1.0
    delta_upper: float = 1.0

    def __post_init__(self) -> None:
        if not self.rho_inf > 0:
            raise ValueError(f"ppf.rho_inf must be > 0, got {self.rho_inf}")
        if not self.rho0 >= self.rho_inf:
            raise ValueError(f"ppf.rho0 must be >= ppf.rho_inf ({self.rho_inf}), got {self.rho0}")
        if not self.decay >= 0:
            raise ValueError(f"ppf.decay must be >= 0, got {self.decay}")
        for name in ("delta_lower", "delta_upper"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"ppf.{name} must be > 0, got {value}")


def rho(t: float, rho0: float, rho_inf: float, decay: float) -> float:
    """ρ(t) = (ρ0 − ρ∞)·exp(−l·t) + ρ∞ (docs/method.md §5).

    Parameters
    ----------
    t : float
        Time since the funnel started, s (negative times are treated as 0).
    rho0, rho_inf : float
        ρ(0) and ρ∞, error unit.
    decay : float
        l, 1/s.
    """
    return (rho0 - rho_inf) * math.exp(-decay * max(t, 0.0)) + rho_inf


def rho_samples(
    time: npt.ArrayLike, rho0: float, rho_inf: float, decay: float
) -> npt.NDArray[np.float64]:
    """ρ(t) of :func:`rho` over an array of times, elementwise (for whole signals, e.g. the
    scenario's envelope on the control grid; :func:`rho` is the per-tick scalar form).

    Parameters
    ----------
    time : array_like
        Times since the funnel started, s (negative times are treated as 0).
    rho0, rho_inf : float
        ρ(0) and ρ∞, error unit.
    decay : float
        l, 1/s.
    """
    return (rho0 - rho_inf) * np.exp(-decay * np.maximum(time, 0.0)) + rho_inf


def rho_rate(t: float, rho0: float, rho_inf: float, decay: float) -> float:
    """dρ/dt = −l·(ρ0 − ρ∞)·exp(−l·t), error unit per s.

    Parameters
    ----------
    t : float
        Time since the funnel started, s (negative times are treated as 0).
    rho0, rho_inf : float
        ρ(0) and ρ∞, error unit.
    decay : float
        l, 1/s.
    """
    return -decay * (rho0 - rho_inf) * math.exp(-decay * max(t, 0.0))


def transform(
    eta: npt.ArrayLike, delta_lower: float = 1.0, delta_upper: float = 1.0
) -> npt.NDArray[np.float64]:
    """ξ(η) = ½·ln(η + δ) − ½·ln(δ̄ − η) (Han & Lee 2013a), elementwise.

    Parameters
    ----------
    eta : array_like
        η = e/ρ, dimensionless.
    delta_lower, delta_upper : float
        δ, δ̄ > 0: the funnel is −δ < η < δ̄.

    Returns
    -------
    ndarray
        ξ, finite inside the funnel, −inf at or below −δ, +inf at or above δ̄.
    """
    eta = np.asarray(eta, dtype=np.float64)
    lo = eta + delta_lower
    hi = delta_upper - eta
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = 0.5 * (np.log(np.maximum(lo, 0.0)) - np.log(np.maximum(hi, 0.0)))
    # Outside the funnel both logs can be -inf (nan): keep the side the error left by.
    xi = np.where(lo <= 0.0, -np.inf, np.where(hi <= 0.0, np.inf, xi))
    return xi


def transform_derivative(
    eta: npt.ArrayLike, delta_lower: float = 1.0, delta_upper: float = 1.0
) -> npt.NDArray[np.float64]:
    """dξ/dη = ½·(1/(η + δ) + 1/(δ̄ − η)), > 0 inside the funnel.

    Parameters
    ----------
    eta : array_like
        η, inside (−δ, δ̄).
    delta_lower, delta_upper : float
        δ, δ̄ > 0.
    """
    eta = np.asarray(eta, dtype=np.float64)
    return 0.5 * (1.0 / (eta + delta_lower) + 1.0 / (delta_upper - eta))


def inverse_transform(
    xi: npt.ArrayLike, delta_lower: float = 1.0, delta_upper: float = 1.0
) -> npt.NDArray[np.float64]:
    """η(ξ) = (δ̄·exp(2ξ) − δ)/(1 + exp(2ξ)): maps any real ξ into (−δ, δ̄).

    Parameters
    ----------
    xi : array_like
        Transformed error ξ.
    delta_lower, delta_upper : float
        δ, δ̄ > 0.
    """
    xi = np.asarray(xi, dtype=np.float64)
    # Written with the logistic function so large |ξ| cannot overflow.
    w = 0.5 * (1.0 + np.tanh(xi))  # = exp(2ξ)/(1 + exp(2ξ))
    return delta_upper * w - delta_lower * (1.0 - w)


def transform_scalar(eta: float, delta_lower: float, delta_upper: float) -> float:
    """ξ(η) = ½·ln(η + δ) − ½·ln(δ̄ − η) for one float: the implementation the bias law uses.

    Parameters
    ----------
    eta : float
        η = e/ρ.
    delta_lower, delta_upper : float
        δ, δ̄ > 0.

    Returns
    -------
    float
        ξ, finite inside (−δ, δ̄); −inf at or below −δ, +inf at or above δ̄ (no clip: a law
        built on ξ must keep η inside, docs/method.md §5).
    """
    lo = eta + delta_lower
    hi = delta_upper - eta
    if lo <= 0.0:
        return -math.inf
    if hi <= 0.0:
        return math.inf
    return 0.5 * (math.log(lo) - math.log(hi))


def transform_slope_scalar(eta: float, delta_lower: float, delta_upper: float) -> float:
    """∂ξ/∂η = ½·(1/(η + δ) + 1/(δ̄ − η)) for one float, inside (−δ, δ̄); +inf outside.

    Parameters
    ----------
    eta : float
        η = e/ρ.
    delta_lower, delta_upper : float
        δ, δ̄ > 0.
    """
    lo = eta + delta_lower
    hi = delta_upper - eta
    if lo <= 0.0 or hi <= 0.0:
        return math.inf
    return 0.5 * (1.0 / lo + 1.0 / hi)


__all__ = [
    "PPFParams",
    "inverse_transform",
    "rho",
    "rho_rate",
    "rho_samples",
    "transform",
    "transform_derivative",
    "transform_scalar",
    "transform_slope_scalar",
]
