"""The files ``mms-twin calibrate`` writes: ``calibrated.toml``, ``calibration.json``, plots.

``calibrated.toml`` is BASE's own mapping with the fitted values written in
(:func:`mms_twin.run.overrides.apply_overrides`), dumped as TOML by :func:`dumps_toml`, so
``mms-twin run calibrated.toml`` takes it as it is. ``calibration.json`` is the report of
:func:`mms_twin.run.calibrate.calibrate` (docs/calibration.md lists its keys). The plots are
``fit.png`` (measured against simulated, before and after, every window side by side) and
``worst_window.png`` (the window with the largest residual after the fit, zoomed).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mms_twin.io.results import atomic_path, write_json

__all__ = ["CALIBRATED_FILE", "REPORT_FILE", "dumps_toml", "write_calibration"]

CALIBRATED_FILE = "calibrated.toml"
REPORT_FILE = "calibration.json"
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else '"' + k.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        if v and all(isinstance(x, Mapping) for x in v):
            raise TypeError("arrays of tables are written by _table")
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if v is None:
        raise TypeError("TOML has no null")
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _table(lines: list[str], data: Mapping[str, Any], path: tuple[str, ...]) -> None:
    scalars = {k: v for k, v in data.items() if not isinstance(v, Mapping) and not _is_aot(v) and v is not None}
    tables = {k: v for k, v in data.items() if isinstance(v, Mapping)}
    arrays = {k: v for k, v in data.items() if _is_aot(v)}
    if path and (scalars or not tables):
        lines.append("")
        lines.append("[" + ".".join(_key(p) for p in path) + "]")
    for k, v in scalars.items():
        lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in tables.items():
        _table(lines, v, (*path, k))
    for k, items in arrays.items():
        for item in items:
            lines.append("")
            lines.append("[[" + ".".join(_key(p) for p in (*path, k)) + "]]")
            for kk, vv in item.items():
                if isinstance(vv, Mapping):
                    raise TypeError("nested tables inside arrays of tables are not written")
                if vv is not None:
                    lines.append(f"{_key(kk)} = {_value(vv)}")


def _is_aot(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and bool(v) and all(isinstance(x, Mapping) for x in v)


def dumps_toml(data: Mapping[str, Any], *, header: Sequence[str] = ()) -> str:
    """``data`` (str keys; str, bool, int, float, lists, tables, arrays of tables) as TOML text,
    with ``header`` lines as ``#`` comments on top; None values are left out (TOML has no
    null, and the scenario schema's optional keys default to None)."""
    lines = [f"# {h}" if h else "#" for h in header]
    _table(lines, data, ())
    return "\n".join(lines).lstrip("\n") + "\n"


def write_calibration(out_dir: str | Path, result: Any, *, header: Sequence[str] = ()) -> dict[str, str]:
    """Write the calibration files of ``result`` (a CalibrationResult) into ``out_dir``.

    Returns the file names by role (``scenario``, ``report``, ``plots``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = dict(result.data)
    data.pop("name", None)  # the file's stem names it, as for any scenario file
    text = dumps_toml(data, header=header)
    with atomic_path(out / CALIBRATED_FILE) as tmp:
        tmp.write_text(text, encoding="utf-8")
    plots = _plot(out, result)
    report = dict(result.report)
    report["files"] = {"scenario": CALIBRATED_FILE, "plots": plots}
    write_json(out / REPORT_FILE, report)
    return {"scenario": CALIBRATED_FILE, "report": REPORT_FILE, "plots": ", ".join(plots)}


def _plot(out: Path, result: Any) -> list[str]:
    """fit.png and worst_window.png (module notes); [] when matplotlib cannot draw."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a dependency
        return []
    windows = result.windows
    floors = result.report["noise_floor"]

    def rms(sim: Any, meas: Any) -> float:
        if sim is None:
            return math.inf
        return float(np.sqrt(np.mean(((sim[0] - meas[0]) / floors["load_angle"]) ** 2))
                     + np.mean(((sim[1] - meas[1]) / floors["z"]) ** 2))

    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    offset = 0.0
    for j, (w, meas, before, after) in enumerate(
            zip(windows, result.measured, result.before, result.after, strict=True)):
        dt = result.sample_periods[j]
        t = offset + dt * np.arange(1, meas[0].shape[0] + 1)
        axes[0].plot(t, (meas[0] - meas[0][0]) * 1e3, "k", lw=1.0, label="measured" if j == 0 else None)
        for sim, style, label in ((before, "C3--", "before"), (after, "C0", "after")):
            if sim is None:
                continue
            lbl = label if j == 0 else None
            axes[0].plot(t, (sim[0] - meas[0][0]) * 1e3, style, lw=0.8, label=lbl)
            axes[1].plot(t, (sim[0] - meas[0]) * 1e6, style, lw=0.8, label=lbl)
            axes[2].plot(t, (sim[1] - meas[1]).mean(axis=1) * 1e6, style, lw=0.8, label=lbl)
        offset = t[-1] + 0.02
        for ax in axes:
            ax.axvline(offset - 0.01, color="0.85", lw=0.5)
    axes[0].set_ylabel("load angle from window start (mrad)")
    axes[1].set_ylabel("load residual (µrad)")
    axes[2].set_ylabel("mean z_i residual (µrad)")
    axes[2].set_xlabel("replay windows side by side (s of replay)")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_title("calibration: measured vs twin replay, before and after the fit")
    fig.tight_layout()
    files = []
    with atomic_path(out / "fit.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    files.append("fit.png")

    scores = [rms(a, m) for a, m in zip(result.after, result.measured, strict=True)]
    worst = int(np.argmax(scores))
    w, meas, before, after = windows[worst], result.measured[worst], result.before[worst], result.after[worst]
    dt = result.sample_periods[worst]
    t = dt * np.arange(1, meas[0].shape[0] + 1)
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    axes[0].plot(t, (meas[0] - meas[0][0]) * 1e3, "k", lw=1.2, label="measured")
    colours = ["C0", "C1", "C2", "C4"]
    for sim, style, label in ((before, "--", "before"), (after, "-", "after")):
        if sim is None:
            continue
        axes[0].plot(t, (sim[0] - meas[0][0]) * 1e3, style, color="C3" if label == "before" else "C0",
                     lw=0.9, label=label)
        for i in range(meas[1].shape[1]):
            axes[1].plot(t, sim[1][:, i] * 1e3, style, color=colours[i], lw=0.8,
                         label=f"z{i + 1} {label}")
    for i in range(meas[1].shape[1]):
        axes[1].plot(t, meas[1][:, i] * 1e3, ":", color="k", lw=0.8, label="z measured" if i == 0 else None)
    axes[0].set_ylabel("load angle from start (mrad)")
    axes[1].set_ylabel("z_i (mrad, load side)")
    axes[1].set_xlabel(f"time in window (s); window {worst + 1} of {len(windows)}")
    axes[0].set_title("worst window after the fit, zoomed")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=7, ncol=3)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(out / "worst_window.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    files.append("worst_window.png")
    return files
