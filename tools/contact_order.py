"""The order MuJoCo leaves the twin's tooth contacts in, checked over a reversing drive.

    python tools/contact_order.py [--steps 4000]

Steps the twin's tooth model (``mjcf.build_model(proxies=False)``, its collision hooks installed) under ±2.5 N·m on
every motor, reversed every 400 steps, and after each step groups the contacts by body pair and
checks that each group is sorted by (geom1, geom2) and which bodies geom1 and geom2 belong to.
MuJoCo sorts the contacts of a body pair after its mid-phase (a stable sort on the geom ids), so
a collision function that replaced the mid-phase of a gear pair and emitted its tooth contacts
in ascending (load tooth, pinion tooth) order would leave the contact list, and so the solver's
rows, in today's order (docs/plant.md, "Where 3× came from, and what is left").
"""

from __future__ import annotations

import argparse

import mujoco

from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import build_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    args = parser.parse_args()
    model = build_model(GearTrainSpec(), proxies=False)  # every tooth a geom: the order to keep
    data = mujoco.MjData(model)
    groups = multi = unsorted = 0
    first_bodies: set[int] = set()
    second_bodies: set[int] = set()
    for k in range(args.steps):
        data.ctrl[:] = 2.5 if (k // 400) % 2 == 0 else -2.5
        mujoco.mj_step(model, data)
        by_pair: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for contact in data.contact[: data.ncon]:
            g1, g2 = int(contact.geom[0]), int(contact.geom[1])
            b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
            first_bodies.add(b1)
            second_bodies.add(b2)
            by_pair.setdefault((b1, b2), []).append((g1, g2))
        for pairs in by_pair.values():
            groups += 1
            multi += len(pairs) > 1
            unsorted += pairs != sorted(pairs)

    def names(bodies: set[int]) -> str:
        return ", ".join(model.body(b).name for b in sorted(bodies))

    print(f"mujoco {mujoco.__version__}, {args.steps} steps: {groups} body-pair groups of contacts, "
          f"{multi} with more than one, {unsorted} not sorted by (geom1, geom2); "
          f"geom1 on {names(first_bodies)}; geom2 on {names(second_bodies)}")


if __name__ == "__main__":
    main()
