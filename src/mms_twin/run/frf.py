"""``mms-twin model frf``: the plant's frequency response from a chirp, twin against lumped model.

All four motors get the same torque τ(t) = offset + A·sin φ(t), an exponential chirp from f0 to
f1 over T seconds (φ(t) = 2π·f0·T/ln(f1/f0)·(e^{t·ln(f1/f0)/T} − 1): equal time per octave), open
loop, without friction or disturbance, sampled at every physics step. Two responses are
estimated, both over the mean motor torque τ (N·m, motor side):

- ``load``: load angle θ_m / τ, rad/(N·m);
- ``motor``: mean motor angle φ̄ (motor side) / τ, rad/(N·m).

Each is H(f) = V(f)/(j2πf·U(f)) from the FFTs of the velocity V (its linear trend removed: an
offset accelerates the train) and the torque's AC part U (velocities do not drift like angles), averaged in log-spaced bins within [f0, f1]. The same chirp
drives the lumped plant (docs/method.md §1, identified on the twin, dead zone included) and the
same plant without backlash (α = 0; estimated alike, so the single-record estimate's ripple below
~10 Hz, a start-up transient of the open-loop chirp, shows in all three and cancels in their
comparison), and the lumped model's exact *linear* response with the meshes always in contact
is drawn as a line:
with J = 4·J_i, K = 4·k, C = 4·c, B_i = 4·b_i (load-referred, the four pinions in parallel) and
u = 4·n·τ,

    Δ(s)   = (J s² + (B_i + C) s + K)(J_m s² + (b_m + C) s + K) − (C s + K)²
    θ_m/u  = (C s + K)/Δ(s),      θ_i/u = (J_m s² + (b_m + C) s + K)/Δ(s),   φ̄ = n·θ_i,

whose resonance √(K(1/J + 1/J_m)) is the mesh mode. Where the twin leaves that line, the
backlash shows: at zero offset the pinions cross the gap at every torque reversal; an offset
larger than the amplitude keeps one flank in contact.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from mms_twin.plant.geometry import GearTrainSpec

__all__ = ["FRFResult", "chirp", "frf_plot", "linear_response", "measure_frf"]

_Array = npt.NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
class FRFResult:
    """Frequency responses (complex, rad/(N·m)) on the bin centres ``frequency`` (Hz)."""

    frequency: _Array
    twin_load: _Array
    twin_motor: _Array
    lumped_load: _Array
    lumped_motor: _Array
    linear_frequency: _Array
    linear_load: _Array
    linear_motor: _Array
    mesh_mode_linear_hz: float
    settings: dict[str, Any]
    contact_load: _Array | None = None
    contact_motor: _Array | None = None

    def peak_hz(self, which: str = "twin_motor") -> float:
        """Frequency (Hz) of the largest |H|·f² (the acceleration response's resonance)."""
        h = getattr(self, which)
        f = self.frequency
        score = np.abs(h) * f**2
        return float(f[int(np.nanargmax(score))]) if np.any(np.isfinite(score)) else math.nan

    def departure_hz(self, which: str = "twin_load", *, tolerance_db: float = 3.0, run: int = 3) -> float | None:
        """Lowest bin centre (Hz) from which ``which`` leaves the lumped plant without backlash
        (α = 0, the same chirp and estimate, so the estimate's own ripple cancels) by more than
        ``tolerance_db`` for ``run`` consecutive bins; ``None`` if it never does."""
        ref = getattr(self, f"contact_{which.split('_')[1]}")
        if ref is None:
            ref = np.interp(np.log(self.frequency), np.log(self.linear_frequency),
                            np.abs(getattr(self, f"linear_{which.split('_')[1]}")))
        off = np.abs(20 * np.log10(np.abs(getattr(self, which)) / np.abs(ref))) > tolerance_db
        for k in range(len(off) - run + 1):
            if off[k:k + run].all():
                return float(self.frequency[k])
        return None

    def summary(self) -> str:
        s = self.settings

        def hz(v: float | None) -> str:
            return "nowhere" if v is None else f"{v:.0f} Hz"

        return (
            f"chirp {s['f_min']:g}–{s['f_max']:g} Hz over {s['seconds']:g} s, {s['amplitude']:g} N·m per motor "
            f"(offset {s['offset']:g} N·m), sampled every {s['sample_period'] * 1e3:g} ms\n"
            f"mesh mode of the lumped model in permanent contact: {self.mesh_mode_linear_hz:.0f} Hz\n"
            f"load response leaves the lumped plant without backlash by > 3 dB from: twin {hz(self.departure_hz('twin_load'))}, "
            f"lumped plant {hz(self.departure_hz('lumped_load'))} "
            + ("(the backlash: the pinions cross the gap at every torque reversal)"
               if abs(s["offset"]) < s["amplitude"] else
               "(one flank kept in contact: what differs is the tooth contact itself, which the "
               "lumped model does not have: mesh-frequency excitation, contact compliance)")
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: magnitude and phase (deg) of every response, the settings and the units."""

        def c(h: _Array) -> dict[str, list[float]]:
            return {"magnitude": np.abs(h).tolist(), "phase_deg": np.degrees(np.angle(h)).tolist()}

        return {
            "settings": self.settings, "frequency_hz": self.frequency.tolist(),
            "twin_load": c(self.twin_load), "twin_motor": c(self.twin_motor),
            "lumped_load": c(self.lumped_load), "lumped_motor": c(self.lumped_motor),
            "linear_frequency_hz": self.linear_frequency.tolist(),
            "linear_load": c(self.linear_load), "linear_motor": c(self.linear_motor),
            "mesh_mode_linear_hz": self.mesh_mode_linear_hz,
            **({"contact_load": c(self.contact_load), "contact_motor": c(self.contact_motor)}
               if self.contact_load is not None and self.contact_motor is not None else {}),
            "units": "rad/(N·m): load angle (load side) and mean motor angle (motor side) over mean motor torque (motor side)",
        }  # fmt: skip


def chirp(t: _Array, *, f_min: float, f_max: float, seconds: float) -> _Array:
    """sin φ(t) of the exponential chirp f0 → f1 over ``seconds`` (module docstring)."""
    rate = math.log(f_max / f_min) / seconds
    return np.sin(2 * math.pi * f_min / rate * np.expm1(rate * t))


def linear_response(params: Any, frequency: _Array) -> tuple[_Array, _Array, float]:
    """(θ_m/τ, φ̄/τ, mesh mode Hz) of the lumped model in permanent contact (module docstring)."""
    n = params.gear_ratio
    J, Jm = 4 * params.motor_inertia, params.load_inertia
    K, C = 4 * params.mesh_stiffness, 4 * params.mesh_damping
    Bi, bm = 4 * params.motor_damping, params.load_damping
    s = 2j * math.pi * frequency
    delta = (J * s**2 + (Bi + C) * s + K) * (Jm * s**2 + (bm + C) * s + K) - (C * s + K) ** 2
    load = (C * s + K) / delta * 4 * n
    motor = n * (Jm * s**2 + (bm + C) * s + K) / delta * 4 * n
    mode = math.sqrt(K * (1 / J + 1 / Jm)) / (2 * math.pi)
    return load, motor, mode


def _drive(plant: Any, torque: _Array, n: float) -> tuple[_Array, _Array]:
    """Step ``plant`` through ``torque`` (per period, all motors); (load velocity, mean motor velocity)."""
    plant.reset(np.random.default_rng(0))
    v_load = np.empty(torque.size)
    v_motor = np.empty(torque.size)
    u = np.zeros(4)
    for k, tau in enumerate(torque):
        u[:] = tau
        plant.step(u)
        st = plant.state()
        v_load[k] = st.load_velocity
        v_motor[k] = float(np.mean(st.motor_velocities))
    return v_load, v_motor


def _binned(freq: _Array, spectrum: _Array, edges: _Array) -> _Array:
    idx = np.digitize(freq, edges) - 1
    out = np.full(edges.size - 1, np.nan + 0j)
    for b in range(edges.size - 1):
        sel = idx == b
        if sel.any():
            out[b] = spectrum[sel].mean()
    return out


def measure_frf(
    geometry: GearTrainSpec,
    *,
    seconds: float = 4.0,
    f_min: float = 1.0,
    f_max: float = 900.0,
    amplitude: float = 0.5,
    offset: float = 0.0,
    bins: int = 60,
) -> FRFResult:
    """Chirp the twin and the lumped plant of ``geometry``; their responses and the linear one.

    Sampled at the physics timestep; ``f_max`` must stay below its Nyquist frequency.
    """
    from mms_twin.plant.disturbance import DisturbanceSpec
    from mms_twin.plant.friction import FrictionSpec
    from mms_twin.plant.lumped import LumpedPlant
    from mms_twin.plant.sensors import SensorSpec
    from mms_twin.plant.twin import TwinPlant
    from mms_twin.run.build import identified_params

    dt = geometry.physics_timestep
    if not f_max < 0.5 / dt:
        raise ValueError(f"frf.f_max must be below the Nyquist frequency {0.5 / dt:g} Hz, got {f_max}")
    t = np.arange(int(round(seconds / dt))) * dt
    wave = amplitude * chirp(t, f_min=f_min, f_max=f_max, seconds=seconds)
    torque = offset + wave
    limit = 2 * (abs(offset) + amplitude) + 1.0
    common = dict(control_period=dt, friction_motor=FrictionSpec(), friction_load=FrictionSpec(),
                  disturbance=DisturbanceSpec(), sensors=SensorSpec(), torque_limit=limit)  # fmt: skip
    params = identified_params(geometry)
    n = params.gear_ratio
    twin = TwinPlant(geometry, **common)
    lumped = LumpedPlant(params, physics_timestep=dt, **common)

    freq = np.fft.rfftfreq(t.size, dt)
    U = np.fft.rfft(wave)
    edges = np.geomspace(f_min, f_max, bins + 1)
    centres = np.sqrt(edges[:-1] * edges[1:])
    ok = (freq > 0) & (np.abs(U) > 1e-3 * np.abs(U).max())
    jw = 2j * math.pi * freq[ok]
    ramp = np.vstack([np.ones_like(t), t]).T  # a torque offset accelerates the train: detrend

    def response(v: _Array) -> _Array:
        coeff, *_ = np.linalg.lstsq(ramp, v, rcond=None)
        V = np.fft.rfft(v - ramp @ coeff)
        return _binned(freq[ok], V[ok] / (jw * U[ok]), edges)

    twin_load, twin_motor = (response(v) for v in _drive(twin, torque, n))
    lumped_load, lumped_motor = (response(v) for v in _drive(lumped, torque, n))
    contact = LumpedPlant(dataclasses.replace(params, backlash_half_width=0.0), physics_timestep=dt, **common)
    contact_load, contact_motor = (response(v) for v in _drive(contact, torque, n))
    lin_f = np.geomspace(f_min, f_max, 400)
    lin_load, lin_motor, mode = linear_response(params, lin_f)
    return FRFResult(
        frequency=centres, twin_load=twin_load, twin_motor=twin_motor,
        lumped_load=lumped_load, lumped_motor=lumped_motor,
        linear_frequency=lin_f, linear_load=lin_load, linear_motor=lin_motor,
        mesh_mode_linear_hz=mode, contact_load=contact_load, contact_motor=contact_motor,
        settings={"seconds": seconds, "f_min": f_min, "f_max": f_max, "amplitude": amplitude,
                  "offset": offset, "sample_period": dt, "backlash_half_width": params.backlash_half_width},
    )  # fmt: skip


def frf_plot(result: FRFResult, path: str | Path) -> Path:
    """Bode plot (magnitude in dB re 1 rad/(N·m), phase in degrees) to ``path``; the data to
    ``path`` with suffix ``.json``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from mms_twin.io.results import atomic_path, write_json

    fig = Figure(figsize=(11.0, 6.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True)
    s = result.settings
    fig.suptitle(
        f"plant frequency response, chirp {s['f_min']:g}–{s['f_max']:g} Hz, {s['amplitude']:g} N·m per motor, "
        f"offset {s['offset']:g} N·m (free play 2α = {2 * s['backlash_half_width'] * 1e3:.3g} mrad)", fontsize=10
    )
    for col, (what, title) in enumerate((("load", "load angle / mean motor torque"),
                                         ("motor", "mean motor angle / mean motor torque (motor side)"))):
        ax_m, ax_p = axes[0, col], axes[1, col]
        for label, f, h, style in (
            ("twin (MuJoCo, tooth contact)", result.frequency, getattr(result, f"twin_{what}"), dict(color="#1f77b4", marker=".", lw=1.4)),
            ("lumped plant (dead zone)", result.frequency, getattr(result, f"lumped_{what}"), dict(color="#ff7f0e", marker="x", ms=4, lw=1.0, ls="--")),
            ("lumped plant without backlash (α = 0)", result.frequency, getattr(result, f"contact_{what}"), dict(color="#2ca02c", lw=0.9)),
            ("lumped model, meshes in contact (linear, exact)", result.linear_frequency, getattr(result, f"linear_{what}"), dict(color="k", lw=0.9, ls=":")),
        ):  # fmt: skip
            if h is None:
                continue
            ax_m.semilogx(f, 20 * np.log10(np.abs(h)), label=label, **style)
            phase = np.degrees(np.angle(h))
            ax_p.semilogx(f, np.where(phase > 0, phase - 360, phase), **style)  # in (-360, 0]
        for ax in (ax_m, ax_p):
            ax.axvline(result.mesh_mode_linear_hz, color="0.5", lw=0.8, ls="-.")
            ax.grid(True, which="both", alpha=0.3)
        ax_m.set_title(title, fontsize=9)
        ax_m.set_ylabel("magnitude (dB re 1 rad/(N·m))")
        ax_p.set_ylabel("phase (deg)")
        ax_p.set_xlabel("frequency (Hz)")
    axes[0, 0].legend(fontsize=8, loc="lower left")
    axes[0, 1].text(result.mesh_mode_linear_hz, axes[0, 1].get_ylim()[1], " mesh mode (linear model)",
                    fontsize=7, va="top", color="0.4")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png")
    write_json(target.with_suffix(".json"), result.to_dict())
    return target
