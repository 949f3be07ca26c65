"""Run metrics of docs/method.md §7, computed from the trace columns alone.

Because they read only ``trace.parquet``'s columns (names from :mod:`mms_twin.io.trace`), anyone
can recompute ``summary.json``'s metrics from the trace.

Integrals over time use the control period T as the weight of each tick (rectangle rule). For
torques that is exact: the drive holds each commanded torque for one period (zero-order hold), so
∫u²dt = Σ_k u_k²·T. For the error it is the usual discretisation at the control rate.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from mms_twin.interface import N_MOTORS
from mms_twin.io.trace import motor_columns

__all__ = ["MIN_HOLD", "NO_DATA", "REVERSAL_WINDOW", "SETTLE_BAND_FRACTION", "compute_metrics", "reversal_indices",
           "step_responses"]

REVERSAL_WINDOW = 0.2
"""s, how long after a reversal of dy_d/dt its peak error is looked for (issue 4)."""

_Array = npt.NDArray[np.float64]

MIN_HOLD = 0.1
"""s: a stretch of zero reference velocity at least this long is a hold; a move into a hold is a step."""

SETTLE_BAND_FRACTION = 0.1
"""Settling band of the step metrics as a fraction of the backlash half-width α (0.1 mrad by default)."""


def step_responses(
    trace: Mapping[str, npt.ArrayLike], *, settle_band: float, min_hold: float = MIN_HOLD
) -> list[dict[str, float | None]]:
    """Step metrics of every move into a hold (positioning references: ``scurve``, ``ramp_hold``).

    A *move* is a maximal run of ticks with nonzero reference velocity followed by a *hold* of
    at least ``min_hold`` s of exactly zero velocity (the hold ends at the next move or the end
    of the trace). With Δ = y_d(hold) − y_d(before the move) and e = θ_m − y_d, per move:

    - ``overshoot``: max over the move and its hold of sign(Δ)·(θ_m − y_d(hold)) / |Δ|, at least 0
      (a fraction of the step);
    - ``settling_time``: s from the move's start (the step command) until the load stays within
      ``settle_band`` of y_d(hold) to the end of the hold (at least the reference's own move
      time); ``None`` if it is outside the band at the hold's last tick (not settled);
    - ``steady_error``: |mean e| over the last quarter of the hold, rad.

    Also ``start`` and ``arrival`` (s) and ``size`` Δ (rad).
    """
    time = np.asarray(trace["time"], dtype=np.float64)
    ref = np.asarray(trace["reference"], dtype=np.float64)
    ref_v = np.asarray(trace["reference_velocity"], dtype=np.float64)
    load = np.asarray(trace["load_angle"], dtype=np.float64)
    error = np.asarray(trace["error"], dtype=np.float64)
    n = time.size
    if n < 2:
        return []
    moving = ref_v != 0
    # boundaries of runs of equal `moving`
    change = np.flatnonzero(moving[1:] != moving[:-1]) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [n]])
    out: list[dict[str, float | None]] = []
    for k, (a, b) in enumerate(zip(starts, stops)):
        if not moving[a] or k + 1 >= len(starts):
            continue
        h0, h1 = starts[k + 1], stops[k + 1]  # the hold after this move
        if time[h1 - 1] - time[h0] + (time[1] - time[0]) < min_hold - 1e-12:
            continue
        before = ref[a - 1] if a > 0 else ref[a]
        target = ref[h0]
        size = float(target - before)
        if abs(size) <= 1e-12:
            continue
        window = slice(a, h1)
        over = np.sign(size) * (load[window] - target) / abs(size)
        over = over[np.isfinite(over)]
        e_hold = error[h0:h1]
        off_target = np.abs(load[a:h1] - target)
        outside = np.flatnonzero(~(off_target < settle_band))
        if outside.size == 0:
            settling: float | None = 0.0
        elif outside[-1] == off_target.size - 1:
            settling = None
        else:
            settling = float(time[a + outside[-1] + 1] - time[a])
        tail = e_hold[-max(1, e_hold.size // 4):]
        tail = tail[np.isfinite(tail)]
        out.append({
            "start": float(time[a]), "arrival": float(time[h0]), "size": size,
            "overshoot": float(max(0.0, over.max())) if over.size else None,
            "settling_time": settling,
            "steady_error": float(abs(tail.mean())) if tail.size else None,
        })  # fmt: skip
    return out


def _worst(steps: list[dict[str, float | None]], key: str) -> float | None:
    """Largest value of ``key`` over moves; ``None`` without moves, or if any move has ``None``
    (for the settling time: a move that did not settle)."""
    if not steps:
        return None
    values = [s[key] for s in steps]
    return None if any(v is None for v in values) else float(max(values))  # type: ignore[type-var]


def reversal_indices(reference_velocity: npt.ArrayLike) -> npt.NDArray[np.intp]:
    """Ticks at which the reference velocity reverses direction.

    A reversal is a sample whose velocity has the opposite sign of the last *nonzero* velocity
    before it; exact zeros (a hold between a ramp up and a ramp down) are skipped, so
    ``+, 0, 0, -`` is one reversal, at the first ``-``, and a start from rest is none.

    Parameters
    ----------
    reference_velocity : array_like, shape (n,)
        dy_d/dt per tick, rad/s.

    Returns
    -------
    ndarray of intp
        Indices of the first sample after each reversal, increasing.
    """
    sign = np.sign(np.asarray(reference_velocity, dtype=np.float64))
    nonzero = np.flatnonzero(sign != 0)
    if nonzero.size < 2:
        return np.zeros(0, dtype=np.intp)
    flips = sign[nonzero[1:]] != sign[nonzero[:-1]]
    return nonzero[1:][flips]


NO_DATA = float("nan")
"""The value of a metric computed over no data (``null`` in summary.json, NaN in memory and in
Parquet): never 0, which would read as a perfect result."""


def _rms(x: _Array) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else NO_DATA


def _max_abs(x: _Array) -> float:
    return float(np.max(np.abs(x))) if x.size else NO_DATA


def _sum_abs(x: _Array, dt: float) -> float:
    return float(np.sum(np.abs(x)) * dt) if x.size else NO_DATA


def _motor_stack(trace: Mapping[str, _Array], pattern: str) -> _Array:
    """The four per-motor columns of ``pattern`` as one array, shape (4, n)."""
    return np.stack([np.asarray(trace[name], dtype=np.float64) for name in motor_columns(pattern)])


MESH_OPEN_TORQUE = 1.0e-6
"""N·m, load side: a mesh transmitting less than this is open (no tooth in contact)."""


def _mesh_contact(trace: Mapping[str, npt.ArrayLike], n: int) -> tuple[float, float]:
    """(share of ticks with any mesh open, mean sign changes of the mesh torque per motor)."""
    names = [f"mesh{i}_torque" for i in range(1, N_MOTORS + 1)]
    if n == 0 or not all(name in trace for name in names):
        return NO_DATA, NO_DATA
    mesh = np.stack([np.asarray(trace[name], dtype=np.float64) for name in names])
    mesh = np.where(np.isfinite(mesh), mesh, 0.0)
    open_ = np.abs(mesh) <= MESH_OPEN_TORQUE
    changes = []
    for torque, is_open in zip(mesh, open_):
        flank = np.sign(torque[~is_open])
        changes.append(np.count_nonzero(flank[1:] != flank[:-1]))
    return float(np.count_nonzero(open_.any(axis=0)) / n), float(np.mean(changes))


def compute_metrics(
    trace: Mapping[str, npt.ArrayLike],
    *,
    backlash_half_width: float,
    steady_start: float,
    control_period: float,
    reversal_window: float = REVERSAL_WINDOW,
    settle_band: float | None = None,
) -> dict[str, float | None]:
    """Metrics of one run (docs/method.md §7), as plain finite floats in SI units.

    Parameters
    ----------
    trace : mapping str -> array_like, each shape (n,)
        Trace columns (:func:`mms_twin.io.trace.standard_columns` names). Needs ``time``,
        ``error``, ``envelope``, ``reference_velocity``, ``motor{i}_torque``, ``motor{i}_bias``
        and ``z{i}``; ``penetration`` is used if present.
    backlash_half_width : float
        alpha, rad, load side (docs/method.md §1): motor i is in the backlash band while |z_i| < alpha.
    steady_start : float
        s; the steady window is ``time >= steady_start``.
    control_period : float
        T, s, weight of each tick in the time integrals.
    reversal_window : float, optional
        s, window after each reversal of dy_d/dt searched for the peak error (default 0.2 s).
    settle_band : float, optional
        rad, settling band of the step metrics (default :data:`SETTLE_BAND_FRACTION` · alpha).

    Returns
    -------
    dict of str -> float
        ``rms_error``, ``max_abs_error`` (rad), ``iae`` = ∫|e|dt (rad·s);
        ``steady_rms_error``, ``steady_max_abs_error``, ``steady_iae`` over the steady window;
        ``envelope_violation_fraction``: share of ticks with |e| >= rho_env (in [0, 1]);
        ``reversal_peak_error``: largest |e| within ``reversal_window`` after any reversal (rad),
        ``reversal_count``;
        ``bias_impulse`` = ∫Σ_i|ω_i|dt (N·m·s) and ``bias_copper_integral`` = ∫Σ_i ω_i²dt (N²·m²·s, proportional to the copper loss
        the bias costs: R·∫Σi²dt = (R/k_t²)·∫Σω²dt),
        both from the bias torque ω_i **motor side**;
        ``control_energy`` = ∫Σ_i u_i²dt (N²·m²·s) from the applied torque **motor side**
        (multiply by n² for the load-referred u_i of docs/method.md §1);
        ``band_time_fraction``: share of ticks with any |z_i| < alpha (in [0, 1]); sensitive to
        alpha itself (a loaded mesh sits at |z| = alpha + T/k, a hair outside), so also:
        ``mesh_open_fraction``: share of ticks with any mesh transmitting no torque
        (|mesh_i_torque| <= ``MESH_OPEN_TORQUE``), the ground truth of "inside the gap";
        ``flank_changes``: mean number of times per motor the transmitted torque changes sign,
        i.e. the pinion crosses the gap to the other flank (the paper's "vibration in the
        backlash band"; 2 per reversal of the drive is the least a train without bias needs);
        ``max_penetration`` (m, NaN without the column); ``duration`` (s, n·T);
        ``nonfinite_ticks``: ticks with a non-finite error (left out of every metric).
        A metric without data (no reversal, empty steady window, empty trace) is NaN
        (``NO_DATA``, written as ``null``), never 0; counts (``reversal_count``,
        ``nonfinite_ticks``) and ``duration`` are 0 then. The step metrics
        (:func:`step_responses`, the worst move) are ``None`` when the reference has no move
        into a hold: ``step_count``, ``step_overshoot`` (fraction of the step),
        ``step_settling_time`` (s after the move starts, band ``settle_band``; ``None`` also
        when a move did not settle), ``step_steady_error`` (rad).

    Raises
    ------
    ValueError
        If ``control_period`` is not > 0 or ``backlash_half_width`` is negative.
    KeyError
        If a needed column is missing.

    Notes
    -----
    docs/method.md §7: e(t) = theta_m - y_d; the envelope rho_env(t) = (rho0 - rho_inf)·e^(-l·t) +
    rho_inf is the scenario's, already evaluated per tick in the ``envelope`` column.
    """
    if not control_period > 0:
        raise ValueError(f"metrics.control_period must be > 0, got {control_period}")
    if not backlash_half_width >= 0:
        raise ValueError(f"metrics.backlash_half_width must be >= 0, got {backlash_half_width}")
    dt = float(control_period)

    time = np.asarray(trace["time"], dtype=np.float64)
    error = np.asarray(trace["error"], dtype=np.float64)
    envelope = np.asarray(trace["envelope"], dtype=np.float64)
    ref_velocity = np.asarray(trace["reference_velocity"], dtype=np.float64)
    torque = _motor_stack(trace, "motor{i}_torque")
    bias = _motor_stack(trace, "motor{i}_bias")
    backlash = _motor_stack(trace, "z{i}")

    # A diverged last tick may hold NaN; keep it out rather than poison every number.
    finite = np.isfinite(error)
    abs_e = np.abs(error)
    e_ok = error[finite]
    steady = finite & (time >= steady_start)
    e_steady = error[steady]

    n_ok = int(finite.sum())
    violation = float(np.count_nonzero(abs_e[finite] >= envelope[finite]) / n_ok) if n_ok else NO_DATA

    reversals = reversal_indices(ref_velocity)
    peak = NO_DATA
    # time increases by one period per tick, so each window is a slice found by bisection.
    stops = np.searchsorted(time, time[reversals] + reversal_window, side="right")
    for start, stop in zip(reversals, stops):
        window = abs_e[start:stop][finite[start:stop]]
        if window.size:
            peak = float(window.max()) if np.isnan(peak) else max(peak, float(window.max()))

    def integral(x: _Array) -> float:
        return float(np.sum(x[np.isfinite(x)]) * dt) if x.size else NO_DATA

    in_band = np.any(np.abs(backlash) < backlash_half_width, axis=0)
    open_fraction, flank_changes = _mesh_contact(trace, time.size)
    n = time.size
    penetration = np.asarray(trace["penetration"], dtype=np.float64) if "penetration" in trace else np.zeros(0)
    penetration = penetration[np.isfinite(penetration)]

    needs = ("reference", "load_angle")
    steps = (
        step_responses(trace, settle_band=SETTLE_BAND_FRACTION * backlash_half_width if settle_band is None else settle_band)
        if all(k in trace for k in needs) else []
    )
    step = {
        "step_count": float(len(steps)) if steps else None,
        "step_overshoot": _worst(steps, "overshoot"),
        "step_settling_time": _worst(steps, "settling_time"),
        "step_steady_error": _worst(steps, "steady_error"),
    }
    return {
        "rms_error": _rms(e_ok),
        "max_abs_error": _max_abs(e_ok),
        "iae": _sum_abs(e_ok, dt),
        "steady_rms_error": _rms(e_steady),
        "steady_max_abs_error": _max_abs(e_steady),
        "steady_iae": _sum_abs(e_steady, dt),
        "envelope_violation_fraction": violation,
        "reversal_peak_error": peak,
        "reversal_count": float(reversals.size),
        "bias_impulse": integral(np.abs(bias).sum(axis=0)),
        "bias_copper_integral": integral((bias * bias).sum(axis=0)),
        "control_energy": integral((torque * torque).sum(axis=0)),
        "band_time_fraction": float(np.count_nonzero(in_band) / n) if n else NO_DATA,
        "mesh_open_fraction": open_fraction,
        "flank_changes": flank_changes,
        "max_penetration": float(penetration.max()) if penetration.size else NO_DATA,
        "duration": n * dt,
        "nonfinite_ticks": float(n - n_ok),
        **step,
    }
