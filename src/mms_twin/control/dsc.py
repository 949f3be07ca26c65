"""The modified dynamic surface controller of docs/method.md §4, with its bias law of §5.

One class, :class:`DynamicSurfaceController`, configured by a filter bank (CHD or first-order
filter) and a bias law (none, constant, adaptive switching) gives the four DSC controllers of
docs/method.md §6: ``dsc-fof``, ``dsc-chd``, ``dsc-chd-cbias`` and ``proposed``.

Chain (load-referred: θ_i = φ_i/n, u_i = n·τ_i; N·m, rad, rad/s)
----------------------------------------------------------------
States x1 = θ_m, x2 = dθ_m/dt (load encoder), x3 = mean θ_i, x4 = mean dθ_i/dt (motor encoders),
z_i = θ_i − θ_m. Reference y_d, ẏ_d. Filters F(·) return (value, derivative).

1. e1 = x1 − y_d;  α1 = ẏ_d − k1·e1                                              [docs/method.md §4.1]
2. (ᾱ1, dᾱ1) = F1(α1);  e2 = x2 − ᾱ1;  F̂_m = WESN_m(Z_m; e2)                      [§4.2, §3]
   T* = J_m·(dᾱ1 − k2·e2 − e1) + F̂_m
   T*_f = low-pass(T*, τ_s)     (flank choice and bias switching; ours, docs/method.md)
   ω, β = bias(t, z, T*_f)                                                         [§5]
   α2 = x1 + r,  r = T*/(4k) + α·tanh(T*_f/T_s)·(1 − β)                            [§4.2]
3. (r̄, dr̄) = F2(r);  ᾱ2 = x1 + r̄,  dᾱ2 = x2 + dr̄  (only the offset is filtered)     [§4.3]
   e3 = x3 − ᾱ2;  α3 = dᾱ2 − k3·e3 − e2
   (−e2 is the backstepping cross term: it cancels the 4k·e2·e3 coupling in
   V = ½J_m·e1² + ½J_m·e2² + 2k·e3² + 2k·e4²; ours, the "usual cross term" of docs/method.md §4)
4. (ᾱ3, dᾱ3) = F3(α3);  e4 = x4 − ᾱ3;  F̂_i = WESN_i(Z_i; e4)                      [§4.4]
   v = J·(dᾱ3 − k4·e4 − e3) + T̂ + F̂_i
5. τ_c = clip(v/n, ±τ_max);  τ_i = τ_c + λ·(ω_i − k_s·(dθ_i/dt − x4))/n,  λ ∈ [0, 1] the
   largest factor keeping every |τ_i| <= τ_max (the zero-sum parts stay zero-sum)        [§4.5]

WESN inputs (ours): Z_m = clip((x2, ᾱ1)/v_s, −1, 1), Z_i = clip((x4, ᾱ3)/v_s, −1, 1), the
measured and the desired velocity of the axis the network serves (friction is a function of
velocity; the desired one adds the direction the controller is about to take).

Mean mesh torque T̂ (ours, see docs/method.md): ``"measured"`` is docs/method.md's ¼·Σ[k·D_α(z_i) +
c·ż_i·1(|z_i| ≥ α)] from measured z_i; ``"demand"`` is T*/4, the torque the load asked for (rigid
train). On a stiff mesh the measured form multiplies an encoder count by k (1e6 N·m/rad × 1e-5 rad
= 10 N·m of noise) and its mode (√(k/J) ≈ 4500 rad/s) is far beyond a 1 kHz loop, so ``"auto"``
takes ``"measured"`` only while √(k/J)·T < ``mesh_mode_limit`` (default 1: the mesh mode is
resolvable by the loop) and ``"demand"`` otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

from mms_twin._jit import njit
from mms_twin.control.base import N_MOTORS, ControlOutput, DesignModel, Measurement, Reference
from mms_twin.interface import SignalValues
from mms_twin.control.bias_torque import (
    AdaptiveBiasParams,
    AdaptiveBiasTorque,
    ConstantBiasParams,
    ConstantBiasTorque,
)
from mms_twin.control.bias_torque import (
    _S_ACTIVE,
    _S_BETA,
    _S_FLANKS_MEASURED,
    _S_OMEGA,
    _S_OUTSIDE,
    _S_PRELOAD,
    _S_RADIUS,
    _advance_kernel,
)
from mms_twin.control.chd import CHDParams, ContinuousHybridDifferentiator, chd_advance
from mms_twin.control.fof import FirstOrderFilter, FOFParams
from mms_twin.control.wesn import MotorWESNParams, WaveletEchoStateNetwork, WESNParams, _wesn_tick

MeshTorqueEstimate = Literal["auto", "measured", "demand"]


class FilterBank(Protocol):
    """What the chain needs from its filters: CHD or first-order filter, 3 channels."""

    kind: str

    def reset(self) -> None: ...

    def update_channel(self, channel: int, value: float) -> tuple[float, float]: ...


class BiasLaw(Protocol):
    """What the chain needs from a bias law (see :mod:`mms_twin.control.bias_torque`)."""

    beta: float
    preload: float
    funnel_radius: float
    outside_funnel: float
    flanks_measured: float
    active: bool

    def reset(self) -> None: ...

    omega_list: list[float]

    def advance(
        self, time: float, z: list[float], demand: float, z_rate: list[float] | None = None
    ) -> None: ...

    def readout(self) -> tuple[list[float], float, tuple[float, float, float, float, float]]: ...


@dataclasses.dataclass(frozen=True, slots=True)
class DSCParams:
    """Parameters shared by every DSC variant (docs/method.md §4).

    Attributes
    ----------
    k1 : float
        Load position gain, 1/s, > 0.
    k2 : float
        Load velocity gain, 1/s, > 0.
    k3 : float
        Motor position (relative to ᾱ2) gain, 1/s, > 0.
    k4 : float
        Motor velocity gain, 1/s, > 0.
    sign_smoothing : float
        T_s, N·m, > 0: width of the smooth sign tanh(T*_f/T_s) that puts the motors on the
        driving flank (α offset of α2).
    sign_filter_time : float
        τ_s, s, >= 0: time constant of the first-order low-pass T*_f of the demand used for the
        flank choice and the bias switching (0: unfiltered).
    mesh_torque_estimate : {"auto", "measured", "demand"}
        Source of the mean mesh torque T̂ in step 4 (module notes).
    mesh_mode_limit : float
        ``"auto"`` uses ``"measured"`` while √(k/J)·T < this, > 0.
    sync_gain : float
        k_s, N·m·s/rad, >= 0: optional velocity synchronisation −k_s·(dθ_i/dt − x4).
    wesn_load : WESNParams
        WESN_m, approximates load friction and disturbance (adapted with e2).
    wesn_motor : MotorWESNParams
        WESN_i, approximates mean motor friction and disturbance (adapted with e4); off by
        default (see :class:`~mms_twin.control.wesn.MotorWESNParams`).
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    k1: float = 40.0
    k2: float = 40.0
    k3: float = 40.0
    k4: float = 40.0
    sign_smoothing: float = 0.5
    sign_filter_time: float = 0.03
    mesh_torque_estimate: MeshTorqueEstimate = "demand"
    mesh_mode_limit: float = 1.0
    sync_gain: float = 0.0
    wesn_load: WESNParams = dataclasses.field(default_factory=WESNParams)
    wesn_motor: MotorWESNParams = dataclasses.field(default_factory=MotorWESNParams)

    def __post_init__(self) -> None:
        if not self.sign_filter_time >= 0:
            raise ValueError(f"dsc.sign_filter_time must be >= 0, got {self.sign_filter_time}")
        for name in ("k1", "k2", "k3", "k4", "sign_smoothing", "mesh_mode_limit"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"dsc.{name} must be > 0, got {value}")
        if not self.sync_gain >= 0:
            raise ValueError(f"dsc.sync_gain must be >= 0, got {self.sync_gain}")
        if self.mesh_torque_estimate not in ("auto", "measured", "demand"):
            raise ValueError(
                "dsc.mesh_torque_estimate must be one of ['auto', 'demand', 'measured'], "
                f"got {self.mesh_torque_estimate!r}"
            )


@dataclasses.dataclass(frozen=True, slots=True)
class DSCFOFParams(DSCParams):
    """``dsc-fof``: the chain with first-order filters, WESN on, no bias.

    Attributes
    ----------
    fof : FOFParams
        The three first-order filters (one time constant).
    """

    fof: FOFParams = dataclasses.field(default_factory=FOFParams)


@dataclasses.dataclass(frozen=True, slots=True)
class DSCCHDParams(DSCParams):
    """``dsc-chd``: the chain with continuous hybrid differentiators, WESN on, no bias.

    Attributes
    ----------
    chd : CHDParams
        The three CHDs (one set of gains).
    """

    chd: CHDParams = dataclasses.field(default_factory=CHDParams)


@dataclasses.dataclass(frozen=True, slots=True)
class DSCCHDConstantBiasParams(DSCCHDParams):
    """``dsc-chd-cbias``: ``dsc-chd`` plus a constant opposed-pair bias, always on.

    Attributes
    ----------
    bias : ConstantBiasParams
        T_b per motor.
    """

    bias: ConstantBiasParams = dataclasses.field(default_factory=ConstantBiasParams)


@dataclasses.dataclass(frozen=True, slots=True)
class ProposedParams(DSCCHDParams):
    """``proposed``: ``dsc-chd`` plus the adaptive switching PPF bias of docs/method.md §5.

    Attributes
    ----------
    bias : AdaptiveBiasParams
        Thresholds, gains and funnel of the bias law.
    """

    bias: AdaptiveBiasParams = dataclasses.field(default_factory=AdaptiveBiasParams)


SIGNAL_NAMES: tuple[str, ...] = (
    "e1",
    "e2",
    "e3",
    "e4",
    "alpha1",
    "alpha1_filtered",
    "alpha1_rate",
    "alpha2",
    "alpha2_filtered",
    "alpha2_rate",
    "alpha3",
    "alpha3_filtered",
    "alpha3_rate",
    "demand_torque",
    "mesh_torque_estimate",
    "load_friction_estimate",
    "motor_friction_estimate",
    "wesn_load_weight_norm",
    "wesn_motor_weight_norm",
    "common_command",
    "bias_activation",
    "bias_active",
    "bias_preload",
    "bias_funnel_radius",
    "bias_outside_funnel",
    "bias_flanks_measured",
    "saturated",
)
"""Signals every DSC variant logs (load-referred units: rad, rad/s, N·m; flags 0/1)."""
_SIGNAL_INDEX = SignalValues.index_of(SIGNAL_NAMES)

# -- the whole tick compiled (CHD filters): the same operations as DynamicSurfaceController.step --
_G_N, _G_K, _G_ALPHA, _G_JM, _G_JI, _G_K1, _G_K2, _G_K3, _G_K4 = 0, 1, 2, 3, 4, 5, 6, 7, 8
_G_SIGN_SMOOTHING, _G_SIGN_GAIN, _G_VS_LOAD, _G_VS_MOTOR, _G_MEASURED, _G_C, _G_KS, _G_LIMIT = (
    9, 10, 11, 12, 13, 14, 15, 16)
_N_SIGNALS = len(SIGNAL_NAMES)
# _dsc_tick's ``lp``: (started, T*_f), then scratch for the tick's small vectors
_W_THETA, _W_OMEGA_MOTOR, _W_Z, _W_ZL, _W_OMEGA, _W_LOGGED, _W_Z_RATE, _W_ZM, _W_PARTS, _W_SIZE = (
    2, 6, 10, 14, 16, 20, 25, 29, 31, 35)


@njit(cache=True)
def _chd_channel(bank: npt.NDArray[np.float64], channel: int, value: float,
                 cg: npt.NDArray[np.float64]) -> tuple[float, float]:
    """ContinuousHybridDifferentiator.update_channel on its state array (rows x, dx, v_prev,
    started); ``cg`` its gains (period, n_substeps, ε, a1, a2, b1, b2, p, q)."""
    if bank[3, channel] == 0.0:
        bank[0, channel] = value
        bank[1, channel] = 0.0
        bank[2, channel] = value
        bank[3, channel] = 1.0
        return value, 0.0
    x, dx = chd_advance(bank[0, channel], bank[1, channel], bank[2, channel], value,
                        cg[0], int(cg[1]), cg[2], cg[3], cg[4], cg[5], cg[6], cg[7], cg[8])  # fmt: skip
    bank[0, channel] = x
    bank[1, channel] = dx
    bank[2, channel] = value
    return x, dx


@njit(cache=True)
def _wesn(x, x_new, w_in_t, w_res_t, centers, w_hat, cfg, z, error):  # type: ignore[no-untyped-def]
    """WaveletEchoStateNetwork.step; ``w_in_t``, ``w_res_t`` its weights transposed (as
    :func:`~mms_twin.control.wesn._wesn_tick` reads them); ``cfg`` = (enabled, ΓT, leak,
    activation, ω0, ‖Ŵ‖, F̂), the last two updated in place."""
    if cfg[0] == 0.0:
        return 0.0
    out, norm = _wesn_tick(x, x_new, w_in_t, w_res_t, centers, z, w_hat, error, cfg[1], cfg[2],
                           int(cfg[3]), cfg[4], True)  # fmt: skip
    cfg[5] = norm
    cfg[6] = out
    return out


@njit(cache=True)
def _dsc_tick(  # type: ignore[no-untyped-def]
    phi, dphi, x1, x2, time, ref_angle, ref_velocity, g, cg, bank, lp,
    wl_x, wl_xn, wl_win, wl_wres, wl_c, wl_w, wl_cfg, wm_x, wm_xn, wm_win, wm_wres, wm_c, wm_w, wm_cfg,
    bias_kind, bias_s, bias_p, const_bias, out,
):
    """One tick of :meth:`DynamicSurfaceController.step` with CHD filters, as written there
    (module notes), in one compiled call. ``bias_kind`` 0 none, 1 constant (``const_bias`` =
    ω_1..4, β, active, preload, ρ, outside, flanks), 2 adaptive (its kernel on ``bias_s``,
    ``bias_p``). ``lp`` = (started, T*_f, then scratch for the tick's small vectors: views of
    it, so a tick allocates nothing). Writes ``out`` = τ (4, N·m motor side), the applied bias
    (4), then the signals of SIGNAL_NAMES."""
    n = g[_G_N]
    k = g[_G_K]
    alpha = g[_G_ALPHA]
    inv_n = 1.0 / n
    theta = lp[_W_THETA:_W_THETA + 4]
    omega_motor = lp[_W_OMEGA_MOTOR:_W_OMEGA_MOTOR + 4]
    z = lp[_W_Z:_W_Z + 4]
    for i in range(4):
        theta[i] = phi[i] * inv_n
    for i in range(4):
        omega_motor[i] = dphi[i] * inv_n
    x3 = 0.25 * (theta[0] + theta[1] + theta[2] + theta[3])
    x4 = 0.25 * (omega_motor[0] + omega_motor[1] + omega_motor[2] + omega_motor[3])
    for i in range(4):
        z[i] = theta[i] - x1
    e1 = x1 - ref_angle
    a1 = ref_velocity - g[_G_K1] * e1
    a1f, a1r = _chd_channel(bank, 0, a1, cg)
    e2 = x2 - a1f
    vs = g[_G_VS_LOAD]
    zl = lp[_W_ZL:_W_ZL + 2]
    zl[0] = min(max(x2 / vs, -1.0), 1.0)
    zl[1] = min(max(a1f / vs, -1.0), 1.0)
    f_load = _wesn(wl_x, wl_xn, wl_win, wl_wres, wl_c, wl_w, wl_cfg, zl, e2)
    demand = g[_G_JM] * (a1r - g[_G_K2] * e2 - e1) + f_load
    if lp[0] == 0.0:
        lp[0] = 1.0
        lp[1] = demand
    lp[1] += g[_G_SIGN_GAIN] * (demand - lp[1])
    demand_lp = lp[1]
    omega = lp[_W_OMEGA:_W_OMEGA + 4]
    logged = lp[_W_LOGGED:_W_LOGGED + 5]
    omega[:] = 0.0
    logged[:] = 0.0
    beta = 0.0
    if bias_kind == 2:
        z_rate = lp[_W_Z_RATE:_W_Z_RATE + 4]
        for i in range(4):
            z_rate[i] = omega_motor[i] - x2
        _advance_kernel(bias_s, bias_p, time, z, demand_lp, z_rate, True)
        for i in range(4):
            omega[i] = bias_s[_S_OMEGA + i]
        beta = bias_s[_S_BETA]
        logged[0] = bias_s[_S_ACTIVE]
        logged[1] = bias_s[_S_PRELOAD]
        logged[2] = bias_s[_S_RADIUS]
        logged[3] = bias_s[_S_OUTSIDE]
        logged[4] = bias_s[_S_FLANKS_MEASURED]
    elif bias_kind == 1:
        for i in range(4):
            omega[i] = const_bias[i]
        beta = const_bias[4]
        for j in range(5):
            logged[j] = const_bias[5 + j]
    flank = math.tanh(demand_lp / g[_G_SIGN_SMOOTHING])
    offset = demand / (4.0 * k) + alpha * flank * (1.0 - beta)
    a2 = x1 + offset
    rf, rr = _chd_channel(bank, 1, offset, cg)
    a2f = x1 + rf
    a2r = x2 + rr
    e3 = x3 - a2f
    a3 = a2r - g[_G_K3] * e3 - e2
    a3f, a3r = _chd_channel(bank, 2, a3, cg)
    e4 = x4 - a3f
    vs = g[_G_VS_MOTOR]
    zm = lp[_W_ZM:_W_ZM + 2]
    zm[0] = min(max(x4 / vs, -1.0), 1.0)
    zm[1] = min(max(a3f / vs, -1.0), 1.0)
    f_motor = _wesn(wm_x, wm_xn, wm_win, wm_wres, wm_c, wm_w, wm_cfg, zm, e4)
    if g[_G_MEASURED] != 0.0:
        c = g[_G_C]
        total = 0.0
        for i in range(4):
            zi = z[i]
            wi = omega_motor[i]
            if zi > alpha:
                total += k * (zi - alpha) + c * (wi - x2)
            elif zi < -alpha:
                total += k * (zi + alpha) + c * (wi - x2)
        t_hat = 0.25 * total
    else:
        t_hat = 0.25 * demand
    v = g[_G_JI] * (a3r - g[_G_K4] * e4 - e3) + t_hat + f_motor
    ks = g[_G_KS]
    limit = g[_G_LIMIT]
    saturated = 0.0
    common = v * inv_n
    if common > limit:
        common = limit
        saturated = 1.0
    elif common < -limit:
        common = -limit
        saturated = 1.0
    for i in range(4):
        out[i] = common
        out[4 + i] = 0.0
    if bias_kind != 0 or ks > 0.0:
        parts = lp[_W_PARTS:_W_PARTS + 4]
        scale = 1.0
        for i in range(4):
            part = 0.0 if bias_kind == 0 else omega[i]
            if ks > 0.0:
                part -= ks * (omega_motor[i] - x4)
            part *= inv_n
            parts[i] = part
            room = limit - common if part > 0.0 else limit + common
            if abs(part) * scale > room:
                scale = room / abs(part)
        if scale < 1.0:
            saturated = 1.0
        for i in range(4):
            out[i] = common + scale * parts[i]
        if bias_kind != 0:
            for i in range(4):
                out[4 + i] = scale * omega[i] * inv_n
    sig = out[8:]
    sig[0], sig[1], sig[2], sig[3] = e1, e2, e3, e4
    sig[4], sig[5], sig[6], sig[7], sig[8], sig[9] = a1, a1f, a1r, a2, a2f, a2r
    sig[10], sig[11], sig[12] = a3, a3f, a3r
    sig[13], sig[14], sig[15], sig[16] = demand, t_hat, f_load, f_motor
    sig[17], sig[18], sig[19] = wl_cfg[5], wm_cfg[5], v
    sig[20] = beta
    for j in range(5):
        sig[21 + j] = logged[j]
    sig[26] = saturated


class DynamicSurfaceController:
    """The chain of the module notes, with a filter bank and an optional bias law.

    Parameters
    ----------
    name : str
        Registry name (``"dsc-fof"``, ``"dsc-chd"``, ``"dsc-chd-cbias"``, ``"proposed"``).
    params : DSCParams
        Gains and WESN settings.
    filters : FilterBank
        Three-channel CHD or first-order filter bank (channels α1, α2, α3).
    bias : BiasLaw or None
        Bias law, or None for none (ω = 0, β = 0).
    design : DesignModel
        Nominal plant, load-referred.
    control_period : float
        T, s, > 0.
    rng : numpy.random.Generator
        Draws the two WESN reservoirs (load first, then motor), once.
    """

    def __init__(
        self,
        name: str,
        params: DSCParams,
        *,
        filters: FilterBank,
        bias: BiasLaw | None,
        design: DesignModel,
        control_period: float,
        rng: np.random.Generator,
    ) -> None:
        if not control_period > 0:
            raise ValueError(f"control_period must be > 0, got {control_period}")
        self.name = name
        self.params = params
        self.design = design
        self.control_period = float(control_period)
        self.filters = filters
        self.bias = bias
        self.signal_names = SIGNAL_NAMES
        self.wesn_load = WaveletEchoStateNetwork(
            params.wesn_load, n_inputs=2, period=control_period, rng=rng
        )
        self.wesn_motor = WaveletEchoStateNetwork(
            params.wesn_motor, n_inputs=2, period=control_period, rng=rng
        )
        mode = params.mesh_torque_estimate
        if mode == "auto":
            mesh_mode = math.sqrt(design.mesh_stiffness / design.motor_inertia)
            mode = "measured" if mesh_mode * control_period < params.mesh_mode_limit else "demand"
        self.mesh_torque_mode: str = mode
        self._sign_gain = (
            1.0 if params.sign_filter_time <= 0
            else 1.0 - math.exp(-control_period / params.sign_filter_time)
        )
        self._demand_lp: float | None = None
        self._z_load = np.zeros(2)
        self._z_motor = np.zeros(2)
        self._lp = np.zeros(_W_SIZE)  # the compiled tick's (started, T*_f) and its scratch
        self._const_bias = np.zeros(10)
        self._fused: tuple | None = None
        if isinstance(filters, ContinuousHybridDifferentiator) and (
            bias is None or isinstance(bias, (AdaptiveBiasTorque, ConstantBiasTorque))
        ):
            # The whole tick as one compiled call (_dsc_tick) on the parts' own state arrays;
            # the same operations as the Python chain below, so the same numbers bit for bit.
            gains = np.zeros(17)
            gains[[_G_N, _G_K, _G_ALPHA, _G_JM, _G_JI]] = (
                design.gear_ratio, design.mesh_stiffness, design.backlash_half_width,
                design.load_inertia, design.motor_inertia)  # fmt: skip
            gains[[_G_K1, _G_K2, _G_K3, _G_K4]] = (params.k1, params.k2, params.k3, params.k4)
            gains[[_G_SIGN_SMOOTHING, _G_SIGN_GAIN, _G_VS_LOAD, _G_VS_MOTOR]] = (
                params.sign_smoothing, self._sign_gain, params.wesn_load.input_scale,
                params.wesn_motor.input_scale)  # fmt: skip
            gains[[_G_MEASURED, _G_C, _G_KS, _G_LIMIT]] = (
                1.0 if mode == "measured" else 0.0, design.mesh_damping, params.sync_gain,
                design.torque_limit)  # fmt: skip
            self._wesn_cfg = (self._wesn_config(self.wesn_load), self._wesn_config(self.wesn_motor))
            kind = 0 if bias is None else (2 if isinstance(bias, AdaptiveBiasTorque) else 1)
            bias_s = bias._s if kind == 2 else np.zeros(1)
            bias_p = bias._p if kind == 2 else np.zeros(1)
            self._fused = (
                gains, np.array(filters._gains, dtype=np.float64), filters._bank, self._lp,
                *self._wesn_arrays(self.wesn_load, self._wesn_cfg[0]),
                *self._wesn_arrays(self.wesn_motor, self._wesn_cfg[1]),
                kind, bias_s, bias_p, self._const_bias,
            )  # fmt: skip
        self.reset()

    @staticmethod
    def _wesn_config(net: WaveletEchoStateNetwork) -> npt.NDArray[np.float64]:
        return np.array([1.0 if net.params.enabled else 0.0, net._gain_dt, net._leak, float(net._act),
                         net.params.morlet_frequency, net._norm, net._output])  # fmt: skip

    @staticmethod
    def _wesn_arrays(net: WaveletEchoStateNetwork, cfg: npt.NDArray[np.float64]) -> tuple:
        return (net._state, net._scratch, net._input_weights_t, net._reservoir_weights_t, net.centers,
                net._weights, cfg)  # fmt: skip

    def reset(self) -> None:
        """Filters, WESN states and weights, and bias law back to their initial state."""
        self.filters.reset()
        self._demand_lp = None
        self._lp[:] = 0.0
        self.wesn_load.reset()
        self.wesn_motor.reset()
        if self.bias is not None:
            self.bias.reset()
        if self._fused is not None:
            for net, cfg in zip((self.wesn_load, self.wesn_motor), self._wesn_cfg, strict=True):
                cfg[5], cfg[6] = net._norm, net._output
            if isinstance(self.bias, ConstantBiasTorque):
                omega, beta, logged = self.bias.readout()
                self._const_bias[:] = [*omega, beta, *logged]

    def step(self, measurement: Measurement, reference: Reference) -> ControlOutput:
        """One control tick of docs/method.md §4 steps 1–5 (module notes).

        Parameters
        ----------
        measurement : Measurement
            Encoder readings (motor side angles/velocities are divided by n here).
        reference : Reference
            y_d and ẏ_d of the load (ÿ_d is not used: the chain differentiates α1 itself).

        Returns
        -------
        ControlOutput
            Motor torques (motor side, bias included, within the limit), the bias part as
            applied (motor side, Σ = 0 also under saturation), and the signals of :data:`SIGNAL_NAMES`.
        """
        if self._fused is not None:
            return self._fused_step(measurement, reference)
        p = self.params
        d = self.design
        n = d.gear_ratio
        k = d.mesh_stiffness
        alpha = d.backlash_half_width
        jm = d.load_inertia
        ji = d.motor_inertia
        filt = self.filters.update_channel

        # Plain floats from here on: tiny numpy calls cost more than the arithmetic.
        phi = measurement.motor_angles.tolist()
        dphi = measurement.motor_velocities.tolist()
        inv_n = 1.0 / n
        x1 = float(measurement.load_angle)
        x2 = float(measurement.load_velocity)
        theta = [a * inv_n for a in phi]
        omega_motor = [w * inv_n for w in dphi]
        x3 = 0.25 * (theta[0] + theta[1] + theta[2] + theta[3])
        x4 = 0.25 * (omega_motor[0] + omega_motor[1] + omega_motor[2] + omega_motor[3])
        z = [th - x1 for th in theta]

        # Step 1 (docs/method.md §4.1).
        e1 = x1 - reference.angle
        a1 = reference.velocity - p.k1 * e1
        # Step 2 (§4.2): filtered α1, load WESN, demanded mesh torque, bias, α2.
        a1f, a1r = filt(0, a1)
        e2 = x2 - a1f
        vs = p.wesn_load.input_scale
        zl = self._z_load
        zl[0] = min(max(x2 / vs, -1.0), 1.0)
        zl[1] = min(max(a1f / vs, -1.0), 1.0)
        f_load = self.wesn_load.step(zl, e2)
        demand = jm * (a1r - p.k2 * e2 - e1) + f_load
        # Flank choice and bias switching from the low-passed demand (ours: a raw T* flips with
        # every velocity ripple and the motors then rattle across the gap, docs/method.md).
        if self._demand_lp is None:
            self._demand_lp = demand
        self._demand_lp += self._sign_gain * (demand - self._demand_lp)
        demand_lp = self._demand_lp
        bias = self.bias
        if bias is not None:
            bias.advance(measurement.time, z, demand_lp, [w - x2 for w in omega_motor])
            omega, beta, bias_logged = bias.readout()
        else:
            omega = None
            beta = 0.0
            bias_logged = (0.0, 0.0, 0.0, 0.0, 0.0)
        flank = math.tanh(demand_lp / p.sign_smoothing)
        offset = demand / (4.0 * k) + alpha * flank * (1.0 - beta)
        a2 = x1 + offset
        # Step 3 (§4.3): only the offset r of α2 = x1 + r is filtered; x1 is measured and enters
        # as is (filtering it would add the CHD's lag of the load angle to e3).
        rf, rr = filt(1, offset)
        a2f = x1 + rf
        a2r = x2 + rr
        e3 = x3 - a2f
        a3 = a2r - p.k3 * e3 - e2
        # Step 4 (§4.4): filtered α3, motor WESN, mesh torque estimate, common command.
        a3f, a3r = filt(2, a3)
        e4 = x4 - a3f
        vs = p.wesn_motor.input_scale
        zm = self._z_motor
        zm[0] = min(max(x4 / vs, -1.0), 1.0)
        zm[1] = min(max(a3f / vs, -1.0), 1.0)
        f_motor = self.wesn_motor.step(zm, e4)
        if self.mesh_torque_mode == "measured":
            c = d.mesh_damping
            total = 0.0
            for zi, wi in zip(z, omega_motor):
                if zi > alpha:
                    total += k * (zi - alpha) + c * (wi - x2)
                elif zi < -alpha:
                    total += k * (zi + alpha) + c * (wi - x2)
            t_hat = 0.25 * total
        else:
            t_hat = 0.25 * demand
        v = ji * (a3r - p.k4 * e4 - e3) + t_hat + f_motor
        # Step 5 (§4.5): the common command is clipped first, then the per-motor parts
        # (ω_i − k_s·(θ̇_i − x4), both zero-sum) are scaled by one factor λ in [0, 1] so that
        # every motor stays within the limit: the applied parts still sum to zero.
        ks = p.sync_gain
        limit = d.torque_limit
        saturated = 0.0
        common = v * inv_n
        if common > limit:
            common, saturated = limit, 1.0
        elif common < -limit:
            common, saturated = -limit, 1.0
        tau = [common, common, common, common]
        bias_motor = None
        if omega is not None or ks > 0.0:
            parts = [0.0] * N_MOTORS
            scale = 1.0
            for i in range(N_MOTORS):
                part = 0.0 if omega is None else omega[i]
                if ks > 0.0:
                    part -= ks * (omega_motor[i] - x4)
                part *= inv_n
                parts[i] = part
                room = limit - common if part > 0.0 else limit + common
                if abs(part) * scale > room:
                    scale = room / abs(part)
            if scale < 1.0:
                saturated = 1.0
            for i in range(N_MOTORS):
                tau[i] = common + scale * parts[i]
            if omega is not None:
                bias_motor = np.array([scale * w * inv_n for w in omega])
        values = (
            e1, e2, e3, e4,
            a1, a1f, a1r, a2, a2f, a2r, a3, a3f, a3r,
            demand, t_hat, f_load, f_motor,
            self.wesn_load.weight_norm, self.wesn_motor.weight_norm, v,
            beta, *bias_logged, saturated,
        )  # fmt: skip
        return ControlOutput(
            motor_torque=np.array(tau),
            bias_torque=np.zeros(N_MOTORS) if bias_motor is None else bias_motor,
            signals=SignalValues(SIGNAL_NAMES, _SIGNAL_INDEX, values),
        )

    @property
    def compiled_tick(self) -> tuple | None:
        """The arguments of :func:`_dsc_tick` after (time, y_d, ẏ_d) and before ``out``, for a
        caller that runs the tick inside its own compiled loop (run/fused.py), or None when
        this controller's tick is not compiled; such a caller calls :meth:`sync_compiled_state`
        when it hands control back."""
        return self._fused

    def sync_compiled_state(self) -> None:
        """The Python mirrors of the compiled tick's state (WESN ‖Ŵ‖ and F̂, T*_f) from its
        arrays, as after :meth:`step`."""
        for net, cfg in zip((self.wesn_load, self.wesn_motor), self._wesn_cfg, strict=True):
            if cfg[0]:
                net._norm, net._output = float(cfg[5]), float(cfg[6])
        self._demand_lp = float(self._lp[1])

    def _fused_step(self, measurement: Measurement, reference: Reference) -> ControlOutput:
        """:meth:`step` as one compiled call (CHD filters; module notes)."""
        out = np.empty(8 + _N_SIGNALS)
        _dsc_tick(
            measurement.motor_angles, measurement.motor_velocities, float(measurement.load_angle),
            float(measurement.load_velocity), float(measurement.time), float(reference.angle),
            float(reference.velocity), *self._fused, out,
        )  # fmt: skip
        self.sync_compiled_state()
        values = out.tolist()
        return ControlOutput(
            motor_torque=out[:N_MOTORS],
            bias_torque=out[N_MOTORS:2 * N_MOTORS],
            signals=SignalValues(SIGNAL_NAMES, _SIGNAL_INDEX, tuple(values[2 * N_MOTORS:])),
        )


def make_dsc(
    name: str,
    params: DSCParams,
    *,
    design: DesignModel,
    control_period: float,
    rng: np.random.Generator,
) -> DynamicSurfaceController:
    """Build a DSC variant from its parameter type: filters from ``fof``/``chd``, bias from ``bias``.

    Parameters
    ----------
    name : str
        Registry name given to the controller.
    params : DSCFOFParams or DSCCHDParams or DSCCHDConstantBiasParams or ProposedParams
        Which sub-tables it has decides the parts.
    design : DesignModel
        Nominal plant.
    control_period : float
        s.
    rng : numpy.random.Generator
        Reservoir draws.
    """
    filters: FilterBank
    if isinstance(params, DSCFOFParams):
        filters = FirstOrderFilter(params.fof, period=control_period, n_channels=3)
    elif isinstance(params, DSCCHDParams):
        filters = ContinuousHybridDifferentiator(params.chd, period=control_period, n_channels=3)
    else:
        raise TypeError(f"{name}: parameters must name a filter (fof or chd), got {type(params)}")
    bias: BiasLaw | None = None
    bias_params = getattr(params, "bias", None)
    if isinstance(bias_params, ConstantBiasParams):
        bias = ConstantBiasTorque(bias_params)
    elif isinstance(bias_params, AdaptiveBiasParams):
        bias = AdaptiveBiasTorque(
            bias_params,
            backlash_half_width=design.backlash_half_width,
            mesh_stiffness=design.mesh_stiffness,
            motor_inertia=design.motor_inertia,
            period=control_period,
        )
    return DynamicSurfaceController(
        name,
        params,
        filters=filters,
        bias=bias,
        design=design,
        control_period=control_period,
        rng=rng,
    )



@dataclasses.dataclass(frozen=True)
class DSCFactory:
    """Registry factory of one DSC variant (:mod:`mms_twin.control.registry`): called as
    ``factory(design=..., control_period=..., rng=..., params=...)`` like any plugin.

    Attributes
    ----------
    name : str
        Registry name given to the controllers it builds.
    Params : type
        The parameter dataclass ``[controllers.<name>]`` validates into; which sub-tables it has
        (``fof``/``chd``, ``bias``) decides the parts (see :func:`make_dsc`).
    """

    name: str
    Params: type[DSCParams]

    def __call__(
        self,
        *,
        design: DesignModel,
        control_period: float,
        rng: np.random.Generator,
        params: DSCParams | None = None,
    ) -> DynamicSurfaceController:
        """Build the variant with ``params`` (default: :attr:`Params` defaults)."""
        return make_dsc(
            self.name,
            self.Params() if params is None else params,
            design=design,
            control_period=control_period,
            rng=rng,
        )


DSC_FOF = DSCFactory("dsc-fof", DSCFOFParams)
"""§4 chain with first-order filters, WESN, no bias."""
DSC_CHD = DSCFactory("dsc-chd", DSCCHDParams)
"""§4 chain with the CHD, WESN, no bias."""
DSC_CHD_CBIAS = DSCFactory("dsc-chd-cbias", DSCCHDConstantBiasParams)
"""``dsc-chd`` with the constant opposed-pair bias."""
PROPOSED = DSCFactory("proposed", ProposedParams)
"""``dsc-chd`` with the adaptive switching PPF bias (docs/method.md §5)."""

__all__ = [
    "DSC_CHD",
    "DSC_CHD_CBIAS",
    "DSC_FOF",
    "PROPOSED",
    "SIGNAL_NAMES",
    "DSCFactory",
    "DSCCHDConstantBiasParams",
    "DSCCHDParams",
    "DSCFOFParams",
    "DSCParams",
    "DynamicSurfaceController",
    "MeshTorqueEstimate",
    "ProposedParams",
    "make_dsc",
]
