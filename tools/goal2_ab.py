"""Issue 15 goal 2 (run with recording / bare mj_step of that run), two source trees alternated.

    python tools/goal2_ab.py --base /path/to/other/src [--seconds 10] [--repeats 3]

Runs ``mms_twin.run.bench._recorded_run_against_replay`` (the figure ``mms-twin bench`` prints
as "issue 15 goal 2", here over ``--seconds`` of the default ``proposed`` run) in a child
process per tree, ``--base`` then this checkout's ``src``, ``--repeats`` times, and prints per
run the CPU time per tick of the run and of the bare replay and both ratios (docs/plant.md,
"The closed loop against bare physics"). On a shared machine compare the CPU ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

_CHILD = """
import json, sys
from mms_twin.run import bench
g = bench._recorded_run_against_replay(bench._scenario(float(sys.argv[1]), "proposed"))
print(json.dumps(g))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the other tree's src folder")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    here = str(Path(__file__).resolve().parents[1] / "src")
    for _ in range(args.repeats):
        for src in (args.base, here):
            env = {**os.environ, "PYTHONPATH": src, "RERUN_ANALYTICS": "0"}
            out = subprocess.run([sys.executable, "-c", _CHILD, str(args.seconds)], env=env,
                                 capture_output=True, text=True, check=True, cwd="/tmp")  # fmt: skip
            g = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{src}: run {g['run_cpu'] * 1e6:.1f} us CPU/tick, replay {g['replay_cpu'] * 1e6:.1f};"
                  f" ratio CPU {g['run_cpu'] / g['replay_cpu']:.3f}, wall {g['run_wall'] / g['replay_wall']:.3f}",
                  flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
