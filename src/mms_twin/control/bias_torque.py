"""Bias torque on opposed motor pairs: the adaptive switching PPF law of docs/method.md §5, and the
constant bias of the ``dsc-chd-cbias`` baseline.

All torques are load-referred, N·m (u_i = n·τ_i); angles load side, rad.

Equations (docs/method.md §5; [ours] where marked)
------------------------------------------
Opposed pairs s = (+1, +1, −1, −1): motors 1–2 hold the load on one tooth flank, 3–4 on the other.

Engagement error of motor i, with z_i = θ_i − θ_m (measured) and α the backlash half-width::

    e_b,i = s_i·z_i − α − δ_b,       δ_b = T̂_b/k                     [ours]

δ_b is the mesh deflection the preload itself produces, so e_b,i = 0 is "on its flank with the
preload transmitted" for any stiffness k (on a 1e6 N·m/rad mesh it is far below an encoder count).

Activation β (hysteresis, [ours], docs/method.md §5): the target turns on when |T*| < T_on, or when a
motor that had reached the driving flank (sign(T*)·z_i ≥ f·α) falls back into the band
(|z_i| < f·α) while |T*| < T_off; it turns off when |T*| > T_off, and no state change happens
within ``min_dwell`` of the last one. T* here is the DSC's low-passed demand (the same one that
picks the flank in α2), so velocity ripple does not toggle it. β follows the target at a rate of
1/``ramp_time`` (ramp_time = 0: a jump), so ω starts and stops without a torque step.

Gap scaling [ours]: β also ramps the flank offset α·(1 − β) of the DSC's α2, so at every switch
the released pair crosses the free play 2α in one ramp, at 2α/ramp_time. The defaults are tuned
for the nominal α ≈ 1 mrad; on a wider gap the same ramp is a faster crossing whose feed-forward
reaches all four motors, and the switching's own demand transients re-trigger it (a
self-sustained on/off cycle, docs/method.md §5). With the crossing time t_c = 2α/v_c
(v_c = ``crossing_speed``) and g = max(1, t_c/ramp_time)::

    ramp = g·ramp_time,   dwell = g·min_dwell,   T_on, T_off → √g·T_on, √g·T_off

g = 1 (the tuned law, unchanged) while the nominal ramp covers 2α at <= v_c. √g is measured, not
derived: on the twin at g = 4, thresholds left at ×1 still cycle and ×g (T_off = 2.4 N·m, more
than the 4·T̂_b the initial preload holds on both flanks) is worse again; with ×√g the steady max
error (mean of 6 seeds) stays 0.38–0.45 mrad over 4–12 mrad of free play (docs/method.md §5,
deviation 5).

Funnel: ρ_b restarts at switch-on, ρ_b(t − t_on) of :mod:`mms_twin.control.ppf`; η_i = e_b,i/ρ_b and
ξ_i = ξ(η_i) (Han & Lee 2013a), clipped just inside the funnel so the law stays finite.

Law::

    m_i   = max(0, T̂_b − k_b·ξ_i)                                  (push of motor i on its flank)
    ω_i   = β·s_i·m_i·G/M_g(i)     G = ½·Σ_j m_j,  M_g = Σ_{j in i's pair} m_j            [ours]
    dT̂_b/dt = γ_b·( β·Σ_i(−ξ_i) − σ_b·T̂_b ),   T̂_b projected to [0, T_b,max]

The pair rescaling (ours) makes Σω_i = 0 exactly while keeping each motor's push on its own flank
(s_i·ω_i ≥ 0): each pair delivers the same total G, split within the pair in proportion to
what its motors ask for. The plain law ω_i = β·s_i·(T̂_b − k_b·ξ_i) alone sums to −k_b·Σ s_i·ξ_i ≠ 0.
Off (β = 0) means ω = 0 exactly and T̂_b only leaks.

Constant bias (Zhao & Hu 2005; the ``dsc-chd-cbias`` baseline): ω_i = s_i·T_b, β ≡ 1.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

from mms_twin.control.base import N_MOTORS
from mms_twin.control.ppf import PPFParams, rho

PAIR_SIGNS: tuple[float, float, float, float] = (1.0, 1.0, -1.0, -1.0)
"""s_i of docs/method.md §5: motors 1–2 push +, motors 3–4 push −."""

_FUNNEL_MARGIN = 1.0e-3  # η is kept this far inside (−δ, δ̄) so ξ stays finite


@dataclasses.dataclass(frozen=True, slots=True)
class AdaptiveBiasParams:
    """Adaptive switching bias torque with prescribed performance (docs/method.md §5).

    Attributes
    ----------
    torque_on : float
        T_on, N·m, load side, > 0: the bias turns on when the demanded total mesh torque |T*|
        falls below it (×√g on a wide gap, see crossing_speed).
    torque_off : float
        T_off, N·m, > torque_on: the bias turns off when |T*| rises above it (hysteresis; ×√g
        on a wide gap).
    band_fraction : float
        f in [0, 1]: a motor that had reached the driving flank and is back at |z_i| < f·α has
        lost contact; that turns the bias on while |T*| < T_off (0 disables this trigger).
    min_dwell : float
        s, >= 0: no switch within this time of the previous one (×g on a wide gap).
    ramp_time : float
        s, >= 0: β goes 0 → 1 (and back) at rate 1/ramp_time; 0 switches at once (and turns the
        gap scaling off).
    crossing_speed : float
        v_c, rad/s, load side, > 0: fastest crossing of the free play 2α the β ramp may command.
        When 2α/v_c > ramp_time, ramp_time and min_dwell are stretched by g = 2α/(v_c·ramp_time)
        and T_on, T_off raised by √g (module notes). The default 0.45 leaves the nominal
        α ≈ 1 mrad as tuned (2 mrad in 5 ms is 0.4 rad/s): g > 1 from α = 1.125 mrad on.
    initial_preload : float
        T̂_b(0), N·m per motor, load side, >= 0.
    max_preload : float
        Upper bound of the projection of T̂_b, N·m, >= initial_preload.
    gain : float
        k_b, N·m, >= 0: push per unit of transformed engagement error ξ.
    adaptation_rate : float
        γ_b, N·m/s, >= 0.
    leakage : float
        σ_b, 1/s·(1/N·m)·N·m = 1/s, >= 0: σ-modification of the preload law.
    funnel : PPFParams
        ρ_b(t) on the engagement error e_b (rad), restarted at each switch-on. Its ρ0 is widened
        to 1.5·(2α)/δ at construction if narrower, so a motor on the far flank starts inside.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    torque_on: float = 0.3
    torque_off: float = 0.6
    band_fraction: float = 0.5
    min_dwell: float = 0.02
    ramp_time: float = 5.0e-3
    crossing_speed: float = 0.45
    initial_preload: float = 0.3
    max_preload: float = 3.0
    gain: float = 0.3
    adaptation_rate: float = 2.0
    leakage: float = 1.0
    funnel: PPFParams = dataclasses.field(default_factory=PPFParams)

    def __post_init__(self) -> None:
        if not self.torque_on > 0:
            raise ValueError(f"bias.torque_on must be > 0, got {self.torque_on}")
        if not self.torque_off > self.torque_on:
            raise ValueError(
                f"bias.torque_off must be > bias.torque_on ({self.torque_on}), got {self.torque_off}"
            )
        if not 0 <= self.band_fraction <= 1:
            raise ValueError(f"bias.band_fraction must be in [0, 1], got {self.band_fraction}")
        if not self.crossing_speed > 0:
            raise ValueError(f"bias.crossing_speed must be > 0, got {self.crossing_speed}")
        for name in ("min_dwell", "ramp_time", "initial_preload", "gain", "adaptation_rate",
                     "leakage"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"bias.{name} must be >= 0, got {value}")
        if not self.max_preload >= self.initial_preload:
            raise ValueError(
                f"bias.max_preload must be >= bias.initial_preload ({self.initial_preload}), "
                f"got {self.max_preload}"
            )


@dataclasses.dataclass(frozen=True, slots=True)
class ConstantBiasParams:
    """Constant bias on the opposed pairs, always on (``dsc-chd-cbias``).

    Attributes
    ----------
    torque : float
        T_b, N·m per motor, load side, >= 0: ω_i = s_i·T_b.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    torque: float = 0.3

    def __post_init__(self) -> None:
        if not self.torque >= 0:
            raise ValueError(f"bias.torque must be >= 0, got {self.torque}")


class AdaptiveBiasTorque:
    """The adaptive switching PPF bias of docs/method.md §5 (module notes give the law).

    After each :meth:`update`, the attributes ``omega`` (ndarray (4,), N·m load side), ``beta``
    (activation in [0, 1]), ``preload`` (T̂_b, N·m), ``funnel_radius`` (ρ_b, rad), ``active``
    (target state) and ``funnel_clipped`` (1.0 if some η had to be clipped into the funnel) hold
    this tick's values. ``gap_factor`` (g >= 1), ``ramp_time`` and ``min_dwell`` (s),
    ``torque_on`` and ``torque_off`` (N·m) are the values in use after the gap scaling.

    Parameters
    ----------
    params : AdaptiveBiasParams
        Thresholds, gains, funnel.
    backlash_half_width : float
        α, rad, load side, >= 0.
    mesh_stiffness : float
        k, N·m/rad, load-referred, > 0 (for δ_b = T̂_b/k).
    period : float
        Control period, s, > 0.
    """

    def __init__(
        self,
        params: AdaptiveBiasParams,
        *,
        backlash_half_width: float,
        mesh_stiffness: float,
        period: float,
    ) -> None:
        if not period > 0:
            raise ValueError(f"bias period must be > 0, got {period}")
        self.params = params
        self.alpha = float(backlash_half_width)
        self.stiffness = float(mesh_stiffness)
        self.period = float(period)
        f = params.funnel
        self.rho0 = max(f.rho0, 1.5 * 2.0 * self.alpha / f.delta_lower)
        self.rho_inf = min(f.rho_inf, self.rho0)
        self._band = params.band_fraction * self.alpha
        # Gap scaling (module notes): g = 1 while the nominal ramp crosses 2α at <= v_c.
        crossing_time = 2.0 * self.alpha / params.crossing_speed
        g = max(1.0, crossing_time / params.ramp_time) if params.ramp_time > 0 else 1.0
        self.gap_factor = g
        self.ramp_time = g * params.ramp_time
        self.min_dwell = g * params.min_dwell
        self.torque_on = math.sqrt(g) * params.torque_on
        self.torque_off = math.sqrt(g) * params.torque_off
        self._beta_step = 1.0 if self.ramp_time <= 0 else self.period / self.ramp_time
        self.reset()

    def reset(self) -> None:
        """Back to the initial state: off, β = 0, T̂_b = initial_preload, ω = 0."""
        self.active = False
        self.beta = 0.0
        self.preload = self.params.initial_preload
        self.funnel_radius = self.rho0
        self.funnel_clipped = 0.0
        self.omega = np.zeros(N_MOTORS)
        self.omega_list = [0.0, 0.0, 0.0, 0.0]
        self._t_switch = -math.inf
        self._t_on = 0.0
        self._seated = [False] * 4

    def _switch(self, time: float, z: Sequence[float], demand: float) -> None:
        mag = abs(demand)
        flank = 1.0 if demand >= 0.0 else -1.0
        band = self._band
        lost_contact = False
        if not self.active and band > 0:
            # A motor is "seated" once it has reached the driving flank since the last
            # switch-off; a seated motor that falls back into the band lost contact. Motors
            # still crossing to the driving flank after a switch-off do not count (ours: else
            # every switch-off would trigger the next switch-on).
            for i in range(N_MOTORS):
                zi = float(z[i])
                if flank * zi >= band:
                    self._seated[i] = True
                elif self._seated[i] and abs(zi) < band:
                    lost_contact = True
                    self._seated[i] = False
        if time - self._t_switch < self.min_dwell:
            return
        if self.active:
            if mag > self.torque_off:
                self.active = False
                self._t_switch = time
                self._seated = [False] * 4
            return
        if mag < self.torque_on or (lost_contact and mag < self.torque_off):
            self.active = True
            self._t_switch = time
            self._t_on = time

    def update(self, time: float, z: Sequence[float], demand: float) -> npt.NDArray[np.float64]:
        """One control tick; returns ω (shape (4,), N·m load side, Σω = 0).

        ``omega_list`` holds the same four values as plain floats (the DSC's hot path).

        Parameters
        ----------
        time : float
            Controller clock, s.
        z : sequence of 4 floats or ndarray, shape (4,)
            Measured z_i = θ_i − θ_m, rad, load side.
        demand : float
            T*, demanded total mesh torque on the load, N·m (docs/method.md §4 step 2).
        """
        p = self.params
        self._switch(time, z, demand)
        if self.active:
            self.beta = min(1.0, self.beta + self._beta_step)
        else:
            self.beta = max(0.0, self.beta - self._beta_step)
        beta = self.beta
        f = p.funnel
        r = rho(time - self._t_on, self.rho0, self.rho_inf, f.decay)
        self.funnel_radius = r
        delta_b = self.preload / self.stiffness
        t_hat = self.preload
        pushes = [0.0, 0.0, 0.0, 0.0]
        xi_sum = 0.0
        clipped = 0.0
        d_lo = f.delta_lower
        d_hi = f.delta_upper
        lo = -d_lo + _FUNNEL_MARGIN
        hi = d_hi - _FUNNEL_MARGIN
        offset = self.alpha + delta_b
        gain = p.gain
        for i in range(N_MOTORS):
            eta = (PAIR_SIGNS[i] * z[i] - offset) / r
            if eta < lo:
                eta, clipped = lo, 1.0
            elif eta > hi:
                eta, clipped = hi, 1.0
            # ξ(η) of ppf.transform_scalar, inlined (hot path)
            xi = 0.5 * (math.log(eta + d_lo) - math.log(d_hi - eta))
            xi_sum += xi
            push = t_hat - gain * xi
            pushes[i] = push if push > 0.0 else 0.0
        self.funnel_clipped = clipped if beta > 0 else 0.0
        if beta > 0.0:
            group = 0.5 * (pushes[0] + pushes[1] + pushes[2] + pushes[3])
            pos = pushes[0] + pushes[1]
            neg = pushes[2] + pushes[3]
            w = [0.0, 0.0, 0.0, 0.0]
            for i, total in ((0, pos), (1, pos), (2, neg), (3, neg)):
                share = pushes[i] / total if total > 0.0 else 0.5
                w[i] = beta * PAIR_SIGNS[i] * group * share
            self.omega_list = w
            self.omega = np.array(w)
        else:
            self.omega_list = [0.0, 0.0, 0.0, 0.0]
            self.omega = np.zeros(N_MOTORS)
        # Preload adaptation (Euler), projected onto [0, max_preload].
        rate = p.adaptation_rate * (beta * (-xi_sum) - p.leakage * t_hat)
        t_hat = t_hat + self.period * rate
        self.preload = min(max(t_hat, 0.0), p.max_preload)
        return self.omega


class ConstantBiasTorque:
    """Constant opposed-pair bias ω_i = s_i·T_b, always on (β = 1).

    Same attributes after :meth:`update` as :class:`AdaptiveBiasTorque`.

    Parameters
    ----------
    params : ConstantBiasParams
        T_b.
    """

    def __init__(self, params: ConstantBiasParams) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        """Constant law: the state never changes; sets the attributes."""
        self.active = True
        self.beta = 1.0
        self.preload = self.params.torque
        self.funnel_radius = 0.0
        self.funnel_clipped = 0.0
        self.omega = np.array(PAIR_SIGNS) * self.params.torque
        self.omega_list = self.omega.tolist()

    def update(self, time: float, z: Sequence[float], demand: float) -> npt.NDArray[np.float64]:
        """Returns ω = s·T_b (shape (4,), N·m load side); the arguments are unused.

        Parameters
        ----------
        time : float
            Controller clock, s.
        z : sequence of 4 floats or ndarray, shape (4,)
            Measured z_i, rad.
        demand : float
            T*, N·m.
        """
        return self.omega.copy()


__all__ = [
    "PAIR_SIGNS",
    "AdaptiveBiasParams",
    "AdaptiveBiasTorque",
    "ConstantBiasParams",
    "ConstantBiasTorque",
]
