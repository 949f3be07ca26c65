"""Wavelet echo state network (WESN): online approximator of friction and disturbances, docs/method.md §3.

Equations
---------
Reservoir of N neurons, input Z (shape (m,), scaled to about [−1, 1]), wavelet activation ψ
(Wang, Ren et al. 2016, after Han & Lee 2013b's fuzzy wavelet ESN)::

    X_k = ψ( W_in·Z_k + W·X_{k−1} − c )          W_in (N, m), W (N, N), c (N,)
    F̂_k = Ŵᵀ·X_k                                  N·m

Activations ψ:

* Mexican hat: ψ(s) = (1 − s²)·exp(−s²/2)
* Morlet (real): ψ(s) = cos(ω0·s)·exp(−s²/2), ω0 = ``morlet_frequency`` (1.75 is the value
  common in wavelet networks, Zhang & Benveniste 1992)

W_in, W and c are drawn once, at construction, from the ``np.random.Generator`` passed in
(same seed → same reservoir); W is rescaled to the requested spectral radius, which must be
below 1 (echo-state property, Jaeger 2001). Only Ŵ adapts.

Online law, σ-modification (Ioannou & Kokotovic 1983), sign convention of docs/method.md §3 [ours]: F̂ is
*added* to the torque command to cancel a resisting torque, and e is the surface error of the
step the network serves (e > 0: the axis runs ahead, so F̂ was too large)::

    dŴ/dt = −Γ·( X·e + σ·Ŵ )

discretised per control period T with the σ-term exact and the gradient term explicit:
Ŵ⁺ = Ŵ·exp(−Γ·σ·T) − Γ·T·X·e. Order within a tick: X_k from Z_k, then Ŵ from (X_k, e_k), then
F̂_k = Ŵ⁺ᵀ·X_k, so the output already uses this tick's error.

Echo-state note (ours): ρ(W) < 1 is the usual practical condition; the sufficient condition
for contraction is L_ψ·‖W‖₂ < 1 with L_ψ ≈ 1.38 (Mexican hat) or ≈ ω0 (Morlet). The default
ρ = 0.5 keeps reservoirs started apart converging (a test checks it over seeds).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np
import numpy.typing as npt
from mms_twin._jit import njit
from pydantic import ConfigDict

Activation = Literal["mexican_hat", "morlet"]
_ACTIVATION_CODES: dict[str, int] = {"mexican_hat": 0, "morlet": 1}


@dataclasses.dataclass(frozen=True, slots=True)
class WESNParams:
    """Parameters of one wavelet echo state network.

    Attributes
    ----------
    enabled : bool
        False: the network outputs 0 and never learns (the controller runs without it).
    n_reservoir : int
        N, number of reservoir neurons, 1 to 1000.
    spectral_radius : float
        ρ(W) after rescaling, 0 < ρ < 1 (echo-state property).
    input_weight : float
        Entries of W_in are uniform in [−input_weight, input_weight], > 0.
    center_spread : float
        Entries of the wavelet centres c are uniform in [−center_spread, center_spread], >= 0.
    activation : {"mexican_hat", "morlet"}
        Wavelet ψ.
    morlet_frequency : float
        ω0 of the Morlet wavelet, > 0 (unused for the Mexican hat).
    input_scale : float
        Velocity that maps to Z = ±1, rad/s, > 0: the controller feeds Z = clip(v/input_scale,
        −1, 1).
    learning_rate : float
        Γ, N·m per (rad/s) per s of adaptation gain, >= 0.
    sigma : float
        σ of the σ-modification, >= 0 (leakage that keeps Ŵ bounded, units of e: rad/s).
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    enabled: bool = True
    n_reservoir: int = 20
    spectral_radius: float = 0.5
    input_weight: float = 1.0
    center_spread: float = 1.0
    activation: Activation = "mexican_hat"
    morlet_frequency: float = 1.75
    input_scale: float = 0.3
    learning_rate: float = 500.0
    sigma: float = 0.01

    def __post_init__(self) -> None:
        if not 1 <= self.n_reservoir <= 1000:  # the reservoir matrix is N x N, each tick O(N²)
            raise ValueError(f"wesn.n_reservoir must be in [1, 1000], got {self.n_reservoir}")
        if not 0 < self.spectral_radius < 1:
            raise ValueError(
                f"wesn.spectral_radius must be in (0, 1) (echo-state property), "
                f"got {self.spectral_radius}"
            )
        if self.activation not in _ACTIVATION_CODES:
            raise ValueError(
                f"wesn.activation must be one of {sorted(_ACTIVATION_CODES)}, got {self.activation!r}"
            )
        for name in ("input_weight", "morlet_frequency", "input_scale"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"wesn.{name} must be > 0, got {value}")
        for name in ("center_spread", "learning_rate", "sigma"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"wesn.{name} must be >= 0, got {value}")


@dataclasses.dataclass(frozen=True, slots=True)
class MotorWESNParams(WESNParams):
    """:class:`WESNParams` of the motor-side network WESN_i; the same fields, off by default.

    Off by default (ours, docs/method.md): on a mesh much stiffer than the loop the mean motor
    and the load move as one body, WESN_i (adapted with e4) and WESN_m (with e2) then learn the
    same torque and drift against each other along the direction that keeps their sum; the
    measurement that keeps it off, and the command that repeats it, are in docs/method.md §4
    (deviation 3).

    Attributes
    ----------
    enabled : bool
        False by default (see above); the other fields are those of :class:`WESNParams`.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    enabled: bool = False


def mexican_hat(s: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Mexican-hat wavelet ψ(s) = (1 − s²)·exp(−s²/2) (docs/method.md §3).

    Parameters
    ----------
    s : array_like
        Argument, dimensionless.
    """
    s = np.asarray(s, dtype=np.float64)
    return (1.0 - s * s) * np.exp(-0.5 * s * s)


def morlet(s: npt.ArrayLike, omega0: float = 1.75) -> npt.NDArray[np.float64]:
    """Real Morlet wavelet ψ(s) = cos(ω0·s)·exp(−s²/2) (docs/method.md §3).

    Parameters
    ----------
    s : array_like
        Argument, dimensionless.
    omega0 : float
        Centre frequency ω0, dimensionless.
    """
    s = np.asarray(s, dtype=np.float64)
    return np.cos(omega0 * s) * np.exp(-0.5 * s * s)


@njit(cache=True)
def _wesn_tick(
    x: npt.NDArray[np.float64],
    x_new: npt.NDArray[np.float64],
    w_in_t: npt.NDArray[np.float64],
    w_res_t: npt.NDArray[np.float64],
    centers: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64],
    w_hat: npt.NDArray[np.float64],
    error: float,
    gain_dt: float,
    leak: float,
    act_code: int,
    omega0: float,
    learn: bool,
) -> tuple[float, float]:
    """One step of the network (module notes) on its arrays, in place: X_k into ``x`` (via
    ``x_new``), Ŵ into ``w_hat``; returns (F̂_k, ‖Ŵ‖₂). ``w_in_t`` and ``w_res_t`` are W_inᵀ
    (m, N) and Wᵀ (N, N), C-contiguous.

    Every neuron's sum −c_i + Σ_j W_in[i,j]·Z_j + Σ_j W[i,j]·X_j is added up in this order, j
    ascending; the N sums are advanced side by side (one column j at a time, over the
    transposed weights) rather than one after the other, so they do not wait on each other's
    additions (about 2x faster at N = 20) and round exactly as sums taken one by one.
    """
    n = x.shape[0]
    m = z.shape[0]
    for i in range(n):
        x_new[i] = -centers[i]
    for j in range(m):
        zj = z[j]
        for i in range(n):
            x_new[i] += w_in_t[j, i] * zj
    for j in range(n):
        xj = x[j]
        for i in range(n):
            x_new[i] += w_res_t[j, i] * xj
    for i in range(n):
        s = x_new[i]
        g = math.exp(-0.5 * s * s)
        if act_code == 0:
            x_new[i] = (1.0 - s * s) * g
        else:
            x_new[i] = math.cos(omega0 * s) * g
    out = 0.0
    norm2 = 0.0
    for i in range(n):
        x[i] = x_new[i]
        if learn:
            w_hat[i] = w_hat[i] * leak - gain_dt * x[i] * error
        out += w_hat[i] * x[i]
        norm2 += w_hat[i] * w_hat[i]
    return out, math.sqrt(norm2)


class WaveletEchoStateNetwork:
    """One WESN with a fixed random reservoir and online-adapted output weights.

    Parameters
    ----------
    params : WESNParams
        Size, activation, adaptation gains.
    n_inputs : int
        m, length of the input vector Z, >= 1.
    period : float
        Control period T, s, > 0 (one :meth:`step` per period).
    rng : numpy.random.Generator
        Draws W_in, W and c once, here; :meth:`reset` keeps them.

    Raises
    ------
    ValueError
        If the rescaled reservoir's spectral radius is not below 1, or Γ·σ·T >= 1.
    """

    def __init__(
        self, params: WESNParams, *, n_inputs: int, period: float, rng: np.random.Generator
    ) -> None:
        if not n_inputs >= 1:
            raise ValueError(f"wesn n_inputs must be >= 1, got {n_inputs}")
        if not period > 0:
            raise ValueError(f"wesn period must be > 0, got {period}")
        if not params.learning_rate * params.sigma * period < 1:
            raise ValueError(
                "wesn.learning_rate*sigma*period must be < 1 for the discrete σ-law, got "
                f"{params.learning_rate * params.sigma * period}"
            )
        n = params.n_reservoir
        self.params = params
        self.n_inputs = int(n_inputs)
        self.period = float(period)
        input_weights = rng.uniform(-params.input_weight, params.input_weight, (n, n_inputs))
        raw = rng.uniform(-1.0, 1.0, (n, n))
        radius = float(np.max(np.abs(np.linalg.eigvals(raw))))
        if not radius > 0:  # only for a degenerate draw (n = 1 with a zero entry)
            raw = np.eye(n)
            radius = 1.0
        reservoir_weights = raw * (params.spectral_radius / radius)
        # The step kernel reads the weights transposed (_wesn_tick); the (N, m) and (N, N)
        # properties are read-only views of these, so the two can never disagree.
        self._input_weights_t = np.ascontiguousarray(input_weights.T)
        self._reservoir_weights_t = np.ascontiguousarray(reservoir_weights.T)
        self.spectral_radius = float(np.max(np.abs(np.linalg.eigvals(self.reservoir_weights))))
        if not self.spectral_radius < 1.0:
            raise ValueError(f"wesn reservoir spectral radius must be < 1, got {self.spectral_radius}")
        self.centers = rng.uniform(-params.center_spread, params.center_spread, n)
        self._act = _ACTIVATION_CODES[params.activation]
        self._gain_dt = params.learning_rate * period
        self._leak = math.exp(-params.learning_rate * params.sigma * period)
        self._state = np.zeros(n)
        self._scratch = np.zeros(n)
        self._weights = np.zeros(n)
        self._output = 0.0
        self._norm = 0.0

    def reset(self) -> None:
        """Reservoir state and output weights back to zero; the reservoir draw is kept."""
        self._state[:] = 0.0
        self._weights[:] = 0.0
        self._output = 0.0
        self._norm = 0.0

    @property
    def input_weights(self) -> npt.NDArray[np.float64]:
        """W_in, shape (N, m), read-only (drawn at construction)."""
        view = self._input_weights_t.T
        view.flags.writeable = False
        return view

    @property
    def reservoir_weights(self) -> npt.NDArray[np.float64]:
        """W, shape (N, N), read-only (drawn and rescaled at construction)."""
        view = self._reservoir_weights_t.T
        view.flags.writeable = False
        return view

    @property
    def state(self) -> npt.NDArray[np.float64]:
        """Reservoir state X_k (copy), shape (N,)."""
        return self._state.copy()

    @property
    def weights(self) -> npt.NDArray[np.float64]:
        """Output weights Ŵ (copy), shape (N,), N·m."""
        return self._weights.copy()

    @property
    def weight_norm(self) -> float:
        """‖Ŵ‖₂ after the last step, N·m."""
        return self._norm

    @property
    def output(self) -> float:
        """F̂ of the last step, N·m."""
        return self._output

    def step(self, inputs: npt.NDArray[np.float64], error: float, *, learn: bool = True) -> float:
        """Advance the reservoir with Z_k, adapt Ŵ with the surface error e_k, return F̂_k.

        Parameters
        ----------
        inputs : ndarray, shape (n_inputs,)
            Z_k, float64, scaled to about [−1, 1].
        error : float
            Surface error e_k of the step the network serves (rad/s in the DSC chain).
        learn : bool
            False freezes Ŵ for this step (the reservoir still advances).

        Returns
        -------
        float
            F̂_k = Ŵᵀ·X_k, N·m (0 when the network is disabled).
        """
        if not self.params.enabled:
            return 0.0
        self._output, self._norm = _wesn_tick(
            self._state,
            self._scratch,
            self._input_weights_t,
            self._reservoir_weights_t,
            self.centers,
            inputs,
            self._weights,
            error,
            self._gain_dt,
            self._leak,
            self._act,
            self.params.morlet_frequency,
            learn,
        )
        return self._output

    def features(self, inputs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Reservoir update X_k = ψ(W_in·Z + W·X_{k−1} − c) without learning (advances state).

        Parameters
        ----------
        inputs : ndarray, shape (n_inputs,)
            Z_k.
        """
        self.step(inputs, 0.0, learn=False) if self.params.enabled else None
        return self._state.copy()


__all__ = ["Activation", "MotorWESNParams", "WESNParams", "WaveletEchoStateNetwork", "mexican_hat", "morlet"]
