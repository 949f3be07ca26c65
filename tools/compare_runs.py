"""Bit-for-bit comparison of two folders of runs (the same runs made by two versions).

    python tools/compare_runs.py RUNS_A RUNS_B

For every run folder in RUNS_A (each with ``trace.parquet`` and ``summary.json``, as
``mms-twin run --out RUNS_A/<name>`` writes them): every trace column equal (NaN equal to NaN)
and the summary's metrics, termination, message, checks and step count equal. Prints one line
per run and ``ALL BIT-IDENTICAL`` or ``DIFFERENCES`` (exit 1).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

KEYS = ("metrics", "termination", "message", "envelope_ok", "checks_ok", "bound_checks", "steps", "sim_time_s")


def main() -> int:
    a, b = Path(sys.argv[1]), Path(sys.argv[2])
    ok = True
    for run in sorted(p.name for p in a.iterdir() if (p / "trace.parquet").exists()):
        ta, tb = pq.read_table(a / run / "trace.parquet"), pq.read_table(b / run / "trace.parquet")
        differing = [c for c in ta.column_names if c not in tb.column_names or not np.array_equal(
            ta[c].to_numpy(zero_copy_only=False), tb[c].to_numpy(zero_copy_only=False), equal_nan=True)]
        sa = json.loads((a / run / "summary.json").read_text())
        sb = json.loads((b / run / "summary.json").read_text())
        summary = [k for k in KEYS if json.dumps(sa.get(k), sort_keys=True) != json.dumps(sb.get(k), sort_keys=True)]
        same = not differing and not summary and set(ta.column_names) == set(tb.column_names)
        print(f"{run:28s} rows {ta.num_rows:6d} columns {len(ta.column_names):3d} "
              f"{'same' if same else f'DIFFER: columns {differing} summary {summary}'}")
        ok &= same
    print("ALL BIT-IDENTICAL" if ok else "DIFFERENCES")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
