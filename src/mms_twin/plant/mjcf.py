"""Gear-train geometry -> MuJoCo model (MjSpec), the generator of ``models/mms4.xml``.

Layout (docs/contracts.md): the load gear at the origin on hinge ``load`` (axis +z); four pinions
at azimuth 0°, 90°, 180°, 270° at the standard centre distance, each on its own hinge
``motor1..motor4`` with axis -z, so that a positive motor angle turns the load positively
(external gears counter-rotate) and theta_i = motor_angle_i / n is directly comparable with
load_angle. Torque actuators ``motor1..motor4`` act on the motor hinges (motor side, N·m, gear 1,
unlimited: the plant clips). ``<custom>`` numerics: ``gear_ratio`` (n) and ``backlash`` (total
load-side free play 2*alpha, rad).

Assembly: at all-zero joint angles every pinion tooth that faces the load sits in the middle of
its load gap (see :meth:`GearTrainSpec.tooth_angles`), so the backlash coordinate
z_i = motor_angle_i / n - load_angle is zero mid-gap and |z_i| <= alpha is the free band.

Collision: every tooth is one convex mesh geom (the extruded involute outline of
:meth:`GearTrainSpec.collision_profile`: the tooth above the lowest point a mating tip can
reach); load teeth have contype 1 / conaffinity 2, pinion teeth contype 2 / conaffinity 1, so
pinions collide with the load gear only. Hubs and shafts are visual (group 1, no collision).
That is the tooth model, the one ``models/mms4.xml`` holds for raw MuJoCo. The twin steps the
proxy model where it can (:func:`build_model`, plant/proxy.py): each gear's teeth one hidden box
geom (group 3) and a ``<numeric>`` of their polygons, drawn by one visual mesh of all its teeth,
every step the same bits as the tooth model with the twin's collision hooks.
Solver settings (docs/plant.md, "Contact settings, and why"), kept by the tests: PGS (20
sweeps), implicitfast, solref time constant = contact_timeconst_factor × timestep (Newton let
teeth pass through each other in the prototype).
"""

from __future__ import annotations

import copy
import functools
import math
from pathlib import Path

import mujoco
import numpy as np

from mms_twin.interface import LOAD_NAME, MOTOR_NAMES
from mms_twin.plant import narrow, pretest, proxy
from mms_twin.plant.geometry import GearTrainSpec

DEFAULT_MODEL_PATH: Path = Path("models") / "mms4.xml"
"""The generated copy of the default model for the MuJoCo viewer, relative to the working
directory (``models/mms4.xml`` at the root of a checkout). The package never needs it:
:func:`build_model` builds the model from the geometry, so an installed wheel runs without it."""

LOAD_BODY = "load_gear"
PINION_BODIES: tuple[str, ...] = tuple(f"pinion{i + 1}" for i in range(len(MOTOR_NAMES)))
LOAD_CONTYPE, LOAD_CONAFFINITY = 1, 2
PINION_CONTYPE, PINION_CONAFFINITY = 2, 1
SOLVER_ITERATIONS = 20
"""PGS sweeps per step (MuJoCo's default is 100)."""
_STEEL = 7850.0  # kg/m^3, only for the (irrelevant to hinges) body masses


def tooth_geom_name(body: str, k: int) -> str:
    """Name of tooth ``k`` of ``body`` ("load_gear" or "pinionI"), e.g. ``pinion2_tooth07``."""
    return f"{body}_tooth{k:02d}"


def proxy_geom_name(body: str) -> str:
    """Name of the gear proxy of ``body`` in a proxy model (plant/proxy.py), e.g. ``pinion2_teeth``."""
    return f"{body}_teeth"


def proxy_teeth_name(body: str) -> str:
    """Name of the ``<numeric>`` holding the teeth of ``body`` in a proxy model."""
    return f"{body}_teeth"


def _tooth_mesh_vertices(geometry: GearTrainSpec, side: str) -> list[float]:
    """Extruded collision-tooth outline (:meth:`GearTrainSpec.collision_profile`), flat list of
    xyz (m), z = ±face_width/2."""
    outline = geometry.collision_profile(side)
    half = 0.5 * geometry.face_width
    verts = [(x, y, z) for z in (-half, half) for x, y in outline]
    return [float(round(c, 9)) for v in verts for c in v]


def _gear_mesh(geometry: GearTrainSpec, side: str) -> tuple[list[float], list[int]]:
    """A visual mesh of all teeth of a ``side`` gear (pinion: as pinion 0's turned by −azimuth,
    i.e. tooth 0 at π): each tooth's collision prism (the hull of its extruded outline), with
    its faces, as flat xyz (m) and vertex-index triples."""
    outline = pretest._hull(np.asarray(geometry.collision_profile(side), dtype=np.float64))
    half, k = 0.5 * geometry.face_width, len(outline)
    angles = geometry.tooth_angles(side) - (geometry.pinion_azimuth(0) if side == "pinion" else 0.0)
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x, y = outline[:, 0] * c - outline[:, 1] * s, outline[:, 0] * s + outline[:, 1] * c  # (teeth, k)
    rings = [np.stack([x, y, np.full_like(x, z)], axis=-1) for z in (-half, half)]
    vertices = np.round(np.concatenate(rings, axis=1), 9)  # (teeth, 2k, 3): bottom ring, top ring
    j = np.arange(1, k - 1)
    ends = np.concatenate([np.column_stack([np.zeros_like(j), j + 1, j]),  # bottom fan, facing -z
                           np.column_stack([np.full_like(j, k), k + j, k + j + 1])])  # top fan
    a = np.arange(k)
    b = (a + 1) % k
    flanks = np.concatenate([np.column_stack([a, b, b + k]), np.column_stack([a, b + k, a + k])])
    faces = np.concatenate([ends, flanks])[None] + (2 * k * np.arange(len(angles)))[:, None, None]
    return vertices.ravel().tolist(), faces.ravel().tolist()


def _quat_z(angle: float) -> list[float]:
    return [math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle)]


def _set_inertia(body: mujoco.MjsBody, inertia: float) -> None:
    """Explicit inertial on the hinge axis with polar inertia ``inertia``, kg·m².

    Only the polar component enters the hinge dynamics; the others satisfy the triangle
    inequality MuJoCo checks, and the mass (1 kg) plays no role on a fixed axis. ``ipos`` must
    be set explicitly: left unset (NaN) the XML writer emits the body position instead."""
    body.explicitinertial = True
    body.mass = 1.0
    body.ipos = [0.0, 0.0, 0.0]
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.inertia = [0.6 * inertia, 0.6 * inertia, inertia]


def build_spec(geometry: GearTrainSpec, *, proxies: bool = False) -> mujoco.MjSpec:
    """The gear train as an :class:`mujoco.MjSpec` (uncompiled): every tooth a convex mesh geom,
    or with ``proxies`` each gear's teeth one box proxy and a ``<numeric>`` (plant/proxy.py;
    :func:`_compiled_proxies` fills in their rows, and the model is only right with the proxy
    function installed)."""
    g = geometry
    spec = mujoco.MjSpec()
    spec.modelname = "mms4"
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    opt = spec.option
    opt.timestep = g.physics_timestep
    opt.solver = mujoco.mjtSolver.mjSOL_PGS
    # PGS warm-starts from the last step's forces and the few tooth contacts change little per
    # step: 20 sweeps reach the 100-sweep forces to ~1e-6 relative and cost a fifth
    # (docs/plant.md, "Speed levers").
    opt.iterations = SOLVER_ITERATIONS
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # One contact per tooth pair: the teeth are prisms along the hinge axes, so where along the
    # face width the contact sits does not change the hinge dynamics, and fewer redundant
    # contacts make PGS faster and the mesh force less noisy (docs/plant.md, contact settings).
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
    # Exact constraint-space diagonal for the soft-contact regulariser R = (1-d)/d * A_ii. The
    # default approximation uses the bodies' translational inverse weights, which are zero for
    # gears whose centre of mass is on their hinge: R collapses to 1e-15, the contacts become
    # rigid, sit at zero penetration and flicker on/off (measured: mesh torque std ~ its mean).
    opt.enableflags |= mujoco.mjtEnableBit.mjENBL_DIAGEXACT
    opt.gravity = [0.0, 0.0, 0.0]  # axes vertical through the centres of mass: no gravity torque
    spec.visual.global_.offwidth = 1280
    spec.stat.center = [0.0, 0.0, 0.0]
    spec.stat.extent = 0.5

    # Room in every geom's user row for its tooth-pair pre-test polygon (plant/pretest.py) and
    # its exact polygon (plant/narrow.py), written after compiling, from the compiled meshes;
    # in a proxy model for a proxy's row (plant/proxy.py), the polygons being in <numeric>s.
    spec.nuser_geom = proxy.PROXY_SIZE if proxies else narrow.USER_SIZE

    spec.add_numeric(name="gear_ratio", data=[g.gear_ratio])
    spec.add_numeric(name="backlash", data=[g.backlash_angle])

    spec.add_material(name="load_steel", rgba=[0.55, 0.58, 0.62, 1.0])
    spec.add_material(name="pinion_steel", rgba=[0.80, 0.55, 0.20, 1.0])
    spec.add_material(name="hub", rgba=[0.30, 0.32, 0.35, 1.0])
    if proxies:
        for side in ("load", "pinion"):
            vertices, faces = _gear_mesh(g, side)
            spec.add_mesh(name=f"{side}_gear", uservert=vertices, userface=faces)
    else:
        spec.add_mesh(name="load_tooth", uservert=_tooth_mesh_vertices(g, "load"))
        spec.add_mesh(name="pinion_tooth", uservert=_tooth_mesh_vertices(g, "pinion"))

    world = spec.worldbody
    world.add_light(name="top_light", pos=[0.0, 0.0, 1.5], dir=[0.0, 0.0, -1.0])
    world.add_camera(name="top", pos=[0.0, 0.0, 1.4], quat=[1.0, 0.0, 0.0, 0.0])

    condim = 3 if g.tooth_friction > 0 else 1
    contact = dict(
        condim=condim,
        friction=[g.tooth_friction, 0.005, 0.0001],
        solref=[g.contact_timeconst, g.contact_dampratio],
        solimp=list(g.contact_solimp),
        margin=g.contact_margin,
        density=0.0,
    )

    def add_gear(body: mujoco.MjsBody, side: str, angles: np.ndarray, contype: int, conaff: int,
                 material: str, turn: float = 0.0) -> None:
        body.add_geom(
            name=f"{body.name}_hub", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            # Visual only: up to where the collision teeth start, so they sit on it.
            size=[g.collision_start_radius(side), 0.5 * g.face_width * 0.98, 0.0],
            contype=0, conaffinity=0, group=1, material="hub", density=0.0,
        )  # fmt: skip
        if proxies:
            # the teeth as data (rows written after compiling) and one box holding their tip
            # circle, hidden (group 3), carrying their contact settings
            spec.add_numeric(name=proxy_teeth_name(body.name), data=np.zeros(len(angles) * proxy.TOOTH_SIZE))
            reach = g.tip_radius(side) + 1e-3
            body.add_geom(
                name=proxy_geom_name(body.name), type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[reach, reach, 0.5 * g.face_width], contype=contype, conaffinity=conaff, group=3,
                rgba=[0.0, 0.0, 0.0, 0.0], **contact,
            )  # fmt: skip
            # what the teeth look like: one visual mesh (their prisms), turned as this gear's
            body.add_geom(
                name=f"{body.name}_gear", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{side}_gear",
                quat=_quat_z(turn), contype=0, conaffinity=0, group=0, material=material, density=0.0,
            )  # fmt: skip
            return
        for k, angle in enumerate(angles):
            body.add_geom(
                name=tooth_geom_name(body.name, k), type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=f"{side}_tooth", quat=_quat_z(float(angle)),
                contype=contype, conaffinity=conaff, group=0, material=material, **contact,
            )  # fmt: skip

    load = world.add_body(name=LOAD_BODY, pos=[0.0, 0.0, 0.0])
    _set_inertia(load, g.load_inertia)
    load.add_joint(
        name=LOAD_NAME, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 0.0, 1.0],
        damping=g.load_damping,
    )  # fmt: skip
    add_gear(load, "load", g.tooth_angles("load"), LOAD_CONTYPE, LOAD_CONAFFINITY, "load_steel")

    for i, (motor, body_name) in enumerate(zip(MOTOR_NAMES, PINION_BODIES, strict=True)):
        azimuth = g.pinion_azimuth(i)
        centre = [g.centre_distance * math.cos(azimuth), g.centre_distance * math.sin(azimuth), 0.0]
        pinion = world.add_body(name=body_name, pos=centre)
        _set_inertia(pinion, g.motor_inertia)
        # Axis -z: a positive motor angle turns the pinion clockwise and the load anticlockwise.
        pinion.add_joint(
            name=motor, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 0.0, -1.0],
            damping=g.motor_damping,
        )  # fmt: skip
        # Tooth angles are measured about +z in the body frame (the body is not rotated).
        add_gear(pinion, "pinion", g.tooth_angles("pinion", i), PINION_CONTYPE,
                 PINION_CONAFFINITY, "pinion_steel", turn=azimuth)  # fmt: skip
        pinion.add_geom(
            name=f"{body_name}_shaft", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.012, 0.06, 0.0], pos=[0.0, 0.0, -0.06], contype=0, conaffinity=0, group=1,
            material="hub", density=0.0,
        )  # fmt: skip
        # A marker on the pinion so its rotation is visible in the viewer.
        pinion.add_geom(
            name=f"{body_name}_marker", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.5 * g.root_radius("pinion"), 0.003, 0.002],
            pos=[0.5 * g.root_radius("pinion") * math.cos(azimuth + math.pi),
                 0.5 * g.root_radius("pinion") * math.sin(azimuth + math.pi),
                 0.5 * g.face_width],
            quat=_quat_z(azimuth), contype=0, conaffinity=0, group=1, rgba=[0.9, 0.1, 0.1, 1],
            density=0.0,
        )  # fmt: skip
        act = spec.add_actuator(name=motor, target=motor, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.gainprm[0] = 1.0
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    load.add_geom(
        name=f"{LOAD_BODY}_marker", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.1, 0.004, 0.002], pos=[0.1, 0.0, 0.5 * g.face_width], contype=0, conaffinity=0,
        group=1, rgba=[0.9, 0.1, 0.1, 1], density=0.0,
    )  # fmt: skip
    return spec


def build_model(geometry: GearTrainSpec | None = None, *, proxies: bool | None = None) -> mujoco.MjModel:
    """The gear train compiled for ``geometry`` (default rig if None): a model of the caller's
    own, which it may edit (then ``mujoco.mj_setConst``).

    Installs the twin's collision hooks (:func:`install_collision_hooks`) if they are not yet.
    With ``proxies`` None the model is the proxy model (one collision box per gear, its teeth
    as data, plant/proxy.py: every step the same bits as the tooth model, ~1.5x faster) where
    :func:`proxy_reason` allows it, else the tooth model (every tooth a mesh geom); True asks
    for the proxy model (ValueError where it is not allowed), False for the tooth model. A proxy
    model is only right in a process with the proxy function installed (this one, or any that
    calls :func:`install_collision_hooks`); for MuJoCo elsewhere (its viewer, a saved copy)
    use the tooth model, :func:`to_xml` / ``models/mms4.xml``.

    Each is a copy (``mj_copyModel``, ~0.3 ms) of one model compiled once per geometry in this
    process (the tooth model ~35 ms, the proxy model ~40 ms more, from the tooth model's rows): a
    sweep's runs mostly share their geometry, and the copy has the same bits.
    """
    g = GearTrainSpec() if geometry is None else geometry
    # process-global, once: the twin's physics is that of this model stepped anywhere in the
    # process, raw or not
    install_collision_hooks()
    reason = proxy_reason(g)
    if proxies is None:
        proxies = not reason
    elif proxies and reason:
        raise ValueError(f"no proxy model for this geometry: {reason}")
    return copy.copy(_compiled_proxies(g) if proxies else _compiled(g))


def install_collision_hooks() -> tuple[str, str, str]:
    """Install the twin's three collision hooks, all process-global and idempotent: the
    tooth-pair pre-test (plant/pretest.py: drops tooth pairs proven apart, same bits), the
    exact narrow phase (plant/narrow.py: tooth pairs as polygons, the same contacts to ~1e-16 m)
    and the gear-proxy function (plant/proxy.py: a gear pair's tooth contacts from one box
    pair, the same bits as the two before). Returns why each is not installed, "" when it is:
    ``(pre-test, narrow phase, proxies)``. Only models carrying the teeth's polygons
    (:func:`build_model`'s) are stepped any differently."""
    return pretest.install(), narrow.install(), proxy.install()


def proxy_reason(geometry: GearTrainSpec | None = None) -> str:
    """Why :func:`build_model` makes ``geometry``'s tooth model rather than its proxy model, ""
    when it makes the proxy model: the proxy function not installed, or a contact margin (a
    pair of teeth apart within it is measured by MuJoCo's 3D narrow phase, on tooth geoms)."""
    g = GearTrainSpec() if geometry is None else geometry
    if not proxy.installed():
        why = proxy.install()
        if why:
            return f"the gear-proxy function is not installed ({why})"
    if g.contact_margin > 0:
        return f"contact_margin is {g.contact_margin:g} m (> 0)"
    return ""


@functools.lru_cache(maxsize=8)
def _compiled(geometry: GearTrainSpec) -> mujoco.MjModel:
    """The compiled model of ``geometry``, never handed out (:func:`build_model` copies it),
    its teeth carrying their pre-test and exact polygons (plant/pretest.py, plant/narrow.py)."""
    model = build_spec(geometry).compile()
    teeth = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
             and (model.geom_contype[g] or model.geom_conaffinity[g])]  # fmt: skip
    pretest.write_polygons(model, teeth)
    narrow.write_polygons(model, teeth)
    return model


@functools.lru_cache(maxsize=8)
def _compiled_proxies(geometry: GearTrainSpec) -> mujoco.MjModel:
    """The compiled proxy model of ``geometry`` (plant/proxy.py), never handed out: each gear's
    ``<numeric>`` holds its teeth's rows of the tooth model (:func:`_compiled`), in tooth order,
    and its proxy's ``geom_user`` row points at them."""
    teeth_model = _compiled(geometry)
    model = build_spec(geometry, proxies=True).compile()
    g = geometry
    gears = [(LOAD_BODY, "load", 0)] + [(b, "pinion", i) for i, b in enumerate(PINION_BODIES)]
    tables = {}
    for body, side, _ in gears:
        rows = [teeth_model.geom_user[teeth_model.geom(tooth_geom_name(body, k)).id] for k in range(g.teeth(side))]
        tables[body] = proxy.tooth_rows(np.array(rows))
    reach = {side: proxy.reach(tables[body]) for body, side, _ in gears}
    for body, side, index in gears:
        numeric = model.numeric(proxy_teeth_name(body))
        start = int(model.numeric_adr[numeric.id])
        model.numeric_data[start : start + tables[body].size] = tables[body]
        model.geom_user[model.geom(proxy_geom_name(body)).id, : proxy.PROXY_SIZE] = proxy.proxy_row(
            numeric.id, tables[body], float(g.tooth_angles(side, index)[0]),
            other_reach=reach["pinion" if side == "load" else "load"], centre_distance=g.centre_distance,
        )  # fmt: skip
    return model


def to_xml(geometry: GearTrainSpec | None = None) -> str:
    """MJCF text of the gear train (``models/mms4.xml`` is ``to_xml(GearTrainSpec())``)."""
    spec = build_spec(GearTrainSpec() if geometry is None else geometry)
    header = (
        "<!-- Generated by mms_twin.plant.mjcf.to_xml(GearTrainSpec()); do not edit by hand. "
        "Regenerate with `mms-twin model export`. -->\n"
    )
    return header + spec.to_xml()


def baseline_model() -> mujoco.MjModel:
    """Compile the frozen default model from before the speed work (package data
    ``mms_twin/data/mms4_baseline.xml``), which ``mms-twin bench`` times against the current
    default side by side (docs/plant.md, "Speed levers"). Frozen: never regenerated."""
    from mms_twin.data import BASELINE_MODEL

    return mujoco.MjModel.from_xml_string(BASELINE_MODEL.read_text(encoding="utf-8"))
