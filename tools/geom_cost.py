"""What a geom costs MuJoCo per step when it collides with nothing: the twin's drive with idle geoms added.

    valgrind --tool=callgrind --toggle-collect=mj_step python tools/geom_cost.py --extra 0
    valgrind --tool=callgrind --toggle-collect=mj_step python tools/geom_cost.py --extra 200
    callgrind_annotate callgrind.out.<pid> | grep "mj_collision \\|mj_local2GlobalQuat"

Builds the twin's tooth model (``mjcf.build_model(proxies=False)``, its collision hooks) with ``--extra`` tiny hidden
spheres on the load gear that collide with nothing (contype and conaffinity 0, group 4), then
steps the callgrind drive of docs/plant.md (four motors at +2.5 N·m for 0.1 s, then −2.5 N·m for
0.1 s). The difference between two counts is what MuJoCo spends on geoms as such (their poses
and ``mj_collision``'s per-geom work), whatever they collide with (docs/plant.md, "Where 3×
came from, and what is left").
"""

from __future__ import annotations

import argparse

import mujoco

from mms_twin.plant import mjcf
from mms_twin.plant.geometry import GearTrainSpec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--extra", type=int, default=200, help="idle geoms to add to the load gear")
    args = parser.parse_args()
    spec_of = mjcf.build_spec

    def with_idle_geoms(geometry: GearTrainSpec, **kw: bool) -> mujoco.MjSpec:
        spec = spec_of(geometry, **kw)
        load = next(b for b in spec.bodies if b.name == mjcf.LOAD_BODY)
        for i in range(args.extra):
            load.add_geom(name=f"idle{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.001, 0.0, 0.0],
                          pos=[0.01, 0.0, 0.2], contype=0, conaffinity=0, group=4, density=0.0)  # fmt: skip
        return spec

    mjcf.build_spec = with_idle_geoms  # build_model compiles through it (its cache is per process)
    model = mjcf.build_model(GearTrainSpec(), proxies=False)  # the tooth model, as measured
    data = mujoco.MjData(model)
    steps = round(0.1 / model.opt.timestep)
    for torque in (2.5, -2.5):
        data.ctrl[:] = torque
        mujoco.mj_step(model, data, nstep=steps)
    print(f"{model.ngeom} geoms ({args.extra} idle), {2 * steps} steps, {data.ncon} contacts at the end")


if __name__ == "__main__":
    main()
