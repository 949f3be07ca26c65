"""``quicklook.png``: one picture of a run for a user on SSH or in CI, written by ``mms-twin run``.

Three panels on a shared time axis: the load error e = θ_m − y_d in mrad with the ±ρ envelope,
scaled to the steady part and ρ∞ (the start-up transient is clipped, its peak noted); z_i/α for the four
pinions (±1 is a flank, inside is the gap); the four motor torques with their bias parts dashed
(motor side). Kept cheap: every column is decimated to at most :data:`MAX_POINTS` samples by
min/max pairs (peaks survive), and matplotlib is imported here only, on its Agg canvas.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from mms_twin.io.results import atomic_path
from mms_twin.io.trace import motor_columns

__all__ = ["MAX_POINTS", "decimate", "write_quicklook"]

MAX_POINTS = 5000
"""Most samples drawn per line."""

_MOTOR_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")
_MOTOR_STYLES = ("-", "--", "-.", ":")

_Array = npt.NDArray[np.float64]


def decimate(t: _Array, x: _Array, max_points: int = MAX_POINTS) -> tuple[_Array, _Array]:
    """``(t, x)`` reduced to at most ``max_points`` samples, keeping each bin's min and max.

    Bins of ``per`` consecutive samples each give two points (their min and max, at the bin's
    first and middle time), so a spike of one tick still shows.
    """
    n = t.size
    if n <= max_points:
        return t, x
    per = int(np.ceil(2 * n / max_points))
    m = (n // per) * per
    xb = x[:m].reshape(-1, per)
    tb = t[:m].reshape(-1, per)
    lo, hi = np.nanmin(xb, axis=1), np.nanmax(xb, axis=1)
    tt = np.column_stack([tb[:, 0], tb[:, per // 2]]).ravel()
    xx = np.column_stack([lo, hi]).ravel()
    return tt, xx


def write_quicklook(
    path: str | os.PathLike[str],
    trace: Mapping[str, npt.ArrayLike],
    *,
    backlash_half_width: float,
    steady_start: float,
    title: str,
) -> Path:
    """Draw the quick-look figure of one run's trace to ``path`` (PNG, atomically).

    Parameters
    ----------
    trace : mapping str -> array_like
        The run's columns (standard schema, docs/contracts.md).
    backlash_half_width : float
        α, rad, load side: z_i is drawn as z_i/α.
    steady_start : float
        s; the error axis is scaled to the envelope and error after this time.
    title : str
        Figure title (scenario, controller, seed).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.asarray(trace["time"], dtype=float)
    e = np.asarray(trace["error"], dtype=float) * 1e3
    env = np.asarray(trace["envelope"], dtype=float) * 1e3
    fig = Figure(figsize=(10.0, 7.0), dpi=100)  # fixed margins: constrained layout costs ~0.3 s
    FigureCanvasAgg(fig)
    ax_e, ax_z, ax_u = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [1.2, 1.0, 1.0]})
    fig.subplots_adjust(left=0.1, right=0.99, top=0.95, bottom=0.07, hspace=0.08)
    fig.suptitle(title, fontsize=10)

    te, ee = decimate(t, e)
    tv, ev = decimate(t, env)
    ax_e.fill_between(tv, -ev, ev, color="0.92", lw=0, label="±ρ envelope")
    ax_e.plot(te, ee, color="k", lw=0.8, label="e = θ_m − y_d")
    steady = t >= steady_start
    if not steady.any():
        steady = np.ones_like(t, dtype=bool)
    e_s = e[steady & np.isfinite(e)]
    # the steady error or the envelope's final width rho_inf, whichever is larger
    span = max(float(np.max(np.abs(e_s))) if e_s.size else 0.0, float(np.nanmin(env)) if env.size else 0.0)
    span = 1.15 * (span or 1.0)
    ax_e.set_ylim(-span, span)
    if t.size and np.nanmax(np.abs(e)) > span:
        ax_e.text(0.005, 0.97, f"start-up clipped: peak |e| {np.nanmax(np.abs(e)):.3g} mrad",
                  transform=ax_e.transAxes, va="top", fontsize=8, color="0.3")
    ax_e.set_ylabel("load error (mrad)")
    ax_e.legend(loc="upper right", fontsize=8, ncols=2)

    alpha = float(backlash_half_width) or 1.0
    for i, (zc, c, ls) in enumerate(zip(motor_columns("z{i}"), _MOTOR_COLORS, _MOTOR_STYLES), start=1):
        tz, zz = decimate(t, np.asarray(trace[zc], dtype=float) / alpha)
        ax_z.plot(tz, zz, color=c, ls=ls, lw=0.8, label=f"z{i}/α")
    ax_z.axhspan(-1, 1, color="0.93", lw=0)
    for sign in (1, -1):
        ax_z.axhline(sign, color="k", ls=":", lw=0.8)
    ax_z.set_ylabel(f"z_i / α (α = {backlash_half_width * 1e3:.3g} mrad)")
    ax_z.legend(loc="upper right", fontsize=8, ncols=4)

    for i, (uc, bc, c, ls) in enumerate(
        zip(motor_columns("motor{i}_torque"), motor_columns("motor{i}_bias"), _MOTOR_COLORS, _MOTOR_STYLES), start=1
    ):
        tu, uu = decimate(t, np.asarray(trace[uc], dtype=float))
        ax_u.plot(tu, uu, color=c, ls=ls, lw=0.8, label=f"motor{i}")
        bias = np.asarray(trace[bc], dtype=float)
        if np.any(bias != 0):
            tb, bb = decimate(t, bias)
            ax_u.plot(tb, bb, color=c, ls=ls, lw=1.6, alpha=0.45)
    torques = np.stack([np.asarray(trace[c], dtype=float) for c in motor_columns("motor{i}_torque")])
    steady_u = torques[:, steady][np.isfinite(torques[:, steady])]
    if steady_u.size and np.nanmax(np.abs(torques)) > 1.5 * np.max(np.abs(steady_u)) > 0:
        u_span = 1.3 * float(np.max(np.abs(steady_u)))
        ax_u.set_ylim(-u_span, u_span)
        ax_u.text(0.005, 0.97, f"start-up clipped: peak {np.nanmax(np.abs(torques)):.3g} N·m",
                  transform=ax_u.transAxes, va="top", fontsize=8, color="0.3")
    ax_u.set_ylabel("motor torque (N·m, motor side)\nthick pale: bias part")
    ax_u.set_xlabel("time (s)")
    ax_u.legend(loc="upper right", fontsize=8, ncols=4)
    for ax in (ax_e, ax_z, ax_u):
        ax.grid(True, alpha=0.3)
        if steady_start > 0 and t.size and t[-1] > steady_start:
            ax.axvline(steady_start, color="0.5", lw=0.7, ls="-.")
    target = Path(path)
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png")
    return target
