"""The tooth-pair narrow phase: a tooth against a tooth as two convex polygons, exactly.

Every tooth of the gear train is a convex prism: a convex polygon in its gear's plane, extruded
along the gear's axis, and every gear turns about the world's z axis on its hinge. Two such
prisms whose faces overlap along z penetrate exactly when their polygons do, by the same depth
and along the same normal (the faces overlap by millimetres, a flank penetration is
micrometres). MuJoCo finds that contact with its general 3D convex narrow phase (GJK and EPA on
the two ~100-vertex hulls), which after the pre-test (plant/pretest.py) is half of a step's
instructions (docs/plant.md, "Speed levers"). :func:`install` puts a compiled collision
function (``_narrow_kernel.collide``) in MuJoCo's table of narrow-phase functions,
``mjCOLLISIONFUNC[mjGEOM_MESH][mjGEOM_MESH]`` (the table MuJoCo exports for this purpose), which
for a pair of teeth

1. places both polygons (``geom_user`` rows written by :func:`write_polygons`: each tooth's hull
   projected along its body's z, in the body frame, counter-clockwise) by their bodies' poses;
2. takes the largest separation over the edge normals of both (separating-axis theorem; the
   other polygon's lowest vertex along each normal found by rotating calipers): at zero or
   above the teeth are not penetrating (no contact, as MuJoCo makes none at zero distance;
   with a margin MuJoCo measures the distance), below it is minus the penetration depth and
   its edge normal is the contact normal;
3. writes MuJoCo's one contact: ``dist`` = that separation, the normal from geom 1 to geom 2,
   the position midway between the witness points (the deepest vertex and its foot on the
   edge), at mid-height of the faces' overlap.

Anything else goes to MuJoCo's own ``mjc_Convex`` (the function the slot held): a geom without
a polygon (every other model), a body tilted off the z axis (``pretest.TILT``), a pair apart
with a margin, faces overlapping along z by less than the depth. So other models in the process
collide as before, bit for bit.

This is not bit-identical to MuJoCo's GJK/EPA: over a driven mesh the depth and position agree
to ~1e-16 m and the normal to ~1e-8 (EPA's polytope tolerance; the polygon's normal is exact),
and the contacts are the same pairs (``tests/test_narrow.py``). The twin's properties are
checked by its own tests, which pass unchanged (docs/plant.md, "Speed levers").

The collision function is process-global, installed once, not over one someone else put in the
slot. Its struct offsets are compiled in and cached by numba, so :func:`install` checks them
against the bindings and against what the compiled function reports, as the pre-test does.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from mms_twin.plant import _collision_slot, pretest

__all__ = [
    "EXACT", "EXACT_HEADER", "MAX_VERTICES", "STRIDE", "USER_SIZE", "contact", "install", "installed",
    "polygon_rows", "uninstall", "write_polygons",
]

MAGIC = pretest.MAGIC
"""A tooth's ``geom_user`` row starts with the pre-test's marker; its exact polygon follows the
pre-test's part."""
TILT = pretest.TILT
"""Largest off-axis term of a body's rotation treated as turning about the world's z."""
EXACT = pretest.USER_SIZE
"""Where a ``geom_user`` row's exact polygon starts (after the pre-test's 82 values)."""
EXACT_HEADER = 3
"""The exact part: vertex count K, the faces' z range (low, high) in the body frame, m, then
K × :data:`STRIDE` values."""
STRIDE = 5
"""Per vertex: (x, y) of vertex k and the outward unit normal (nx, ny) and offset c of edge
k → k+1 (n·x ≤ c inside), in the body frame, m."""
MAX_VERTICES = 64
"""Most vertices of an exact polygon (the default teeth have 48)."""
USER_SIZE = EXACT + EXACT_HEADER + STRIDE * MAX_VERTICES
"""``nuser_geom`` a model needs for the pre-test and the exact narrow phase (405)."""


# ------------------------------------------------------------------ polygons


def polygon_rows(hull: npt.NDArray[np.float64], z_range: tuple[float, float]) -> npt.NDArray[np.float64]:
    """The exact part of a ``geom_user`` row (``USER_SIZE - EXACT``,) of a counter-clockwise
    convex polygon ``hull`` (K, 2) whose prism spans ``z_range``."""
    k = len(hull)
    if not 3 <= k <= MAX_VERTICES:
        raise ValueError(f"an exact polygon of {k} vertices; 3 to {MAX_VERTICES} fit")
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    row = np.zeros(USER_SIZE - EXACT)
    row[0], row[1], row[2] = k, z_range[0], z_range[1]
    row[EXACT_HEADER : EXACT_HEADER + STRIDE * k] = np.column_stack(
        [hull, normals, np.einsum("ij,ij->i", normals, hull)]
    ).ravel()
    return row


def _is_prism(body_vertices: npt.NDArray[np.float64], hull: npt.NDArray[np.float64]) -> bool:
    """Whether the hull of ``body_vertices`` (N, 3) is ``hull`` swept along z: every vertex on one
    of two z levels, both levels holding the whole polygon."""
    z = body_vertices[:, 2]
    low, high = float(z.min()), float(z.max())
    tol = 1e-9 * max(1.0, float(np.abs(body_vertices).max()))
    if not np.all((np.abs(z - low) < tol) | (np.abs(z - high) < tol)) or high - low < tol:
        return False
    for level in (low, high):
        ring = body_vertices[np.abs(z - level) < tol, :2]
        level_hull = pretest._hull(ring)
        if len(level_hull) != len(hull) or np.abs(np.sort(level_hull, axis=0) - np.sort(hull, axis=0)).max() > tol:
            return False
    return True


def write_polygons(model: mujoco.MjModel, geoms: npt.ArrayLike) -> None:
    """Write the exact polygon of each mesh geom in ``geoms`` into ``model.geom_user[:, EXACT:]``:
    its hull (``mesh_vert`` placed by ``geom_pos``/``geom_quat``) projected on its body's xy
    plane, with the z range of its faces. The rows must carry the pre-test's part already
    (:func:`pretest.write_polygons`: the marker). A mesh whose hull is not a prism along the
    body's z gets no exact polygon (K = 0: MuJoCo's narrow phase for it). Needs ``nuser_geom``
    ≥ :data:`USER_SIZE`."""
    if model.nuser_geom < USER_SIZE:
        raise ValueError(f"nuser_geom is {model.nuser_geom}; the exact narrow phase needs {USER_SIZE}")
    first: dict[int, tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]] = {}
    for g in np.asarray(geoms, dtype=np.intp):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            raise ValueError(f"geom {g} is not a mesh")
        if model.geom_user[g, 0] != MAGIC:
            raise ValueError(f"geom {g} has no pre-test polygon (write it first)")
        mesh = int(model.geom_dataid[g])
        rotation = np.empty(9)
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        rotation = rotation.reshape(3, 3)
        known = first.get(mesh)
        if known is not None:
            # a tooth placed as the mesh's first one turned about z: the same row, turned
            r0, p0, row0 = known
            turn = rotation @ r0.T
            if max(abs(turn[0, 2]), abs(turn[1, 2]), abs(turn[2, 0]), abs(turn[2, 1])) < 1e-12:
                k = int(row0[0])
                part = row0[EXACT_HEADER : EXACT_HEADER + STRIDE * k].reshape(k, STRIDE)
                shift = model.geom_pos[g][:2] - turn[:2, :2] @ p0[:2]
                vertices = part[:, :2] @ turn[:2, :2].T + shift
                normals = part[:, 2:4] @ turn[:2, :2].T
                row = row0.copy()
                row[1:3] += model.geom_pos[g][2] - p0[2]
                row[EXACT_HEADER : EXACT_HEADER + STRIDE * k] = np.column_stack(
                    [vertices, normals, np.einsum("ij,ij->i", normals, vertices)]
                ).ravel()
                model.geom_user[g, EXACT:USER_SIZE] = row
                continue
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        body = model.mesh_vert[start : start + count].astype(np.float64) @ rotation.T + model.geom_pos[g]
        hull = pretest._hull(body[:, :2])
        if len(hull) > MAX_VERTICES or not _is_prism(body, hull):
            model.geom_user[g, EXACT:USER_SIZE] = 0.0
            continue
        row = polygon_rows(hull, (float(body[:, 2].min()), float(body[:, 2].max())))
        first.setdefault(mesh, (rotation, model.geom_pos[g].copy(), row))
        model.geom_user[g, EXACT:USER_SIZE] = row


def contact(model: mujoco.MjModel, data: mujoco.MjData, g1: int, g2: int) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The exact contact of teeth ``g1`` and ``g2`` at ``data``'s poses, in plain numpy (a
    reference for the tests): (dist, pos (3,), normal from g1 to g2 (3,)), or None when they do
    not penetrate. Both need exact polygons and bodies turning about z."""
    best, best_side, normal, vertex = -np.inf, 0, np.zeros(2), np.zeros(2)
    rows = [model.geom_user[g, EXACT:USER_SIZE] for g in (g1, g2)]
    bodies = [model.geom_bodyid[g] for g in (g1, g2)]
    placed = []
    for row, b in zip(rows, bodies, strict=True):
        k = int(row[0])
        part = row[EXACT_HEADER : EXACT_HEADER + STRIDE * k].reshape(k, STRIDE)
        turn = data.xmat[b].reshape(3, 3)[:2, :2]
        vertices = part[:, :2] @ turn.T + data.xpos[b, :2]
        normals = part[:, 2:4] @ turn.T
        placed.append((vertices, normals, part[:, 4] + normals @ data.xpos[b, :2]))
    for side in range(2):
        (_, normals, offsets), (other, _, _) = placed[side], placed[1 - side]
        projections = normals @ other.T
        separations = projections.min(axis=1) - offsets
        e = int(np.argmax(separations))
        if separations[e] > best:
            best, best_side = float(separations[e]), side
            normal, vertex = normals[e], other[int(np.argmin(projections[e]))]
    if best >= 0.0:
        return None
    z_low = max(data.xpos[b, 2] + row[1] for row, b in zip(rows, bodies, strict=True))
    z_high = min(data.xpos[b, 2] + row[2] for row, b in zip(rows, bodies, strict=True))
    pos = np.array([*(vertex - 0.5 * best * normal), 0.5 * (z_low + z_high)])
    return best, pos, np.array([*(normal if best_side == 0 else -normal), 0.0])


# ------------------------------------------------------------------ the collision function


@functools.lru_cache(maxsize=1)
def _slot() -> ctypes.c_void_p:
    """``mjCOLLISIONFUNC[mjGEOM_MESH][mjGEOM_MESH]`` in the library the bindings loaded."""
    mesh = int(mujoco.mjtGeom.mjGEOM_MESH)
    return _collision_slot.slot_address(mesh, mesh)


@functools.lru_cache(maxsize=1)
def _mjc_convex() -> int:
    """The address of MuJoCo's ``mjc_Convex`` (what the slot holds before :func:`install`)."""
    return _collision_slot.mujoco_function("mjc_Convex")


def _compiled(cache: bool) -> Any:
    """The numba ``cfunc`` of ``_narrow_kernel.collide`` (from numba's cache if ``cache``)."""
    return _collision_slot.compile_collision(_KERNEL, cache)


_CHECK_XML = """
<mujoco>
  <size nuser_geom="3"/>
  <worldbody>
    <body pos="0 0 0.1"><joint type="hinge" axis="0 0 1"/><geom size="0.05" user="1 2 3"/></body>
  </worldbody>
</mujoco>
"""


def _check_offsets(expected: tuple[int, ...]) -> str:
    """"" if ``expected`` (the kernel's model and data offsets) match the bindings' arrays and
    ``nuser_geom`` in a small model, else what disagrees."""
    from mms_twin.plant._narrow_kernel import LAYOUT_NAMES

    def arrays(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[int, int, np.ndarray]]:
        m, d = model._address, data._address
        return [(1, m, model.geom_bodyid), (2, m, model.geom_user), (3, d, data.xpos), (4, d, data.xmat)]

    return _collision_slot.check_offsets(expected, LAYOUT_NAMES, _CHECK_XML, arrays, "the narrow phase's")


_KERNEL = "mms_twin.plant._narrow_kernel"
_hook = _collision_slot.CollisionSlot(
    pair="mesh : mesh", name="narrow phase", source="narrow.py", slot=lambda: _slot(),
    original=lambda: _mjc_convex(), compiled=lambda cache: _compiled(cache),
    check=lambda expected: _check_offsets(expected), kernel=_KERNEL,
)  # fmt: skip


def install() -> str:
    """Install the exact tooth-pair narrow phase in ``mjCOLLISIONFUNC[mesh][mesh]`` (once per
    process; idempotent; plant/_collision_slot.py).

    Returns "" when it is installed, else why not: the library or its table not found, the slot
    holding a function other than MuJoCo's ``mjc_Convex`` (it is kept), or the compiled function
    failing its check. Safe from any thread; other models' physics is unchanged either way.
    """
    return _hook.install()


def installed() -> bool:
    """Whether ``mjCOLLISIONFUNC[mesh][mesh]`` is the exact narrow phase now."""
    return _hook.installed()


def uninstall() -> None:
    """Put MuJoCo's ``mjc_Convex`` back in the slot if the exact narrow phase is there."""
    _hook.uninstall()
