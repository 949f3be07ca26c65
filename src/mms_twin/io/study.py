"""The study: the paper's claims over five axes, ``docs/results.md`` from the sweeps' results.

``python -m mms_twin.io.study`` reads ``runs/sweeps/<name>/{sweep.json,results.parquet}`` for the
sweeps of ``scenarios/sweeps/`` (run with ``mms-twin sweep scenarios/sweeps/<name>.toml``) and
writes ``docs/results.md`` with its figures under ``docs/img/results/``. Every number in it comes
from those files; a sweep not yet run, or run in part, is reported with its coverage.

Each claim of Wang, Ren et al. (2016) becomes a ratio per point (means over the completed seeds;
the band in the figures spans the per-seed ratios) and a criterion:

==========================================  =====================================================
claim                                        criterion at a point
==========================================  =====================================================
CHD beats first-order filters                steady RMS e of ``dsc-chd`` / ``dsc-fof`` < 1
the bias torque removes the band vibration   flank changes of ``proposed`` / ``dsc-chd`` <= 0.5
switching bias spends far less than constant bias impulse of ``proposed`` / ``dsc-chd-cbias`` <= 0.5
the proposed controller is best              steady RMS e of ``proposed`` / best other < 1
==========================================  =====================================================
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mms_twin.io.results import atomic_path
from mms_twin.io.sweep_report import _figure, metric_column, read_results_table, save_figure

__all__ = ["AXES", "CLAIMS", "main", "write_study"]


@dataclasses.dataclass(frozen=True)
class StudyAxis:
    """How one study sweep's axis is shown: label, unit and the map from its values."""

    sweep: str
    label: str
    unit: str
    show: Callable[[float], float]
    log: bool = False


AXES: tuple[StudyAxis, ...] = (
    StudyAxis("backlash", "circular backlash", "mm", lambda v: v * 1e3, log=True),
    StudyAxis("inertia_mismatch", "design load inertia mismatch", "%", lambda v: (v - 1.0) * 100.0),
    StudyAxis("load_friction", "load friction", "× paper_sine", lambda v: v),
    StudyAxis("reference_frequency", "reference frequency", "Hz", lambda v: v, log=True),
    StudyAxis("encoder_resolution", "encoder resolution", "bits", lambda v: math.log2(v)),
)


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim: ``ratio(stats_by_controller)`` per point, and whether it holds there."""

    key: str
    title: str
    criterion: str
    metric: str
    numerator: str
    denominator: str | None  # None: the best of the other controllers
    threshold: float
    strict: bool  # holds if ratio < threshold (else <=)

    def holds(self, ratio: float) -> bool:
        return ratio < self.threshold if self.strict else ratio <= self.threshold


CLAIMS: tuple[Claim, ...] = (
    Claim("chd", "The CHD gives better precision than first-order filters",
          "steady RMS error of `dsc-chd` / `dsc-fof` < 1", "steady_rms_error", "dsc-chd", "dsc-fof", 1.0, True),
    Claim("vibration", "The bias torque removes the vibration in the backlash band",
          "flank changes per motor (pinions crossing the gap) of `proposed` / `dsc-chd` (no bias) <= 0.5",
          "flank_changes", "proposed", "dsc-chd", 0.5, False),
    Claim("energy", "The switching bias spends far less energy than a constant bias",
          "bias impulse ∫Σ|ω|dt of `proposed` / `dsc-chd-cbias` <= 0.5", "bias_impulse",
          "proposed", "dsc-chd-cbias", 0.5, False),
    Claim("best", "The proposed controller is the best",
          "steady RMS error of `proposed` / the best other controller < 1", "steady_rms_error",
          "proposed", None, 1.0, True),
)


def _load(runs_root: Path, name: str) -> tuple[dict[str, Any], list[dict[str, Any]]] | None:
    sweep_json, table = runs_root / name / "sweep.json", runs_root / name / "results.parquet"
    if not sweep_json.is_file():
        return None
    sweep = json.loads(sweep_json.read_text(encoding="utf-8"))
    rows = read_results_table(table) if table.is_file() else []
    # runs finished after results.parquet was last written (a sweep still running, or killed)
    have = {r["run_id"] for r in rows}
    axes = sweep["axes"]
    for run in sweep["runs"]:
        path = runs_root / name / "runs" / run["run_id"] / "row.json"
        if run["run_id"] in have or not path.is_file():
            continue
        try:
            result = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            continue
        row = {**run, **sweep["points"][run["point"]], "status": result["status"],
               "message": result.get("message")}
        row.update({metric_column(k, axes): v for k, v in result["metrics"].items()})
        rows.append(row)
    return sweep, rows


def _values(row: Mapping[str, Any], metric: str, axes: Sequence[str]) -> float | None:
    v = row.get(metric_column(metric, axes))
    return float(v) if row["status"] == "ok" and v is not None and math.isfinite(v) else None


def claim_ratios(claim: Claim, rows: Sequence[Mapping[str, Any]], axis: str
                 ) -> dict[Any, dict[str, Any]]:
    """Axis value -> the claim's ratio there.

    Both sides are averaged over the same seeds, those where both runs completed: ``ratio`` is
    mean(numerator) / mean(denominator) over them (None if there are none, or the denominator
    is 0; ``note`` says why), ``seed_ratios`` the per-seed ratios, ``paired``/``seeds`` how many
    seeds entered / exist, ``against`` the denominator's controller (for "best": the other
    controller with the lowest mean), and ``failed`` how many seeds the numerator did not
    complete although the denominator did (then the claim does not hold there).
    """
    by_point: dict[Any, dict[str, dict[int, float | None]]] = {}
    for row in rows:
        by_point.setdefault(row[axis], {}).setdefault(row["controller"], {})[row["seed_index"]] = (
            _values(row, claim.metric, [axis]))
    out = {}
    for x, per in sorted(by_point.items()):
        num_runs = per.get(claim.numerator, {})

        def paired(other: str) -> tuple[list[int], int]:
            den_runs = per.get(other, {})
            both = [k for k, v in num_runs.items() if v is not None and den_runs.get(k) is not None]
            failed = sum(1 for k, v in num_runs.items() if v is None and den_runs.get(k) is not None)
            return both, failed

        def mean(c: str, seeds: Sequence[int]) -> float:
            return float(np.mean([per[c][k] for k in seeds]))

        if claim.denominator is None:
            candidates = {c: paired(c) for c in per if c != claim.numerator}
            means = {c: mean(c, ks) for c, (ks, _) in candidates.items() if ks}
            den_name = min(means, key=means.get) if means else None
        else:
            den_name = claim.denominator
        seeds, failed = paired(den_name) if den_name is not None else ([], 0)
        num = mean(claim.numerator, seeds) if seeds else None
        den = mean(den_name, seeds) if seeds else None
        note = ""
        if not seeds:
            note = (f"`{claim.numerator}` did not complete" if not any(v is not None for v in num_runs.values())
                    else f"`{den_name or 'the others'}` did not complete")
        elif den == 0:
            note = f"`{den_name}` is 0"
        out[x] = {
            "ratio": num / den if not note else None,
            "seed_ratios": [per[claim.numerator][k] / per[den_name][k] for k in seeds if per[den_name][k]],
            "note": note, "against": den_name, "numerator": num, "denominator": den,
            "paired": len(seeds), "seeds": len(num_runs), "failed": failed,
        }
    return out


def claim_holds(claim: Claim, point: Mapping[str, Any]) -> bool | None:
    """True/False where the claim holds or not at a point of :func:`claim_ratios`; None without
    a ratio. A numerator that did not complete where its comparison did fails the claim."""
    if point["ratio"] is None:
        return False if point["failed"] else None
    return claim.holds(point["ratio"]) and not point["failed"]


def _fmt_ratio(claim: Claim, point: Mapping[str, Any]) -> str:
    r = point["ratio"]
    text = "–" if r is None else f"{r:.4g}" if abs(r - 1.0) >= 5e-4 else f"{r:.6g}"  # 0.99996 is not 1
    extra = []
    if claim.denominator is None and point["against"]:
        extra.append(f"vs `{point['against']}`")
    if point["paired"] < point["seeds"]:
        extra.append(f"{point['paired']} of {point['seeds']} seeds")
    if point["failed"]:
        extra.append(f"`{claim.numerator}` did not complete {point['failed']}×")
    return f"{text}{', ' + ', '.join(extra) if extra else ''}"


def _fmt_x(axis: StudyAxis, x: float) -> str:
    v = axis.show(x)
    return f"{v:+.0f} %" if axis.unit == "%" else f"{v:g} {axis.unit}"


def _ticks(ax: Any, axis: StudyAxis, shown: Sequence[float]) -> None:
    """Ticks at the swept values, labelled plainly (log scale where the axis asks for it)."""
    if axis.log:
        ax.set_xscale("log")
        ax.minorticks_off()
    if shown:
        ax.set_xticks(list(shown), [f"{v:g}" for v in shown])


def _log_y(ax: Any) -> None:
    """A log y axis with plain labels at 1, 2, 5 × 10^k."""
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _claim_figure(claim: Claim, data: Mapping[str, tuple[StudyAxis, dict[Any, dict[str, Any]]]]) -> Any:
    fig = _figure(3.0 * max(len(data), 1), 3.0)
    for k, (name, (axis, ratios)) in enumerate(data.items()):
        ax = fig.add_subplot(1, len(data), k + 1)
        xs = [x for x, r in ratios.items() if r["ratio"] is not None]
        shown = np.array([axis.show(x) for x in xs], dtype=float)
        if xs:
            ax.plot(shown, [ratios[x]["ratio"] for x in xs], "o-", color="#1f77b4", lw=1.5, ms=4)
            lo = [min(ratios[x]["seed_ratios"], default=ratios[x]["ratio"]) for x in xs]
            hi = [max(ratios[x]["seed_ratios"], default=ratios[x]["ratio"]) for x in xs]
            ax.fill_between(shown, lo, hi, color="#1f77b4", alpha=0.2, lw=0)
        missing = [axis.show(x) for x, r in ratios.items() if r["ratio"] is None]
        if missing:
            ax.plot(missing, [claim.threshold] * len(missing), "x", color="#d62728", ms=8)
        ax.axhline(claim.threshold, color="#444", ls="--", lw=1)
        positive = [r["ratio"] for r in ratios.values() if r["ratio"]]
        if positive and max(positive + [claim.threshold]) / min(positive + [claim.threshold]) >= 10:
            _log_y(ax)
        _ticks(ax, axis, [axis.show(x) for x in ratios])
        ax.set_xlabel(f"{axis.label} ({axis.unit})", fontsize=8)
        if k == 0:
            ax.set_ylabel("ratio (holds below the dashed line)", fontsize=8)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"{claim.title}  (band: per-seed ratios; x: no ratio, a run did not complete)", fontsize=9)
    return fig


def _overview_figure(metric: str, label: str, scale: float,
                     data: Mapping[str, tuple[StudyAxis, list[dict[str, Any]]]]) -> Any:
    colors = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e")
    fig = _figure(3.0 * max(len(data), 1), 3.2)
    for k, (name, (axis, rows)) in enumerate(data.items()):
        ax = fig.add_subplot(1, len(data), k + 1)
        column = rows[0]["_axis"] if rows else None
        controllers = list(dict.fromkeys(r["controller"] for r in rows))
        for j, c in enumerate(controllers):
            pts: dict[float, list[float]] = {}
            for r in rows:
                v = _values(r, metric, [column])
                if r["controller"] == c and v is not None:
                    pts.setdefault(axis.show(r[column]), []).append(v * scale)
            if not pts:
                continue
            xs = sorted(pts)
            ax.plot(xs, [np.mean(pts[x]) for x in xs], "o-", color=colors[j % len(colors)], lw=1.2, ms=3, label=c)
            ax.fill_between(xs, [min(pts[x]) for x in xs], [max(pts[x]) for x in xs],
                            color=colors[j % len(colors)], alpha=0.15, lw=0)
        _ticks(ax, axis, sorted({axis.show(r[column]) for r in rows}))
        _log_y(ax)
        ax.set_xlabel(f"{axis.label} ({axis.unit})", fontsize=8)
        if k == 0:
            ax.set_ylabel(label, fontsize=8)
            ax.legend(fontsize=6)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"{label}: mean over seeds, band min–max, completed runs only", fontsize=8)
    return fig


def write_study(runs_root: str | os.PathLike[str], out: str | os.PathLike[str],
                img_dir: str | os.PathLike[str], *, command: str) -> Path:
    """Write the study report ``out`` (Markdown) and its figures into ``img_dir``."""
    runs_root, out, img_dir = Path(runs_root), Path(out), Path(img_dir)
    img_dir.mkdir(parents=True, exist_ok=True)
    loaded = {a.sweep: (a, _load(runs_root, a.sweep)) for a in AXES}
    present = {n: (a, d) for n, (a, d) in loaded.items() if d is not None}
    rel_img = os.path.relpath(img_dir, out.parent)
    shortened = (" Some sweep files shorten the runs below paper_sine's own duration (column duration) "
                 "so that the study fits on a shared two-core machine; for the full study delete "
                 "`duration` from their `[set]` tables." if any(
                     "duration" in d[0]["set"] for _, d in present.values()) else "")

    lines = ["# Results: the paper's claims across the parameter space", "",
             "Generated by `python -m mms_twin.io.study` from the sweeps of `scenarios/sweeps/` "
             f"(their results in `{runs_root}/<name>/`); no number here is typed by hand. Each sweep "
             "varies one axis of `scenarios/paper_sine.toml` for all five controllers on the MuJoCo twin, "
             "with the gains of paper_sine; errors are load side over the steady window t ≥ 1 s, "
             "energies motor side." + shortened + " A ratio compares the two controllers over the seeds where both runs "
             "completed; a controller that did not complete where its comparison did fails the claim "
             "there.", "", "## Coverage", "",
             "| sweep | axis | points | runs done / planned | ok | diverged | failed | duration (s) | seeds |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    total_done = total_planned = 0
    for name, (axis, data) in loaded.items():
        if data is None:
            lines.append(f"| `{name}` | {axis.label} | – | not run | | | | | |")
            continue
        sweep, rows = data
        planned = len({r["run_id"] for r in sweep["runs"]})
        done = len({r["run_id"] for r in rows})
        total_done, total_planned = total_done + done, total_planned + planned
        count = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "diverged", "error")}
        duration = sweep["set"].get("duration", "as paper_sine")
        lines.append(f"| `{name}` | {axis.label} ({axis.unit}) | {len(sweep['points'])} | {done} / {planned} | "
                     f"{count['ok']} | {count['diverged']} | {count['error']} | {duration} | {len(sweep['seeds'])} |")
    lines += ["", f"{total_done} of {total_planned} planned runs are in this report"
              f"{'' if total_done == total_planned else ' (the rest had not run when it was generated)'}.",
              "Regenerate it, running only what is missing:", "", f"```sh\n{command}\n```", ""]

    ratios_by_claim = {}
    for claim in CLAIMS:
        data = {}
        for name, (axis, (sweep, rows)) in present.items():
            column = sweep["axes"][0]
            data[name] = (axis, claim_ratios(claim, rows, column))
        ratios_by_claim[claim.key] = data
        verdicts = [claim_holds(claim, r) for _, rs in data.values() for r in rs.values()]
        held = sum(1 for v in verdicts if v is True)
        defined = sum(1 for v in verdicts if v is not None)
        undefined = sum(1 for v in verdicts if v is None)
        fig_name = f"claim_{claim.key}.png"
        if data:
            save_figure(_claim_figure(claim, data), img_dir / fig_name)
        lines += [f"## {claim.title}", "", f"Criterion at a point: {claim.criterion}.", "",
                  f"Holds at {held} of {defined} points with data"
                  + (f" ({undefined} without a ratio, a run did not complete)" if undefined else "") + ".", "",
                  "| axis | holds at (ratio) | does not hold at (ratio) | no ratio |", "|---|---|---|---|"]
        for name, (axis, rs) in data.items():
            yes = [f"{_fmt_x(axis, x)} ({_fmt_ratio(claim, r)})" for x, r in rs.items() if claim_holds(claim, r) is True]
            no = [f"{_fmt_x(axis, x)} ({_fmt_ratio(claim, r)})" for x, r in rs.items() if claim_holds(claim, r) is False]
            none = [f"{_fmt_x(axis, x)}: {r['note']}" for x, r in rs.items() if claim_holds(claim, r) is None]
            lines.append(f"| {axis.label} | {', '.join(yes) or '–'} | {', '.join(no) or '–'} | {'; '.join(none) or '–'} |")
        if data:
            lines += ["", f"![{claim.title}]({rel_img}/{fig_name})"]
        lines.append("")

    overview = [("steady_rms_error", "steady RMS e (mrad)", 1e3), ("flank_changes", "flank changes per motor", 1.0),
                ("bias_impulse", "bias impulse ∫Σ|ω|dt (N·m·s)", 1.0)]
    lines += ["## Every controller on every axis", ""]
    for metric, label, scale in overview:
        data = {n: (a, [{**r, "_axis": s["axes"][0]} for r in rows]) for n, (a, (s, rows)) in present.items()}
        if data:
            save_figure(_overview_figure(metric, label, scale, data), img_dir / f"overview_{metric}.png")
            lines += [f"![{label}]({rel_img}/overview_{metric}.png)", ""]
    lines += [f"Per-sweep tables of every chosen metric: `{runs_root}/<name>/comparison.md`; every run: "
              f"`{runs_root}/<name>/results.parquet` (docs/contracts.md).", ""]
    with atomic_path(out) as tmp:
        tmp.write_text("\n".join(lines), encoding="utf-8")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mms_twin.io.study", description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="runs/sweeps", help="where the sweeps' output folders are")
    parser.add_argument("--out", default="docs/results.md")
    parser.add_argument("--img", default="docs/img/results")
    args = parser.parse_args(argv)
    names = " ".join(a.sweep for a in AXES)
    command = (f"for s in {names}; do\n  mms-twin sweep scenarios/sweeps/$s.toml --out {args.runs}/$s --resume\n"
               f"done\npython -m mms_twin.io.study --runs {args.runs} --out {args.out} --img {args.img}")
    path = write_study(args.runs, args.out, args.img, command=command)
    print(f"wrote {path}", file=sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
