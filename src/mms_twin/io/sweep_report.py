"""The result files of a sweep: ``results.parquet``, ``comparison.md`` and the plots.

``results.parquet`` has one row per run (columns: docs/contracts.md and
:mod:`mms_twin.run.sweep`). The report averages each metric over the seeds of a point and
controller, over the runs that completed (status ``ok``); a diverged or failed run is counted,
not averaged:

- ``comparison.md``: one table per chosen metric, one row per point, one column per controller.
- one swept axis: ``<metric>.png``, the metric against the axis, one line per controller (the
  mean), the band spanning the seeds' minimum to maximum; a log axis when the values span a
  decade or more.
- two swept axes: ``<metric>_heatmap.png``, one panel per controller on a shared colour scale.
- more axes: no plots (the table and the Parquet file hold everything).

Plots use matplotlib's object API on an Agg canvas (no global backend, no display).
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mms_twin.io.forked import run_split
from mms_twin.io.report import TABLE_COLUMNS
from mms_twin.io.results import atomic_path

__all__ = ["metric_column", "point_stats", "read_results_table", "write_results_table", "write_sweep_report"]

_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f")
_UNITS = {key: (header, scale, fmt) for key, header, scale, fmt in TABLE_COLUMNS}
METRIC_PREFIX = "metric:"  # marks metric entries in the rows handed to this module


def metric_column(metric: str, axes: Sequence[str]) -> str:
    """Column of ``metric`` in results.parquet: its name, or ``metrics.<name>`` if an axis has it."""
    return f"metrics.{metric}" if metric in axes else metric


def write_results_table(path: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]], *,
                        axes: Sequence[str]) -> Path:
    """Write the rows (metrics under ``metric:<name>`` keys) as one Parquet table, atomically.

    Metric columns are float64 (null where a run has none); the others keep their Python types.
    """
    names: list[str] = []
    for row in rows:
        for key in row:
            if key not in names:
                names.append(key)
    columns: dict[str, pa.Array] = {}
    for key in names:
        values = [row.get(key) for row in rows]
        if key.startswith(METRIC_PREFIX):
            arr = pa.array([None if v is None else float(v) for v in values], type=pa.float64())
            columns[metric_column(key[len(METRIC_PREFIX):], axes)] = arr
        elif key in ("sim_time_s", "wall_time_s", "task_time_s", "task_cpu_s", "worker_rss_mb"):
            columns[key] = pa.array(values, type=pa.float64())
        elif key in ("message", "worker", "run_id", "controller", "status"):
            columns[key] = pa.array(values, type=pa.string())
        else:
            columns[key] = pa.array(values)
    if not columns:
        columns = {"run_id": pa.array([], type=pa.string()), "status": pa.array([], type=pa.string())}
    table = pa.table(columns)
    target = Path(path)
    with atomic_path(target) as tmp:
        pq.write_table(table, tmp)
    return target


def read_results_table(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """results.parquet as a list of rows (dicts)."""
    return pq.read_table(path).to_pylist()


def _value_key(value: Any) -> Any:
    return (0, value) if isinstance(value, (int, float)) and not isinstance(value, bool) else (1, str(value))


def point_stats(rows: Sequence[Mapping[str, Any]], *, axes: Sequence[str], metric: str
                ) -> dict[tuple[tuple[Any, ...], str], dict[str, Any]]:
    """(axis values, controller) -> ``mean``, ``min``, ``max`` of ``metric`` over the ``ok`` runs
    (None without one), ``n_ok``, ``n`` and ``statuses`` (the other statuses seen).

    ``rows`` are results.parquet rows (metric under its column name) or this module's input
    rows (``metric:<name>``).
    """
    column = metric_column(metric, axes)
    groups: dict[tuple[tuple[Any, ...], str], list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((tuple(row.get(a) for a in axes), row["controller"]), []).append(row)
    out = {}
    for key, group in groups.items():
        values = []
        for row in group:
            v = row.get(column, row.get(METRIC_PREFIX + metric))
            if row["status"] == "ok" and v is not None and math.isfinite(v):
                values.append(float(v))
        out[key] = {
            "mean": float(np.mean(values)) if values else None,
            "min": float(np.min(values)) if values else None,
            "max": float(np.max(values)) if values else None,
            "n_ok": len(values),
            "n": len(group),
            "statuses": sorted({r["status"] for r in group if r["status"] != "ok"}),
        }
    return out


def _fmt(metric: str, value: float | None) -> str:
    if value is None:
        return "–"
    _, scale, fmt = _UNITS.get(metric, (metric, 1.0, "{:.4g}"))
    return fmt.format(value * scale)


def _header(metric: str) -> str:
    return _UNITS.get(metric, (metric, 1.0, ""))[0].replace("|", r"\|")


def _axis_text(axes: Sequence[str], values: Sequence[Any]) -> str:
    return ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


def comparison_markdown(rows: Sequence[Mapping[str, Any]], *, axes: Sequence[str], controllers: Sequence[str],
                        metrics: Sequence[str], title: str, n_seeds: int, command: str) -> str:
    """The text of ``comparison.md``: per metric, points down, controllers across, means."""
    points = sorted({tuple(r.get(a) for a in axes) for r in rows}, key=lambda p: [_value_key(v) for v in p])
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "diverged", "error")}
    lines = [f"# Sweep `{title}`", "",
             f"{len(rows)} runs: {counts['ok']} ok, {counts['diverged']} diverged, {counts['error']} "
             f"failed. Each cell is the mean over the completed runs of {n_seeds} seed(s); "
             "`(k/n)` marks a cell where only k of n runs completed, `div`/`err` one where none did. "
             "Errors load side, torques and energies motor side.", ""]
    for metric in metrics:
        stats = point_stats(rows, axes=axes, metric=metric)
        lines += [f"## {_header(metric)}", "",
                  "| " + " | ".join([*(f"`{a}`" for a in axes), *(f"`{c}`" for c in controllers)]) + " |",
                  "|" + "---:|" * (len(axes) + len(controllers))]
        for point in points:
            cells = []
            for c in controllers:
                st = stats.get((point, c))
                if st is None:
                    cells.append("")
                elif st["n_ok"] == 0:
                    cells.append("div" if "diverged" in st["statuses"] else "err")
                else:
                    part = f" ({st['n_ok']}/{st['n']})" if st["n_ok"] < st["n"] else ""
                    cells.append(_fmt(metric, st["mean"]) + part)
            lines.append("| " + " | ".join([*(_axis_text(axes, [v]) for v in point), *cells]) + " |")
        lines.append("")
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += ["## Runs that did not complete", "", "| run | point | controller | seed | status | message |",
                  "|---|---|---|---:|---|---|"]
        for r in failed:
            msg = (r.get("message") or "").replace("|", r"\|")
            lines.append(f"| `{r['run_id']}` | {_axis_text(axes, [r.get(a) for a in axes])} | "
                         f"`{r['controller']}` | {r['seed']} | {r['status']} | {msg} |")
        lines.append("")
    lines += ["Regenerate (only missing runs are done):", "", f"```sh\n{command}\n```", ""]
    return "\n".join(lines)


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def wants_log_axis(values: Sequence[Any]) -> bool:
    """True for positive numbers spanning a factor of 10 or more."""
    nums = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return len(nums) == len(values) and len(nums) > 1 and min(nums) > 0 and max(nums) / min(nums) >= 10


def line_plot(ax: Any, rows: Sequence[Mapping[str, Any]], *, axis: str, controllers: Sequence[str],
              metric: str) -> None:
    """Draw ``metric`` against ``axis`` on ``ax``: mean line and min–max band per controller."""
    stats = point_stats(rows, axes=[axis], metric=metric)
    xs = sorted({p[0] for p, _ in stats}, key=_value_key)
    numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs)
    _, scale, _ = _UNITS.get(metric, (metric, 1.0, ""))
    for k, c in enumerate(controllers):
        pts = [(x, stats.get(((x,), c))) for x in xs]
        pts = [(x if numeric else i, s) for i, (x, s) in enumerate(pts) if s and s["mean"] is not None]
        if not pts:
            continue
        x = np.array([p[0] for p in pts], dtype=float)
        color = _COLORS[k % len(_COLORS)]
        ax.plot(x, [p[1]["mean"] * scale for p in pts], "o-", color=color, label=c, lw=1.5, ms=4)
        ax.fill_between(x, [p[1]["min"] * scale for p in pts], [p[1]["max"] * scale for p in pts],
                        color=color, alpha=0.15, lw=0)
        bad = [(xv, s) for xv, s in pts if s["n_ok"] < s["n"]]
        if bad:
            ax.plot([b[0] for b in bad], [b[1]["mean"] * scale for b in bad], "x", color=color, ms=8)
    if numeric and wants_log_axis(xs):
        ax.set_xscale("log")
    if not numeric:
        ax.set_xticks(range(len(xs)), [str(x) for x in xs])
    ax.set_xlabel(axis)
    ax.set_ylabel(_UNITS.get(metric, (metric,))[0])
    ax.grid(True, alpha=0.3)


def write_sweep_report(out_dir: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]], *,
                       axes: Sequence[str], controllers: Sequence[str], metrics: Sequence[str],
                       title: str, n_seeds: int, command: str, processes: int = 1) -> dict[str, Path]:
    """Write ``comparison.md`` and the plots of a sweep into ``out_dir``; returns name -> path.

    With ``processes`` above 1 the plots are split into that many groups drawn at once, in
    forked copies of this process where that is safe (:func:`mms_twin.io.forked.run_split`);
    the files are the same either way.
    """
    out = Path(out_dir)
    paths: dict[str, Path] = {}
    text = comparison_markdown(rows, axes=axes, controllers=controllers, metrics=metrics,
                               title=title, n_seeds=n_seeds, command=command)
    with atomic_path(out / "comparison.md") as tmp:
        tmp.write_text(text, encoding="utf-8")
    paths["markdown"] = out / "comparison.md"
    plots: list[Callable[[], Path]] = []
    if len(axes) == 1:
        for metric in metrics:
            paths[metric] = out / f"{metric}.png"
            plots.append(functools.partial(_line_figure, paths[metric], rows, axis=axes[0],
                                           controllers=controllers, metric=metric, title=title))
    elif len(axes) == 2:
        for metric in metrics:
            paths[f"{metric}_heatmap"] = out / f"{metric}_heatmap.png"
            plots.append(functools.partial(_heatmap_figure, paths[f"{metric}_heatmap"], rows, axes=axes,
                                           controllers=controllers, metric=metric, title=title))
    run_split(plots, processes)
    return paths


def _line_figure(path: Path, rows: Sequence[Mapping[str, Any]], *, axis: str, controllers: Sequence[str],
                 metric: str, title: str) -> Path:
    fig = _figure(6.4, 4.0)
    ax = fig.add_subplot()
    line_plot(ax, rows, axis=axis, controllers=controllers, metric=metric)
    ax.set_title(f"{title}: mean over seeds, band min–max (x: a run did not complete)", fontsize=9)
    if ax.get_legend_handles_labels()[0]:  # no line where no run has the metric (a short run)
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def _heatmap_figure(path: Path, rows: Sequence[Mapping[str, Any]], *, axes: Sequence[str],
                    controllers: Sequence[str], metric: str, title: str) -> Path:
    return save_figure(_heatmaps(rows, axes=axes, controllers=controllers, metric=metric, title=title), path)


def _heatmaps(rows: Sequence[Mapping[str, Any]], *, axes: Sequence[str], controllers: Sequence[str],
              metric: str, title: str) -> Any:
    stats = point_stats(rows, axes=axes, metric=metric)
    xs = sorted({p[0] for p, _ in stats}, key=_value_key)
    ys = sorted({p[1] for p, _ in stats}, key=_value_key)
    _, scale, _ = _UNITS.get(metric, (metric, 1.0, ""))
    grids = {}
    for c in controllers:
        g = np.full((len(ys), len(xs)), np.nan)
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                s = stats.get(((x, y), c))
                if s and s["mean"] is not None:
                    g[i, j] = s["mean"] * scale
        grids[c] = g
    finite = np.concatenate([g[np.isfinite(g)] for g in grids.values()] or [np.array([])])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    fig = _figure(3.0 * len(controllers) + 1.0, 3.2)
    image = None
    for k, c in enumerate(controllers):
        ax = fig.add_subplot(1, len(controllers), k + 1)
        image = ax.imshow(grids[c], origin="lower", aspect="auto", vmin=vmin, vmax=vmax, cmap="viridis")
        ax.set_xticks(range(len(xs)), [f"{x:g}" if isinstance(x, float) else str(x) for x in xs], fontsize=7)
        ax.set_yticks(range(len(ys)), [f"{y:g}" if isinstance(y, float) else str(y) for y in ys], fontsize=7)
        ax.set_xlabel(axes[0], fontsize=8)
        if k == 0:
            ax.set_ylabel(axes[1], fontsize=8)
        ax.set_title(c, fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=fig.axes, label=_UNITS.get(metric, (metric,))[0])
    fig.suptitle(f"{title}: mean over seeds (blank: no completed run)", fontsize=9)
    return fig
