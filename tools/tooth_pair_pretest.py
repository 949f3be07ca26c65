"""What the tooth-pair pre-test (plant/pretest.py) drops and gives, on the default model.

    python tools/tooth_pair_pretest.py [--seconds 0.8] [--repeats 5]

Over the reversing drive (every motor at ±2.5 N·m, reversed every 0.1 s) it prints the geom
pairs per step that reach MuJoCo's contact filter, the share of them the pre-test drops (its
numpy reference, ``pretest.drops``, on the candidates a recording filter sees), whether the
drive ends in the same state bit for bit with and without it, and the thread CPU time of the
drive both ways (best of ``--repeats``, alternated) (docs/plant.md, "Speed levers").
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from mms_twin.plant import pretest
from mms_twin.plant.mjcf import build_model


def drive(model: mujoco.MjModel, seconds: float, on: bool, count: bool = False) -> tuple[np.ndarray, float, int, int]:
    """State after the drive, its thread CPU s, candidate pairs and pairs the pre-test drops."""
    if on:
        assert pretest.install() == ""
    else:
        pretest.uninstall()
    data = mujoco.MjData(model)
    steps = round(0.1 / model.opt.timestep)
    seen = dropped = 0
    cpu = 0.0
    for k in range(round(seconds / 0.1)):
        data.ctrl[:] = 2.5 * (1 if k % 2 == 0 else -1)
        for _ in range(steps):
            start = time.thread_time()
            mujoco.mj_step(model, data)
            cpu += time.thread_time() - start
            if count:
                s, d = _count(model, data)
                seen, dropped = seen + s, dropped + d
    return np.concatenate([data.qpos, data.qvel]), cpu, seen, dropped


def _count(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[int, int]:
    pairs = pretest.candidate_pairs(model, data)
    return len(pairs), sum(pretest.drops(model, data, g1, g2) for g1, g2 in pairs
                           if model.geom_user[g1, 0] == pretest.MAGIC and model.geom_user[g2, 0] == pretest.MAGIC)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.8)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    model = build_model(proxies=False)  # every tooth a geom: the lever measured here
    plain, _, _, _ = drive(model, args.seconds, on=False)
    fast, _, seen, dropped = drive(model, args.seconds, on=True, count=True)
    steps = round(args.seconds / model.opt.timestep)
    print(f"candidate pairs per step {seen / steps:.1f}, dropped by the pre-test {dropped / steps:.1f}"
          f" ({dropped / seen:.0%}); same state bit for bit: {np.array_equal(plain, fast)}")  # fmt: skip
    best = {False: np.inf, True: np.inf}
    for _ in range(args.repeats):
        for on in (False, True):
            best[on] = min(best[on], drive(model, args.seconds, on=on)[1])
    print(f"{args.seconds:g} s of drive, thread CPU: without {best[False]:.3f} s, with {best[True]:.3f} s"
          f" ({best[False] / best[True]:.2f}x)")  # fmt: skip
    pretest.uninstall()


if __name__ == "__main__":
    main()
