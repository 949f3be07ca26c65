"""How the exact tooth-pair narrow phase (plant/narrow.py) compares with MuJoCo's, on the default model.

    python tools/exact_narrow_phase.py [--seconds 0.8] [--repeats 5]

Over the reversing drive (every motor at ±2.5 N·m, reversed every 0.1 s) it prints, at every
tenth step, whether both narrow phases find the same contact pairs at that state, and the
largest differences in depth, position (in the gear plane) and normal; then the thread CPU
time of the drive with each (best of ``--repeats``, alternated), the tooth-pair pre-test
installed in both, and that of the model before issue 15 (``mjcf.baseline_model``) as MuJoCo
alone steps it, with every round's ratio (docs/plant.md, "Speed levers").
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from mms_twin.plant import narrow, pretest
from mms_twin.plant.mjcf import baseline_model, build_model


def use(exact: bool) -> None:
    if exact:
        assert narrow.install() == ""
    else:
        narrow.uninstall()


def contacts(model: mujoco.MjModel, data: mujoco.MjData, exact: bool) -> list[tuple]:
    use(exact)
    mujoco.mj_collision(model, data)
    return [(tuple(c.geom), c.dist, c.pos[:2].copy(), c.frame[:3].copy()) for c in data.contact[: data.ncon]]


def agreement(model: mujoco.MjModel, seconds: float) -> str:
    data = mujoco.MjData(model)
    steps = round(0.1 / model.opt.timestep)
    states = same = n = 0
    worst = np.zeros(3)
    for k in range(round(seconds / 0.1)):
        data.ctrl[:] = 2.5 * (1 if k % 2 == 0 else -1)
        for i in range(steps):
            mujoco.mj_step(model, data)
            if i % 10:
                continue
            theirs, ours = contacts(model, data, False), contacts(model, data, True)
            states += 1
            if [c[0] for c in ours] != [c[0] for c in theirs]:
                continue
            same += 1
            for a, b in zip(ours, theirs, strict=True):
                n += 1
                worst = np.maximum(worst, [abs(a[1] - b[1]), np.abs(a[2] - b[2]).max(), np.abs(a[3] - b[3]).max()])
    return (f"{same} of {states} states with the same contact pairs ({n} contacts); largest difference: "
            f"depth {worst[0]:.1e} m, position {worst[1]:.1e} m, normal {worst[2]:.1e}")  # fmt: skip


def drive_cpu(model: mujoco.MjModel, seconds: float, exact: bool | None) -> float:
    """Thread CPU s of the drive; ``exact`` None leaves the collision hooks as they are."""
    if exact is not None:
        use(exact)
    data = mujoco.MjData(model)
    steps = round(0.1 / model.opt.timestep)
    start = time.thread_time()
    for k in range(round(seconds / 0.1)):
        data.ctrl[:] = 2.5 * (1 if k % 2 == 0 else -1)
        mujoco.mj_step(model, data, nstep=steps)
    return time.thread_time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=0.8)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    assert pretest.install() == ""
    model = build_model(proxies=False)  # every tooth a geom: the lever measured here
    print(agreement(model, args.seconds))
    before = baseline_model()
    best = {"mujoco": np.inf, "exact": np.inf, "before": np.inf}
    rounds = []
    for _ in range(args.repeats):
        times = {"mujoco": drive_cpu(model, args.seconds, False), "exact": drive_cpu(model, args.seconds, True)}
        narrow.uninstall()
        pretest.uninstall()
        times["before"] = drive_cpu(before, args.seconds, None)
        assert pretest.install() == ""
        rounds.append(times["before"] / times["exact"])
        best = {k: min(best[k], times[k]) for k in best}
    print(f"{args.seconds:g} s of drive, thread CPU: MuJoCo's narrow phase {best['mujoco']:.3f} s, exact {best['exact']:.3f} s"
          f" ({best['mujoco'] / best['exact']:.2f}x); the model before issue 15, MuJoCo alone, {best['before']:.3f} s"
          f" ({best['before'] / best['exact']:.2f}x; per round {', '.join(f'{r:.2f}' for r in rounds)})")  # fmt: skip
    use(True)


if __name__ == "__main__":
    main()
