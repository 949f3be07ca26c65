"""A scenario on today's twin model and on the frozen model from before the speed work.

    python tools/fidelity_vs_baseline.py [SCENARIO] [--controller NAME]

Runs SCENARIO (default ``scenarios/paper_sine.toml``; the twin on the default geometry, the
only one the frozen model is of) twice with the same controller code and
design model: once as ``mms-twin run`` would, once with the twin's MuJoCo model replaced by the
frozen one (``mjcf.baseline_model``: the teeth, contact and solver settings before issue 15,
stepped by MuJoCo alone, neither the tooth-pair pre-test nor the exact narrow phase
installed). Prints the steady metrics of both and their relative change: issue 15's "equal
fidelity" asks for the ``paper_sine`` steady metrics of ``proposed`` within ±10 %
(docs/plant.md, "Speed levers"). Each run in its own process: the collision hooks are
process-global.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

KEYS = ("steady_rms_error", "steady_max_abs_error", "reversal_peak_error", "flank_changes", "bias_impulse",
        "control_energy", "max_penetration")

_CHILD = r"""
import json, sys, tempfile
from pathlib import Path
import mms_twin.plant.twin as twin
from mms_twin.plant import mjcf, narrow, pretest
from mms_twin.run.runner import execute
from mms_twin.run.scenario import load_scenario

scenario_path, controller, which = sys.argv[1:4]
if which == "before":
    def frozen(geometry=None):
        narrow.uninstall()
        pretest.uninstall()
        return mjcf.baseline_model()

    twin.build_model = frozen
    narrow.install = pretest.install = lambda: "off: the model before issue 15"
scenario = load_scenario(scenario_path)
from mms_twin.plant.geometry import GearTrainSpec

if scenario.plant.kind != "twin" or scenario.plant.geometry != GearTrainSpec():
    sys.exit("the frozen model is the default train: the scenario must run the twin on the default geometry")
if controller:
    scenario = scenario.with_controller(controller)
with tempfile.TemporaryDirectory() as tmp:
    run = execute(scenario, out_dir=Path(tmp), quiet=True, recording=False)
assert run.summary["termination"] == "completed", run.summary["message"]
print(json.dumps(run.summary["metrics"]))
"""


def _metrics(scenario: str, controller: str, which: str) -> dict[str, float]:
    done = subprocess.run([sys.executable, "-c", _CHILD, scenario, controller, which],
                          capture_output=True, text=True)  # fmt: skip
    if done.returncode:
        sys.exit(f"fidelity_vs_baseline: {done.stderr.strip().splitlines()[-1]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", nargs="?", default="scenarios/paper_sine.toml")
    parser.add_argument("--controller", default="", help="default: the scenario's")
    args = parser.parse_args()
    before = _metrics(args.scenario, args.controller, "before")
    now = _metrics(args.scenario, args.controller, "now")
    print(f"{'metric':<24} {'model before':>14} {'today':>14} {'change':>9}")
    for key in KEYS:
        a, b = before.get(key), now.get(key)
        if a is None or b is None:
            continue
        change = f"{100 * (b - a) / a:+.2f} %" if a else "—"
        print(f"{key:<24} {a:>14.6g} {b:>14.6g} {change:>9}")


if __name__ == "__main__":
    main()
