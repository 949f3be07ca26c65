"""Comparison report: every file written, every controller in the table, strict JSON."""

import json

import numpy as np
import pytest

from mms_twin.io.metrics import compute_metrics
from mms_twin.io.report import TABLE_COLUMNS, markdown_table, write_comparison
from mms_twin.io.trace import motor_columns, standard_columns

T = 1e-3
ALPHA = 1e-3
COMMAND = "mms-twin compare scenarios/paper_sine.toml --controllers pid,proposed --out out"


def synthetic(scale, n=1500, reversing=True):
    t = np.arange(n) * T
    tr = {c: np.zeros(n) for c in standard_columns(["wesn_norm"])}
    tr["time"] = t
    tr["reference_velocity"] = np.cos(2 * np.pi * t) if reversing else np.ones(n)
    tr["envelope"] = 5e-3 * np.exp(-2 * t) + 1e-3
    tr["error"] = scale * 1e-3 * np.sin(7 * t)
    for i, name in enumerate(motor_columns("motor{i}_torque")):
        tr[name] = np.sin(2 * np.pi * t + i)
    for name in motor_columns("z{i}"):
        tr[name] = 2 * ALPHA * np.sin(2 * np.pi * t)
    return tr


def run(tmp_path, names=("pid", "dsc-chd", "proposed"), reversing=True):
    results = {}
    for k, name in enumerate(names):
        tr = synthetic(k + 1.0, reversing=reversing)
        results[name] = (compute_metrics(tr, backlash_half_width=ALPHA, steady_start=0.5, control_period=T), tr)
    paths = write_comparison(
        tmp_path, results, scenario_name="paper_sine", backlash_half_width=ALPHA, command=COMMAND
    )
    return results, paths


def test_all_files_written_and_pngs_are_images(tmp_path):
    _, paths = run(tmp_path)
    assert set(paths) == {"json", "markdown", "error_plot", "reversal_plot", "metrics_plot"}
    for key in ("error_plot", "reversal_plot", "metrics_plot"):
        data = paths[key].read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, key
    # atomic writes leave no temporaries behind
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["comparison.json", "comparison.md", "error.png", "reversal.png", "metrics.png"]
    )


def test_json_maps_each_controller_to_its_metrics(tmp_path):
    results, paths = run(tmp_path)
    data = json.loads(paths["json"].read_text())
    assert list(data) == list(results)
    for name, (metrics, _) in results.items():
        assert data[name] == pytest.approx(metrics)


def test_table_lists_every_controller_in_order_with_units(tmp_path):
    results, paths = run(tmp_path)
    md = paths["markdown"].read_text()
    rows = [line for line in md.splitlines() if line.startswith("| `")]
    assert [r.split("`")[1] for r in rows] == list(results)
    header = next(line for line in md.splitlines() if line.startswith("| controller"))
    for unit in ("(mrad)", "(N·m·s)", "(% of ticks)"):
        assert unit in header
    # every row has as many cells as the header (no stray '|' from a header text)
    n_cells = header.count(" | ") + 1
    shown = [c for c in TABLE_COLUMNS if results["dsc-chd"][0].get(c[0]) is not None]
    assert n_cells == len(shown) + 1, "a column for every metric reported, none for one not reported"
    assert all(r.count(" | ") == n_cells - 1 for r in rows)
    assert COMMAND in md
    # the table leads with the steady RMS, in mrad
    assert header.startswith("| controller | steady RMS e (mrad) |")
    rms_shown = float(rows[1].split(" | ")[1])
    assert rms_shown == pytest.approx(results["dsc-chd"][0]["steady_rms_error"] * 1e3, rel=1e-3)


def test_missing_or_nan_metric_shows_a_dash_and_json_null(tmp_path):
    table = markdown_table({"pid": {"rms_error": float("nan")}})
    assert table.splitlines()[-1].startswith("| `pid` | – |")
    tr = synthetic(1.0)
    metrics = compute_metrics(tr, backlash_half_width=ALPHA, steady_start=0.5, control_period=T)
    metrics["rms_error"] = float("nan")
    paths = write_comparison(
        tmp_path, {"pid": (metrics, tr)}, scenario_name="s", backlash_half_width=ALPHA, command=COMMAND
    )
    assert json.loads(paths["json"].read_text())["pid"]["rms_error"] is None


def test_scenario_without_reversal_still_plots(tmp_path):
    _, paths = run(tmp_path, names=("pid",), reversing=False)
    assert paths["reversal_plot"].stat().st_size > 10_000


def test_no_controllers_rejected(tmp_path):
    with pytest.raises(ValueError, match="compare.controllers must name at least one controller"):
        write_comparison(tmp_path, {}, scenario_name="s", backlash_half_width=ALPHA, command=COMMAND)
