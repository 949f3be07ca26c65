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

from mms_twin.io.metrics import reversal_indices
from mms_twin.io.results import atomic_path, write_json
from mms_twin.io.trace import motor_columns

__all__ = ["TABLE_COLUMNS", "markdown_table", "write_comparison"]

_Trace = Mapping[str, npt.NDArray[np.float64]]

# (metric key, header with units, scale from SI to the shown unit, format)
TABLE_COLUMNS: tuple[tuple[str, str, float, str], ...] = (
    ("rms_error", "RMS e (mrad)", 1e3, "{:.4g}"),
    ("max_abs_error", "max abs e (mrad)", 1e3, "{:.4g}"),
    ("iae", "IAE (mrad·s)", 1e3, "{:.4g}"),
    ("steady_rms_error", "steady RMS e (mrad)", 1e3, "{:.4g}"),
    ("steady_max_abs_error", "steady max abs e (mrad)", 1e3, "{:.4g}"),
    ("envelope_violation_fraction", "envelope violated (% of ticks)", 100.0, "{:.2f}"),
    ("reversal_peak_error", "reversal peak abs e (mrad)", 1e3, "{:.4g}"),
    ("bias_impulse", "bias impulse ∫Σ|ω|dt (N·m·s)", 1.0, "{:.4g}"),
    ("control_energy", "control energy ∫Σu²dt (N²·m²·s)", 1.0, "{:.4g}"),
    ("mesh_open_fraction", "a mesh open (% of time)", 100.0, "{:.1f}"),
    ("flank_changes", "flank changes per motor", 1.0, "{:.0f}"),
)
"""Columns of ``comparison.md``; torques and energies are motor side."""

_BAR_METRICS = ("rms_error", "max_abs_error", "reversal_peak_error",
                "envelope_violation_fraction", "bias_impulse", "control_energy")  # fmt: skip
_MOTOR_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")
_CONTROLLER_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f")


def markdown_table(
    metrics_by_controller: Mapping[str, Mapping[str, float]],
    status: Mapping[str, str] | None = None,
) -> str:
    """A Markdown table, one row per controller, columns :data:`TABLE_COLUMNS`.

    ``status`` maps a controller to how its run ended (``completed``, ``diverged``,
    ``interrupted``, ``errored``, possibly with where); anything but ``completed`` is written in
    bold capitals next to the controller's name, so a diverged run's numbers are never read as a
    result. A metric a controller did not report, or computed over no data (``None``/NaN),
    shows as ``–``.
    """
    status = status or {}
    # A literal '|' would end a cell: escape it (GitHub-flavoured Markdown).
    header = "| controller | " + " | ".join(h.replace("|", r"\|") for _, h, _, _ in TABLE_COLUMNS) + " |"
    rule = "|---|" + "---:|" * len(TABLE_COLUMNS)
    lines = [header, rule]
    for name, metrics in metrics_by_controller.items():
        cells = []
        for key, _, scale, fmt in TABLE_COLUMNS:
            value = metrics.get(key)
            cells.append("–" if value is None or not np.isfinite(value) else fmt.format(value * scale))
        state = status.get(name, "completed")
        if state != "completed":
            kind, _, detail = state.partition(":")
            detail = " ".join(detail.split()).replace("|", r"\|")
            label = f"`{name}` **{kind.upper()}**" + (f" ({detail})" if detail else "")
        else:
            label = f"`{name}`"
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_comparison(
    out_dir: str | os.PathLike[str],
    results: Mapping[str, tuple[Mapping[str, float], _Trace]],
    *,
    scenario_name: str,
    backlash_half_width: float,
    command: str,
    note: str = "",
    status: Mapping[str, str] | None = None,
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
    status : mapping controller name -> str, optional
        How each controller's run ended (see :func:`markdown_table`); default all completed.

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
        + f"Regenerate with:\n\n```sh\n{command}\n```\n"
    )
    with atomic_path(out / "comparison.md") as tmp:
        tmp.write_text(md, encoding="utf-8")
    paths["markdown"] = out / "comparison.md"
    paths["error_plot"] = _save(_error_figure(traces, scenario_name), out / "error.png")
    paths["reversal_plot"] = _save(_reversal_figure(traces, scenario_name, backlash_half_width), out / "reversal.png")
    paths["metrics_plot"] = _save(_metrics_figure(metrics, scenario_name), out / "metrics.png")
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
    per = max(1, t.size // bins)
    m = (t.size // per) * per
    if m == 0:
        return t, x
    peak = np.fmax.reduce(np.abs(x[:m]).reshape(-1, per), axis=1)  # ignores NaN, no warning
    return t[:m].reshape(-1, per)[:, 0], peak


def _error_figure(traces: Mapping[str, _Trace], scenario_name: str) -> Any:
    """Top: |e| of every controller on a log axis against the envelope. Below: signed e each."""
    n = len(traces)
    fig = _figure(10.0, 2.6 + 1.7 * n)
    axes = fig.subplots(n + 1, 1, sharex=True, gridspec_kw={"height_ratios": [1.6] + [1.0] * n})
    top = axes[0]
    first = next(iter(traces.values()))
    top.plot(first["time"], first["envelope"] * 1e3, color="k", ls="--", lw=1.2, label="envelope ρ")
    for k, (name, tr) in enumerate(traces.items()):
        t_bin, peak = _binned_peak(tr["time"], np.abs(tr["error"]) * 1e3)
        top.plot(t_bin, np.where(peak > 0, peak, np.nan), color=_color(k), lw=1.2, label=name)
    top.set_yscale("log")
    top.set_ylabel("peak |e| per bin (mrad)")
    top.set_title(f"{scenario_name}: tracking error", loc="left")
    # Above the axes, so it never hides the curves.
    top.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=min(n + 1, 6), fontsize=8, frameon=False)
    top.grid(True, which="both", alpha=0.3)
    for k, (ax, (name, tr)) in enumerate(zip(axes[1:], traces.items())):
        t, env = tr["time"], tr["envelope"] * 1e3
        ax.fill_between(t, -env, env, color="0.9", lw=0)
        ax.plot(t, env, color="0.5", ls="--", lw=0.8)
        ax.plot(t, -env, color="0.5", ls="--", lw=0.8)
        ax.plot(t, tr["error"] * 1e3, color=_color(k), lw=0.9)
        e = tr["error"][np.isfinite(tr["error"])] * 1e3
        span = max(float(np.max(np.abs(e))) if e.size else 0.0, float(np.nanmin(env)) if env.size else 0.0)
        ax.set_ylim(-1.15 * span or -1, 1.15 * span or 1)  # fit the error, not the envelope's start
        ax.set_ylabel(f"{name}\ne (mrad)")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    return fig


def _first_reversal_window(trace: _Trace, before: float = 0.1, after: float = 0.3) -> tuple[float, float, float | None]:
    t = trace["time"]
    rev = reversal_indices(trace["reference_velocity"])
    if rev.size == 0 or t.size == 0:
        start = float(t[0]) if t.size else 0.0
        return start, start + before + after, None
    tr = float(t[rev[0]])
    return tr - before, tr + after, tr


def _reversal_figure(traces: Mapping[str, _Trace], scenario_name: str, alpha: float) -> Any:
    """Per controller: four torques with dashed bias parts, and z_i with ±alpha, near a reversal."""
    n = len(traces)
    first = next(iter(traces.values()))
    lo, hi, t_rev = _first_reversal_window(first)
    fig = _figure(11.0, 1.2 + 2.1 * n)
    axes = np.atleast_2d(fig.subplots(n, 2, sharex=True, squeeze=False))
    where = f"first reversal of dy_d/dt at t = {t_rev:.3f} s" if t_rev is not None else "no reversal: run start"
    fig.suptitle(f"{scenario_name}: around the {where}")
    torque_cols, bias_cols, z_cols = (motor_columns(p) for p in ("motor{i}_torque", "motor{i}_bias", "z{i}"))
    for row, (name, tr) in enumerate(traces.items()):
        t = tr["time"]
        sel = (t >= lo) & (t <= hi)
        ax_u, ax_z = axes[row]
        for i in range(4):
            c = _MOTOR_COLORS[i]
            ax_u.plot(t[sel], tr[torque_cols[i]][sel], color=c, lw=1.1, label=f"motor{i + 1}")
            ax_u.plot(t[sel], tr[bias_cols[i]][sel], color=c, lw=0.9, ls="--")
            ax_z.plot(t[sel], tr[z_cols[i]][sel] * 1e3, color=c, lw=1.1)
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
            ax_u.set_title("motor torque (solid) and its bias part (dashed), motor side", fontsize=9)
            ax_z.set_title(f"backlash z_i, load side; band ±α = ±{alpha * 1e3:.3g} mrad shaded", fontsize=9)
            ax_u.legend(loc="upper right", ncols=4, fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    return fig


def _metrics_figure(metrics: Mapping[str, Mapping[str, float]], scenario_name: str) -> Any:
    info = {key: (header, scale) for key, header, scale, _ in TABLE_COLUMNS}
    names = list(metrics)
    fig = _figure(11.0, 6.2)
    axes = fig.subplots(2, 3).ravel()
    fig.suptitle(f"{scenario_name}: metrics per controller")
    x = np.arange(len(names))
    for ax, key in zip(axes, _BAR_METRICS):
        header, scale = info[key]
        raw = [metrics[c].get(key) for c in names]
        values = np.array([np.nan if v is None else v * scale for v in raw], dtype=float)
        bars = ax.bar(x, np.nan_to_num(values), color=[_color(k) for k in range(len(names))])
        ax.bar_label(bars, labels=[f"{v:.3g}" if np.isfinite(v) else "–" for v in values], fontsize=7)
        ax.set_title(header, fontsize=9)
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.margins(y=0.15)
        ax.grid(True, axis="y", alpha=0.3)
    return fig

