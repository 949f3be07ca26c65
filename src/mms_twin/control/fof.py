"""First-order filter of classical DSC (Swaroop et al. 2000), the baseline the CHD replaces.

Equation
--------
::

    τ·dx/dt + x = v,       derivative estimate  dx/dt = (v − x)/τ

(Swaroop, Hedrick, Yip & Gerdes 2000, the filter of each DSC step; METHOD.md §4 with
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

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict


@dataclasses.dataclass(frozen=True, slots=True)
class FOFParams:
    """Parameters of the first-order filter.

    Attributes
    ----------
    tau : float
        τ, s, > 0: filter time constant. METHOD §4 suggests ≈ 2 ms (≥ 5× faster than the loop
        it feeds).
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    tau: float = 2.0e-3

    def __post_init__(self) -> None:
        if not self.tau > 0:
            raise ValueError(f"fof.tau must be > 0, got {self.tau}")


class FirstOrderFilter:
    """Bank of ``n_channels`` first-order filters sharing one time constant.

    The first update after construction or :meth:`reset` starts each channel on its input
    (x = v, derivative 0).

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
        if not period > 0:
            raise ValueError(f"fof period must be > 0, got {period}")
        if not n_channels >= 1:
            raise ValueError(f"fof n_channels must be >= 1, got {n_channels}")
        self.params = params
        self.period = float(period)
        self.n_channels = int(n_channels)
        self._tau = params.tau
        self._decay = math.exp(-self.period / params.tau)
        self._x = [0.0] * self.n_channels
        self._dx = [0.0] * self.n_channels
        self._v_prev = [0.0] * self.n_channels
        self._started = [False] * self.n_channels

    def reset(self) -> None:
        """Forget the state: the next update restarts every channel on its input."""
        self._x = [0.0] * self.n_channels
        self._dx = [0.0] * self.n_channels
        self._v_prev = [0.0] * self.n_channels
        self._started = [False] * self.n_channels

    @property
    def value(self) -> npt.NDArray[np.float64]:
        """Filtered value x of every channel, shape (n_channels,)."""
        return np.array(self._x)

    @property
    def derivative(self) -> npt.NDArray[np.float64]:
        """Derivative estimate (v − x)/τ of every channel, shape (n_channels,)."""
        return np.array(self._dx)

    def update(
        self, values: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Feed the current input of every channel; return (x, dx/dt), each (n_channels,).

        Parameters
        ----------
        values : array_like, shape (n_channels,)
            Current input of every channel, in the input's unit.
        """
        v = np.asarray(values, dtype=np.float64).reshape(self.n_channels)
        for i in range(self.n_channels):
            self.update_channel(i, float(v[i]))
        return self.value, self.derivative

    def update_channel(self, channel: int, value: float) -> tuple[float, float]:
        """Feed one channel's current input; return its (x, dx/dt) as floats.

        Parameters
        ----------
        channel : int
            Channel index, 0 <= channel < n_channels.
        value : float
            Its current input.
        """
        if not self._started[channel]:
            self._started[channel] = True
            self._x[channel] = value
            self._v_prev[channel] = value
            self._dx[channel] = 0.0
            return value, 0.0
        tau = self._tau
        v0 = self._v_prev[channel]
        r = (value - v0) / self.period
        x = value - r * tau + (self._x[channel] - v0 + r * tau) * self._decay
        dx = (value - x) / tau
        self._x[channel] = x
        self._dx[channel] = dx
        self._v_prev[channel] = value
        return x, dx


__all__ = ["FOFParams", "FirstOrderFilter"]
