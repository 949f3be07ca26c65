"""The comparison report of ``mms-twin compare``: one scenario, several controllers.

Writes into one directory::

    comparison.json   controller -> metrics (docs/contracts.md; SI units)
    comparison.md     a Markdown table, one row per controller, units in the headers, and the
                      command that regenerates it
    error.png         tracking error over time per controller, with the ±envelope
    reversal.png      motor torques (with their bias parts) and z_i around the first reversal
    metrics.png       bars of the main metrics

Plots use matplotlib's object API on an Agg canvas, so no global backend is touched and no
display is needed.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from mms_twin.interface import N_MOTORS
from mms_twin.io.forked import run_split
from mms_twin.io.metrics import reversal_indices
from mms_twin.io.results import atomic_path, write_json
from mms_twin.io.trace import motor_columns

__all__ = ["HEADLINE_COLUMNS", "TABLE_COLUMNS", "format_value", "headline_items", "markdown_table", "write_comparison"]

_Trace = Mapping[str, npt.NDArray[np.float64]]

# (metric key, header with units, scale from SI to the shown unit, format)
HEADLINE_COLUMNS: tuple[tuple[str, str, float, str], ...] = (
    ("steady_rms_error", "steady RMS e (mrad)", 1e3, "{:.4g}"),
    ("steady_max_abs_error", "steady max abs e (mrad)", 1e3, "{:.4g}"),
    ("reversal_peak_error", "reversal peak abs e (mrad)", 1e3, "{:.4g}"),
    ("flank_changes", "flank changes per motor", 1.0, "{:.4g}"),
    ("bias_impulse", "bias impulse ∫Σ|ω|dt (N·m·s)", 1.0, "{:.4g}"),
)
"""The figures that matter first (console, ``comparison.md``, ``metrics.png``): the steady-window
error in mrad, the peak error after reversals, how often the pinions cross the gap, the bias cost."""

TABLE_COLUMNS: tuple[tuple[str, str, float, str], ...] = HEADLINE_COLUMNS + (
    ("control_energy", "control energy ∫Σu²dt (N²·m²·s)", 1.0, "{:.4g}"),
    ("rms_error", "RMS e, whole run (mrad)", 1e3, "{:.4g}"),
    ("max_abs_error", "max abs e, whole run (mrad)", 1e3, "{:.4g}"),
    ("iae", "IAE (mrad·s)", 1e3, "{:.4g}"),
    ("envelope_violation_fraction", "envelope violated (% of ticks)", 100.0, "{:.2f}"),
    ("mesh_open_fraction", "a mesh open (% of time)", 100.0, "{:.1f}"),
    ("step_overshoot", "step overshoot (%)", 100.0, "{:.3g}"),
    ("step_settling_time", "step settling time (s)", 1.0, "{:.3g}"),
    ("step_steady_error", "step steady abs e (mrad)", 1e3, "{:.3g}"),
)
"""Columns of ``comparison.md``, headline first; torques and energies are motor side. A column no
controller has a value for (the step metrics of a sine) is left out."""

_HEADLINE_UNITS = {"steady_rms_error": " mrad", "steady_max_abs_error": " mrad",
                   "reversal_peak_error": " mrad", "flank_changes": " per motor",
                   "bias_impulse": " N·m·s"}  # fmt: skip
_HEADLINE_LABELS = {"steady_rms_error": "RMS e", "steady_max_abs_error": "max |e|",
                    "reversal_peak_error": "reversal peak |e|", "flank_changes": "flank changes",
                    "bias_impulse": "bias impulse ∫Σ|ω|dt"}  # fmt: skip


def format_value(value: float | None, scale: float = 1.0, digits: int = 3) -> str:
    """``value·scale`` in ``digits`` significant digits, without hiding what counts carry.

    ``None`` and non-finite values are ``–``. A value that is exact in two decimals (flank
    changes averaged over four motors: 8.5, 24.25) is printed exactly rather than rounded to
    ``digits``; large numbers are never put in exponent form.

    >>> format_value(8.5), format_value(24.25), format_value(8.5e-5, 1e3), format_value(None)
    ('8.5', '24.25', '0.085', '–')
    """
    if value is None or not np.isfinite(value):
        return "–"
    v = float(value) * scale
    if v == 0:
        return "0"
    exact = f"{v:.2f}".rstrip("0").rstrip(".")
    if abs(v) >= 1 and float(exact) == v:
        return exact
    if abs(v) >= 10**digits:
        return f"{v:.0f}"
    return f"{v:.{digits}g}"


def headline_items(metrics: Mapping[str, float | None]) -> list[tuple[str, str, str]]:
    """(label, value, unit) of each :data:`HEADLINE_COLUMNS` metric, for the console."""
    return [
        (_HEADLINE_LABELS[key], format_value(metrics.get(key), scale), _HEADLINE_UNITS[key])
        for key, _, scale, _ in HEADLINE_COLUMNS
    ]


_BAR_METRICS = tuple(key for key, *_ in HEADLINE_COLUMNS) + ("control_energy", "envelope_violation_fraction")
_MOTOR_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")
_CONTROLLER_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f")


def _present(metrics_by_controller: Mapping[str, Mapping[str, float | None]], key: str) -> bool:
    """Some controller reports ``key`` (a NaN counts: it shows as ``–``; ``None`` = not applicable)."""
    return any(m.get(key) is not None for m in metrics_by_controller.values())


def _label(name: str, status: Mapping[str, str]) -> str:
    """``name`` in backticks, with how its run ended in bold capitals unless it completed."""
    state = status.get(name, "completed")
    if state == "completed":
        return f"`{name}`"
    kind, _, detail = state.partition(":")
    detail = " ".join(detail.split()).replace("|", r"\|")
    return f"`{name}` **{kind.upper()}**" + (f" ({detail})" if detail else "")


def markdown_table(
    metrics_by_controller: Mapping[str, Mapping[str, float | None]],
    status: Mapping[str, str] | None = None,
) -> str:
    """A Markdown table, one row per controller, columns :data:`TABLE_COLUMNS` (headline first).

    A metric a controller did not report (or NaN: computed over no data) shows as ``–``; a column
    no controller reports (``None`` everywhere, e.g. step metrics of a sine) is left out. Values
    go through :func:`format_value` (no count is rounded away). ``status`` maps a controller to
    how its run ended (``completed``, ``diverged``, ``interrupted``, ``errored``, possibly with
    where); anything but ``completed`` is written in bold capitals next to the controller's name,
    so a diverged run's numbers are never read as a result.
    """
    status = status or {}
    columns = [c for c in TABLE_COLUMNS if _present(metrics_by_controller, c[0])]
    # A literal '|' would end a cell: escape it (GitHub-flavoured Markdown).
    header = "| controller | " + " | ".join(h.replace("|", r"\|") for _, h, _, _ in columns) + " |"
    rule = "|---|" + "---:|" * len(columns)
    lines = [header, rule]
    for name, metrics in metrics_by_controller.items():
        cells = [format_value(metrics.get(key), scale, 4) for key, _, scale, _ in columns]
        lines.append(f"| {_label(name, status)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def spread_table(spread_by_controller: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """Markdown: the :data:`HEADLINE_COLUMNS` over seeds as ``mean ± std (min–max)``.

    ``spread_by_controller[name][metric]`` holds ``mean``, ``std`` (population), ``min``, ``max``.
    """
    columns = [c for c in HEADLINE_COLUMNS if any(key_spread.get(c[0]) for key_spread in spread_by_controller.values())]
    header = "| controller | " + " | ".join(h.replace("|", r"\|") for _, h, _, _ in columns) + " |"
    lines = [header, "|---|" + "---:|" * len(columns)]
    for name, spread in spread_by_controller.items():
        cells = []
        for key, _, scale, _ in columns:
            s = spread.get(key)
            cells.append("–" if not s else
                         f"{format_value(s['mean'], scale)} ± {format_value(s['std'], scale)} "
                         f"({format_value(s['min'], scale)}–{format_value(s['max'], scale)})")
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_comparison(
    out_dir: str | os.PathLike[str],
    results: Mapping[str, tuple[Mapping[str, float], _Trace]],
    *,
    scenario_name: str,
    backlash_half_width: float,
    command: str,
    note: str = "",
    spread: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
    steady_start: float = 0.0,
    status: Mapping[str, str] | None = None,
    processes: int = 1,
) -> dict[str, Path]:
    """Write the comparison files for one scenario run with several controllers.

    Parameters
    ----------
    out_dir : path-like
        Created if missing; files are replaced atomically.
    results : mapping controller name -> (metrics, trace)
        ``metrics`` from :func:`mms_twin.io.metrics.compute_metrics`; ``trace`` the run's columns
        (standard schema). Table and plots keep this order.
    scenario_name : str
        Shown in titles and in ``comparison.md``.
    backlash_half_width : float
        alpha, rad, load side, for the ±alpha lines.
    command : str
        The shell command that regenerates this report (quoted in ``comparison.md``).
    note : str, optional
        A sentence placed under the table (e.g. how many seeds the metrics average).
    spread : mapping controller -> metric -> {mean, std, min, max}, optional
        With several seeds: a second table of the headline metrics' spread (:func:`spread_table`),
        and error bars (min–max) on ``metrics.png``.
    steady_start : float, optional
        s; the signed error panels of ``error.png`` share y-limits fitted to the error after
        this time (and ρ∞), the start-up transient clipped and its peak noted.
    status : mapping controller name -> str, optional
        How each controller's run ended (see :func:`markdown_table`); default all completed.
    processes : int, optional
        Draw the three plots in up to this many processes at once (forked copies of this one
        where that is safe, :func:`mms_twin.io.forked.run_split`); the files are the same.

    Returns
    -------
    dict
        ``json``, ``markdown``, ``error_plot``, ``reversal_plot``, ``metrics_plot`` -> path.
    """
    if not results:
        raise ValueError("compare.controllers must name at least one controller, got none")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = {name: dict(m) for name, (m, _) in results.items()}
    traces = {name: t for name, (_, t) in results.items()}

    paths = {"json": write_json(out / "comparison.json", metrics)}
    md = (
        f"# Controller comparison: `{scenario_name}`\n\n"
        + markdown_table(metrics, status)
        + "\nErrors are load side (e = θ_m − y_d); torques and energies are motor side. "
        "Plots: `error.png`, `reversal.png`, `metrics.png`.\n\n"
        + (f"{note}\n\n" if note else "")
        + (f"Spread over seeds, mean ± std (min–max):\n\n{spread_table(spread)}\n" if spread else "")
        + f"Regenerate with:\n\n```sh\n{command}\n```\n"
    )
    with atomic_path(out / "comparison.md") as tmp:
        tmp.write_text(md, encoding="utf-8")
    paths["markdown"] = out / "comparison.md"
    paths["error_plot"], paths["reversal_plot"], paths["metrics_plot"] = (
        out / "error.png", out / "reversal.png", out / "metrics.png")
    plots = [
        lambda: _save(_error_figure(traces, scenario_name, steady_start), paths["error_plot"]),
        lambda: _save(_reversal_figure(traces, scenario_name, backlash_half_width), paths["reversal_plot"]),
        lambda: _save(_metrics_figure(metrics, scenario_name, spread), paths["metrics_plot"]),
    ]
    run_split(plots, processes)
    return paths


# -- plots --------------------------------------------------------------------------------------


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _color(k: int) -> str:
    return _CONTROLLER_COLORS[k % len(_CONTROLLER_COLORS)]


def _binned_peak(
    t: npt.NDArray[np.float64], x: npt.NDArray[np.float64], bins: int = 600
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Max of ``x`` over ~``bins`` equal groups of samples (readable on a log axis; keeps peaks)."""
    per = _bin_size(t.size, bins)
    m = (t.size // per) * per
    if m == 0:
        return t, x
    peak = np.fmax.reduce(np.abs(x[:m]).reshape(-1, per), axis=1)  # ignores NaN, no warning
    return t[:m].reshape(-1, per)[:, 0], peak


def _bin_size(n: int, bins: int = 600) -> int:
    """Samples per bin of :func:`_binned_peak`."""
    return max(1, n // bins)


def _error_figure(traces: Mapping[str, _Trace], scenario_name: str, steady_start: float = 0.0) -> Any:
    """Top: peak |e| per bin of every controller on a log axis against the envelope (bin width
    in the label). Below: signed e each, on shared y-limits fitted to the steady window."""
    n = len(traces)
    fig = _figure(10.0, 2.6 + 1.7 * n)
    axes = fig.subplots(n + 1, 1, sharex=True, gridspec_kw={"height_ratios": [1.6] + [1.0] * n})
    top = axes[0]
    first = next(iter(traces.values()))
    t0 = first["time"]
    period = float(t0[1] - t0[0]) if t0.size > 1 else 0.0
    width = _bin_size(t0.size) * period
    top.plot(first["time"], first["envelope"] * 1e3, color="k", ls="--", lw=1.2, label="envelope ρ")
    for k, (name, tr) in enumerate(traces.items()):
        t_bin, peak = _binned_peak(tr["time"], np.abs(tr["error"]) * 1e3)
        top.plot(t_bin, np.where(peak > 0, peak, np.nan), color=_color(k), lw=1.2, label=name)
    top.set_yscale("log")
    top.set_ylabel(f"peak |e| per {width * 1e3:.3g} ms bin\n(mrad)")
    top.set_title(f"{scenario_name}: tracking error", loc="left")
    # Above the axes, so it never hides the curves.
    top.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=min(n + 1, 6), fontsize=8, frameon=False)
    top.grid(True, which="both", alpha=0.3)
    # one y-range for every controller: the steady error (t >= steady_start) or rho_inf
    span = 0.0
    for tr in traces.values():
        e = tr["error"] * 1e3
        sel = np.isfinite(e) & (tr["time"] >= steady_start)
        if sel.any():
            span = max(span, float(np.max(np.abs(e[sel]))))
        env = tr["envelope"][np.isfinite(tr["envelope"])] * 1e3
        if env.size:
            span = max(span, float(env.min()))
    span = 1.15 * (span or 1.0)
    for k, (ax, (name, tr)) in enumerate(zip(axes[1:], traces.items())):
        t, env = tr["time"], tr["envelope"] * 1e3
        ax.fill_between(t, -env, env, color="0.9", lw=0)
        ax.plot(t, env, color="0.5", ls="--", lw=0.8)
        ax.plot(t, -env, color="0.5", ls="--", lw=0.8)
        ax.plot(t, tr["error"] * 1e3, color=_color(k), lw=0.9)
        ax.set_ylim(-span, span)
        e = np.abs(tr["error"][np.isfinite(tr["error"])]) * 1e3
        if e.size and e.max() > span:
            ax.text(0.005, 0.95, f"clipped: start-up peak |e| {e.max():.3g} mrad", transform=ax.transAxes,
                    va="top", fontsize=7, color="0.3")
        if steady_start > 0:
            ax.axvline(steady_start, color="0.5", lw=0.7, ls="-.")
        ax.set_ylabel(f"{name}\ne (mrad)")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)" + (f"; same e-scale in every panel, fitted to t ≥ {steady_start:g} s"
                                      if steady_start > 0 else ""))
    return fig


def _first_reversal_window(trace: _Trace, before: float = 0.1, after: float = 0.3) -> tuple[float, float, float | None]:
    t = trace["time"]
    rev = reversal_indices(trace["reference_velocity"])
    if rev.size == 0 or t.size == 0:
        start = float(t[0]) if t.size else 0.0
        return start, start + before + after, None
    tr = float(t[rev[0]])
    return tr - before, tr + after, tr


_MOTOR_STYLES = ("-", "--", "-.", ":")
_MOTOR_WIDTHS = (2.6, 2.0, 1.5, 1.1)  # widest first, drawn under the others: all four show


def _reversal_figure(traces: Mapping[str, _Trace], scenario_name: str, alpha: float) -> Any:
    """Per controller: four torques with pale bias parts, and z_i with ±alpha, near a reversal.

    Motors differ by colour, line style and width (identical pinions overlap otherwise); every
    row shares the y-scales of the rows above; the legend sits above the axes."""
    n = len(traces)
    first = next(iter(traces.values()))
    lo, hi, t_rev = _first_reversal_window(first)
    fig = _figure(11.0, 1.6 + 2.1 * n)
    axes = np.atleast_2d(fig.subplots(n, 2, sharex=True, sharey="col", squeeze=False))
    where = f"first reversal of dy_d/dt at t = {t_rev:.3f} s" if t_rev is not None else "no reversal: run start"
    fig.suptitle(f"{scenario_name}: around the {where}")
    torque_cols, bias_cols, z_cols = (motor_columns(p) for p in ("motor{i}_torque", "motor{i}_bias", "z{i}"))
    for row, (name, tr) in enumerate(traces.items()):
        t = tr["time"]
        sel = (t >= lo) & (t <= hi)
        ax_u, ax_z = axes[row]
        for i in range(N_MOTORS):
            c, ls, lw = _MOTOR_COLORS[i], _MOTOR_STYLES[i], _MOTOR_WIDTHS[i]
            ax_u.plot(t[sel], tr[torque_cols[i]][sel], color=c, lw=lw, ls=ls, label=f"motor{i + 1}")
            bias = tr[bias_cols[i]][sel]
            if np.any(bias != 0):
                ax_u.plot(t[sel], bias, color=c, lw=lw + 1.5, ls=ls, alpha=0.3)
            ax_z.plot(t[sel], tr[z_cols[i]][sel] * 1e3, color=c, lw=lw, ls=ls)
        for sign in (1, -1):
            ax_z.axhline(sign * alpha * 1e3, color="k", ls=":", lw=1.0)
        ax_z.axhspan(-alpha * 1e3, alpha * 1e3, color="0.92", lw=0)
        for ax in (ax_u, ax_z):
            if t_rev is not None:
                ax.axvline(t_rev, color="0.4", lw=0.8, ls="-.")
            ax.grid(True, alpha=0.3)
        ax_u.set_ylabel(f"{name}\ntorque (N·m)")
        ax_z.set_ylabel("z_i (mrad)")
        if row == 0:
            ax_u.set_title("motor torque; its bias part wide and pale (motor side)", fontsize=9)
            ax_z.set_title(f"backlash z_i, load side; band ±α = ±{alpha * 1e3:.3g} mrad shaded", fontsize=9)
            fig.legend(*ax_u.get_legend_handles_labels(), loc="outside lower center", ncols=4, fontsize=8, frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    return fig


def _metrics_figure(
    metrics: Mapping[str, Mapping[str, float]],
    scenario_name: str,
    spread: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None,
) -> Any:
    """Bars of :data:`_BAR_METRICS` (headline first); a panel whose values are all zero or
    missing (no envelope violation, no bias) is left out. With ``spread``: min–max error bars."""
    info = {key: (header, scale) for key, header, scale, _ in TABLE_COLUMNS}
    names = list(metrics)

    def values_of(key: str) -> npt.NDArray[np.float64]:
        raw = [metrics[c].get(key) for c in names]
        return np.array([np.nan if v is None else v * info[key][1] for v in raw], dtype=float)

    keys = [k for k in _BAR_METRICS if np.any(np.nan_to_num(values_of(k)) != 0)]
    cols = 3 if len(keys) > 4 else max(1, min(len(keys), 2))
    rows = max(1, -(-len(keys) // cols))
    fig = _figure(11.0, 0.4 + 2.9 * rows)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    fig.suptitle(f"{scenario_name}: metrics per controller"
                 + (" (bars: mean over seeds, whiskers: min–max)" if spread else ""))
    x = np.arange(len(names))
    for ax, key in zip(axes, keys):
        header, scale = info[key]
        values = values_of(key)
        bars = ax.bar(x, np.nan_to_num(values), color=[_color(k) for k in range(len(names))])
        if spread:
            lo = [spread.get(c, {}).get(key, {}).get("min", np.nan) * scale for c in names]
            hi = [spread.get(c, {}).get(key, {}).get("max", np.nan) * scale for c in names]
            err = np.array([np.nan_to_num(values - lo), np.nan_to_num(np.array(hi) - values)])
            ax.errorbar(x, np.nan_to_num(values), yerr=np.clip(err, 0, None), fmt="none", ecolor="k", capsize=3, lw=0.9)
        ax.bar_label(bars, labels=[format_value(v) for v in values], fontsize=7)
        ax.set_title(header, fontsize=9)
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.margins(y=0.15)
        ax.grid(True, axis="y", alpha=0.3)
    for ax in axes[len(keys):]:
        ax.set_visible(False)
    return fig
