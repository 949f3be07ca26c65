"""First-order filter of classical DSC (Swaroop et al. 2000), the baseline the CHD replaces.

Equation
--------
::

    τ·dx/dt + x = v,       derivative estimate  dx/dt = (v − x)/τ

(Swaroop, Hedrick, Yip & Gerdes 2000, the filter of each DSC step; docs/method.md §4 with
first-order filters for ``dsc-fof``.)

Discretisation (ours: why)
--------------------------
Exact solution over one control period T for an input that ramps linearly from the previous
sample v0 to the current one v1 (first-order hold of the past samples, the same input
interpolation as :mod:`mms_twin.control.chd`, so the two differ only in their dynamics)::

    r  = (v1 − v0)/T
    x⁺ = v1 − r·τ + (x − v0 + r·τ)·exp(−T/τ)
    x2 = (v1 − x⁺)/τ

Stable for every τ > 0 and T.

Interface: the same as :class:`~mms_twin.control.chd.ContinuousHybridDifferentiator`
(``reset``, ``update``, ``update_channel``, ``value``, ``derivative``), so the DSC chain swaps
them.
"""

from __future__ import annotations

import dataclasses
import math

from pydantic import ConfigDict

from mms_twin.control.filter_bank import FilterBank


@dataclasses.dataclass(frozen=True, slots=True)
class FOFParams:
    """Parameters of the first-order filter.

    Attributes
    ----------
    tau : float
        τ, s, > 0: filter time constant. docs/method.md §4 suggests ≈ 2 ms (≥ 5× faster than the loop
        it feeds).
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    tau: float = 2.0e-3

    def __post_init__(self) -> None:
        if not self.tau > 0:
            raise ValueError(f"fof.tau must be > 0, got {self.tau}")


class FirstOrderFilter(FilterBank):
    """Bank of ``n_channels`` first-order filters sharing one time constant.

    The first update after construction or :meth:`reset` starts each channel on its input
    (x = v, derivative 0); ``derivative`` is the DSC estimate (v − x)/τ.

    Parameters
    ----------
    params : FOFParams
        Time constant.
    period : float
        Control period, s, > 0.
    n_channels : int
        Number of independent channels, >= 1.
    """

    kind = "fof"

    def __init__(self, params: FOFParams, *, period: float, n_channels: int = 1) -> None:
        super().__init__(period=period, n_channels=n_channels)
        self.params = params
        self._tau = params.tau
        self._decay = math.exp(-self.period / params.tau)

    def _advance(self, x: float, dx: float, v_prev: float, v: float) -> tuple[float, float]:
        # exact zero-order-hold solution of τẋ + x = v for v ramping from v_prev to v
        tau = self._tau
        r = (v - v_prev) / self.period
        x = v - r * tau + (x - v_prev + r * tau) * self._decay
        return x, (v - x) / tau


__all__ = ["FOFParams", "FirstOrderFilter"]
