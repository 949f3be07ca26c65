"""docs/results.md generator: claims judged per point from the sweeps' rows, coverage stated."""

from __future__ import annotations

import json

from mms_twin.io.results import write_json
from mms_twin.io.study import CLAIMS, claim_holds, claim_ratios, write_study
from mms_twin.io.sweep_report import write_results_table

AXIS = "plant.geometry.circular_backlash"
CONTROLLERS = ("pid", "dsc-fof", "dsc-chd", "dsc-chd-cbias", "proposed")


def _metrics(controller: str, gap: float) -> dict[str, float]:
    """Synthetic metrics: CHD beats FOF on the small gap only; proposed always best."""
    rms = {"pid": 3.0, "dsc-fof": 2.0, "dsc-chd": 1.5 if gap < 1e-3 else 2.5, "dsc-chd-cbias": 1.8,
           "proposed": 1.0}[controller] * 1e-4
    flanks = {"dsc-chd": 40.0, "proposed": 10.0}.get(controller, 30.0)
    bias = {"dsc-chd-cbias": 2.0, "proposed": 0.4}.get(controller, 0.0)
    return {"steady_rms_error": rms, "flank_changes": flanks, "bias_impulse": bias}


def _fake_sweep(root, *, gaps=(0.5e-3, 2e-3), seeds=2, leave_out=0):
    out = root / "backlash"
    runs, rows = [], []
    for p, gap in enumerate(gaps):
        for k in range(seeds):
            for c in CONTROLLERS:
                rid = f"{p}{k}{c}"
                runs.append({"run_id": rid, "point": p, "controller": c, "seed_index": k, "seed": 100 + k})
                m = {f"metric:{n}": v * (1.0 + 0.01 * k) for n, v in _metrics(c, gap).items()}
                rows.append({"run_id": rid, "point": p, AXIS: gap, "controller": c, "seed_index": k,
                             "seed": 100 + k, "status": "ok", **m, "message": ""})
    out.mkdir(parents=True)
    write_json(out / "sweep.json", {"axes": [AXIS], "points": [{AXIS: g} for g in gaps], "runs": runs,
                                    "set": {"duration": 6.0}, "seeds": list(range(seeds))})
    kept, late = rows[: len(rows) - leave_out], rows[len(rows) - leave_out:]
    write_results_table(out / "results.parquet", kept, axes=[AXIS])
    for row in late:  # finished after results.parquet was written: only its row.json exists
        (out / "runs" / row["run_id"]).mkdir(parents=True)
        metrics = {k.removeprefix("metric:"): v for k, v in row.items() if k.startswith("metric:")}
        write_json(out / "runs" / row["run_id"] / "row.json",
                   {"status": "ok", "message": "", "metrics": metrics})
    return out


def test_claim_ratios_follow_the_rows():
    chd, vibration, energy, best = CLAIMS
    rows = []
    for k in range(2):
        for c in CONTROLLERS:
            for gap in (0.5e-3, 2e-3):
                m = _metrics(c, gap)
                rows.append({AXIS: gap, "controller": c, "seed_index": k, "status": "ok", **m})
    r = claim_ratios(chd, rows, AXIS)
    assert chd.holds(r[0.5e-3]["ratio"]) and not chd.holds(r[2e-3]["ratio"])
    assert r[0.5e-3]["ratio"] == 1.5 / 2.0
    assert claim_ratios(vibration, rows, AXIS)[2e-3]["ratio"] == 10.0 / 40.0
    assert claim_ratios(energy, rows, AXIS)[2e-3]["ratio"] == 0.4 / 2.0
    b = claim_ratios(best, rows, AXIS)
    assert b[0.5e-3]["against"] == "dsc-chd" and b[2e-3]["against"] == "dsc-chd-cbias"
    # a controller with no completed run gives no ratio, and says why
    broken = [{**row, "status": "diverged"} if row["controller"] == "dsc-fof" else row for row in rows]
    assert claim_ratios(chd, broken, AXIS)[2e-3]["ratio"] is None
    assert "dsc-fof" in claim_ratios(chd, broken, AXIS)[2e-3]["note"]
    assert claim_holds(chd, claim_ratios(chd, broken, AXIS)[2e-3]) is None
    # proposed best on the completed seed, but it diverged on the other: the claim fails there
    one_down = [{**row, "status": "diverged"} if (row["controller"], row["seed_index"]) == ("proposed", 1)
                else row for row in rows]
    point = claim_ratios(best, one_down, AXIS)[0.5e-3]
    assert point["ratio"] < 1 and point["paired"] == 1 and point["failed"] == 1
    assert claim_holds(best, point) is False
    assert claim_holds(best, b[0.5e-3]) is True


def test_results_md_states_coverage_and_where_each_claim_holds(tmp_path):
    runs = tmp_path / "runs"
    _fake_sweep(runs, leave_out=3)
    out = write_study(runs, tmp_path / "docs" / "results.md", tmp_path / "docs" / "img", command="REGEN")
    text = out.read_text()
    assert "| `backlash` | circular backlash (mm) | 2 | 20 / 20 |" in text  # row.json runs counted
    for name in ("inertia_mismatch", "load_friction", "reference_frequency", "encoder_resolution"):
        assert f"| `{name}` |" in text and "not run" in text
    chd_section = text.split("## The CHD")[1].split("## ")[0]
    assert "| circular backlash | 0.5 mm (0.75) | 2 mm (1.25) |" in chd_section
    assert "Holds at 1 of 2 points" in chd_section
    assert "Holds at 2 of 2 points" in text.split("## The proposed")[1]
    assert "REGEN" in text
    for name in ("claim_chd", "claim_vibration", "claim_energy", "claim_best", "overview_steady_rms_error"):
        assert (tmp_path / "docs" / "img" / f"{name}.png").stat().st_size > 0
        assert f"(img/{name}.png)" in text
    assert json.loads((runs / "backlash" / "sweep.json").read_text())["axes"] == [AXIS]
