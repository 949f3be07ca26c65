"""The shared shape of the DSC chain's signal blocks: a bank of (value, derivative) filters.

Each step of the DSC chain passes a virtual control α through a block that returns a smoothed
value and its time derivative (docs/method.md §4). The CHD (``chd.py``) and the first-order filter
of classical DSC (``fof.py``) are two such blocks; this base class holds what they share — the
per-channel state, start-up, reset and the vector interface — so that each module holds only
its own update law (:meth:`FilterBank._advance`).

State is kept as plain lists of floats: the DSC chain advances its three filters one after the
other within a tick (each feeds the next), and scalar float arithmetic is several times cheaper
there than numpy element access.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


class FilterBank:
    """Bank of ``n_channels`` independent (value, derivative) filters with one set of gains.

    The first update after construction or :meth:`reset` starts each channel at rest on its
    input (value = v, derivative = 0) and returns that; later updates advance one control
    period.

    Parameters
    ----------
    period : float
        Control period, s, > 0.
    n_channels : int
        Number of independent channels, >= 1.
    """

    kind = "filter"

    def __init__(self, *, period: float, n_channels: int = 1) -> None:
        if not period > 0:
            raise ValueError(f"{self.kind} period must be > 0, got {period}")
        if not n_channels >= 1:
            raise ValueError(f"{self.kind} n_channels must be >= 1, got {n_channels}")
        self.period = float(period)
        self.n_channels = int(n_channels)
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next update restarts every channel at rest on its input."""
        self._x = [0.0] * self.n_channels
        self._dx = [0.0] * self.n_channels
        self._v_prev = [0.0] * self.n_channels
        self._started = [False] * self.n_channels

    @property
    def value(self) -> npt.NDArray[np.float64]:
        """Smoothed value of every channel, shape (n_channels,), input unit."""
        return np.array(self._x)

    @property
    def derivative(self) -> npt.NDArray[np.float64]:
        """Derivative estimate of every channel, shape (n_channels,), input unit per second."""
        return np.array(self._dx)

    def update(
        self, values: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Feed the current input of every channel; return (value, derivative), each shape
        (n_channels,).

        Parameters
        ----------
        values : array_like, shape (n_channels,)
            Current input of every channel, in the input's unit.
        """
        v = np.asarray(values, dtype=np.float64).reshape(self.n_channels).tolist()
        for i in range(self.n_channels):
            self.update_channel(i, v[i])
        return self.value, self.derivative

    def update_channel(self, channel: int, value: float) -> tuple[float, float]:
        """Feed one channel's current input (float); return its (value, derivative) as floats.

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
            self._dx[channel] = 0.0
            self._v_prev[channel] = value
            return value, 0.0
        x, dx = self._advance(self._x[channel], self._dx[channel], self._v_prev[channel], value)
        self._x[channel] = x
        self._dx[channel] = dx
        self._v_prev[channel] = value
        return x, dx

    def _advance(self, x: float, dx: float, v_prev: float, v: float) -> tuple[float, float]:
        """One control period of the update law from (x, dx) with the input going from
        ``v_prev`` to ``v``; returns the new (x, dx)."""
        raise NotImplementedError
