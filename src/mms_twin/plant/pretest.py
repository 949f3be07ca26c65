"""A tooth-pair pre-test before MuJoCo's narrow phase: pairs of teeth proven apart skip GJK.

MuJoCo passes every geom pair that survives its broad and mid phase to narrow-phase collision
(GJK on the two tooth hulls, ~8 k instructions a pair). In the gear train about 29 pairs a step
get there and about 7 touch: the rest are teeth entering or leaving a mesh, their boxes
overlapping, ~0.5 mm apart or more (docs/plant.md, "Speed levers"). MuJoCo asks
``mjcb_contactfilter(m, d, g1, g2)`` about each candidate first, in place of its contype /
conaffinity rule. :func:`install` puts a compiled callback there
(``_pretest_kernel.pretest``), which

1. keeps MuJoCo's rule: a pair is dropped when neither ``contype1 & conaffinity2`` nor
   ``contype2 & conaffinity1`` is set (``filterBitmask``, the only thing the callback replaces);
2. for two geoms that carry a pre-test polygon (``geom_user`` row starting with :data:`MAGIC`,
   written by :func:`write_polygons`; none in any other model) on bodies whose z axis is the
   world's (off-axis terms of ``xmat`` below :data:`TILT`, true of a gear turning on its
   hinge), drops the pair when a separating axis of the two polygons shows them further apart
   than the pair's margin (the larger geom margin, or MuJoCo's override ``o_margin`` when the
   override is on).

Each polygon encloses its tooth's convex hull projected along the body's z axis: the supporting
lines of hull edges no more than :data:`MAX_TURN` apart in direction, so every hull vertex lies
inside it (:func:`superset_polygon`). A tooth turning about z projects to that polygon moved
rigidly, so two polygons apart mean two hulls apart by at least as much (2D separating axis
theorem: convex polygons are disjoint exactly when the other lies wholly beyond an edge of one),
and MuJoCo would make a contact only below the margin. A dropped pair therefore makes no
contact; the contacts, their order and every step's bits are those without the pre-test
(``tests/test_pretest.py`` steps both and compares).

The callback is process-global (MuJoCo has one ``mjcb_contactfilter``): other models stepped in
the process go through rule 1 alone, which is what MuJoCo does without it. It is not installed
over a callback someone else installed. Its struct offsets are compiled in and cached by numba,
so :func:`install` checks them against the bindings, asks the compiled code for the ones it
holds (``g1 = -1``) and compiles it again if this MuJoCo lays its structs out otherwise.
"""

from __future__ import annotations

import ctypes
import functools
import math
import threading
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

__all__ = [
    "HEADER", "MAGIC", "MAX_TURN", "MAX_VERTICES", "USER_SIZE", "candidate_pairs", "drops", "install", "installed",
    "polygon_rows", "separation", "superset_polygon", "uninstall", "write_polygons",
]

MAGIC = 1099511628935.5
"""First value of a ``geom_user`` row that holds a pre-test polygon (2**40 + 1159.5: exact in
float64, not a value a user's own row is likely to start with)."""
MAX_VERTICES = 16
"""Most polygon vertices (the default teeth need 11)."""
HEADER = 2
"""``geom_user`` row: MAGIC, the vertex count K, then K × (x, y, nx, ny, c): vertex k and its
edge k → k+1's outward unit normal and offset (n·x ≤ c inside), in the body frame, m."""
USER_SIZE = HEADER + 5 * MAX_VERTICES
"""``nuser_geom`` a model needs for the pre-test (82)."""
MAX_TURN = math.radians(12.0)
"""Largest direction change between two kept hull edges (~0.1 µm of flank bulge here; a
coarser polygon culls fewer pairs, a finer one costs more per pair: 12° culled the most per
µs in tools/tooth_pair_pretest.py)."""
TILT = 1e-12
"""Largest off-axis term (xmat[2], [5], [6], [7]) of a body the pre-test treats as turning about
the world's z axis: quaternion rounding leaves ~1e-16 on a gear turning on its hinge."""
SLACK = 1e-9
"""m beyond the margin a separation must reach before a pair is dropped: the hull vertices are
on the polygon's edges, so rounding must not cull a touching pair."""


# ------------------------------------------------------------------ polygons


def _hull(points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Convex hull of 2D ``points``, counter-clockwise (monotone chain), no collinear vertices."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) < 3:
        raise ValueError("a pre-test polygon needs at least 3 distinct points")

    def chain(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:  # fmt: skip
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(pts), chain(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def superset_polygon(points: npt.ArrayLike, max_turn: float = MAX_TURN) -> npt.NDArray[np.float64]:
    """A convex polygon (K, 2), counter-clockwise, that contains every one of ``points`` (N, 2):
    the supporting lines of hull edges chosen so that consecutive kept edges turn by at most
    ``max_turn`` rad (an edge turning more from the last kept one is kept itself), intersected
    in order. K ≤ :data:`MAX_VERTICES` or ValueError."""
    hull = _hull(np.asarray(points, dtype=np.float64))
    edges = np.roll(hull, -1, axis=0) - hull
    direction = np.unwrap(np.arctan2(edges[:, 1], edges[:, 0]))
    keep = [0]
    for i in range(1, len(hull)):
        if direction[i] - direction[keep[-1]] > max_turn:
            if i - 1 != keep[-1]:
                keep.append(i - 1)
            if direction[i] - direction[keep[-1]] > max_turn:
                keep.append(i)
    if len(keep) < 3:
        raise ValueError("a pre-test polygon needs at least 3 edges")
    vertices = []
    for a, b in zip(keep, keep[1:] + keep[:1], strict=True):
        # line a: hull[a] + s·edges[a]; line b: hull[b] + t·edges[b]
        s, _ = np.linalg.solve(np.column_stack([edges[a], -edges[b]]), hull[b] - hull[a])
        vertices.append(hull[a] + s * edges[a])
    polygon = np.array(vertices)
    if len(polygon) > MAX_VERTICES:
        raise ValueError(f"pre-test polygon of {len(polygon)} vertices, room for {MAX_VERTICES}")
    return polygon


def polygon_rows(polygon: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The ``geom_user`` row (:data:`USER_SIZE`,) of a counter-clockwise convex ``polygon``."""
    k = len(polygon)
    edges = np.roll(polygon, -1, axis=0) - polygon
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.einsum("ij,ij->i", normals, polygon) + SLACK  # every hull vertex strictly inside
    row = np.zeros(USER_SIZE)
    row[0], row[1] = MAGIC, k
    row[HEADER : HEADER + 5 * k] = np.column_stack([polygon, normals, offsets]).ravel()
    return row


def write_polygons(model: mujoco.MjModel, geoms: npt.ArrayLike) -> None:
    """Write the pre-test polygon of each mesh geom in ``geoms`` into ``model.geom_user``: its
    hull (``mesh_vert`` placed by ``geom_pos``/``geom_quat``) projected on its body's xy plane.
    Needs ``nuser_geom`` ≥ :data:`USER_SIZE`; the polygon follows the mesh, so a model whose
    meshes are edited must be written again.

    The polygon is computed once per mesh; a geom placed as the mesh's first one turned about z
    (every tooth of a gear) gets that polygon moved rigidly (the same lines, hence a superset of
    its own hull), any other placement its own.
    """
    if model.nuser_geom < USER_SIZE:
        raise ValueError(f"nuser_geom is {model.nuser_geom}; the pre-test needs {USER_SIZE}")
    first: dict[int, tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]] = {}
    for g in np.asarray(geoms, dtype=np.intp):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            raise ValueError(f"geom {g} is not a mesh")
        mesh = int(model.geom_dataid[g])
        rotation = np.empty(9)
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        rotation = rotation.reshape(3, 3)
        known = first.get(mesh)
        if known is not None:
            r0, p0, polygon0 = known
            turn = rotation @ r0.T  # from the first geom's placement to this one's
            if max(abs(turn[0, 2]), abs(turn[1, 2]), abs(turn[2, 0]), abs(turn[2, 1])) < 1e-12:
                shift = model.geom_pos[g][:2] - turn[:2, :2] @ p0[:2]
                model.geom_user[g, :USER_SIZE] = polygon_rows(polygon0 @ turn[:2, :2].T + shift)
                continue
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        body = model.mesh_vert[start : start + count] @ rotation.T + model.geom_pos[g]
        polygon = superset_polygon(body[:, :2])
        first.setdefault(mesh, (rotation, model.geom_pos[g].copy(), polygon))
        model.geom_user[g, :USER_SIZE] = polygon_rows(polygon)


def separation(row_a: npt.ArrayLike, pose_a: npt.ArrayLike, row_b: npt.ArrayLike, pose_b: npt.ArrayLike) -> float:
    """The largest separation, m, of two pre-test polygons (``geom_user`` rows) over their edge
    normals, each polygon placed by ``pose`` = (x, y, xmat[0], xmat[1], xmat[3], xmat[4]) of its
    body: > 0 when they are apart (what the compiled filter compares with the margin, for bodies
    turning about z; a plain-numpy reference for the tests)."""
    best = -math.inf
    for row, pose, other_row, other_pose in ((row_a, pose_a, row_b, pose_b), (row_b, pose_b, row_a, pose_a)):
        row, other_row = np.asarray(row, dtype=float), np.asarray(other_row, dtype=float)
        k, k_other = int(row[1]), int(other_row[1])
        edge = row[HEADER : HEADER + 5 * k].reshape(k, 5)
        verts = other_row[HEADER : HEADER + 5 * k_other].reshape(k_other, 5)[:, :2]
        (x, y, r0, r1, r3, r4), (ox, oy, o0, o1, o3, o4) = pose, other_pose
        world_other = np.column_stack([ox + o0 * verts[:, 0] + o1 * verts[:, 1], oy + o3 * verts[:, 0] + o4 * verts[:, 1]])
        normals = np.column_stack([r0 * edge[:, 2] + r1 * edge[:, 3], r3 * edge[:, 2] + r4 * edge[:, 3]])
        offsets = edge[:, 4] + normals @ np.array([x, y])
        best = max(best, float(np.max(np.min(normals @ world_other.T, axis=1) - offsets)))
    return best


def drops(model: mujoco.MjModel, data: mujoco.MjData, g1: int, g2: int) -> bool:
    """Whether the pre-test drops the pair (g1, g2) at ``data``'s state: the compiled rule
    (module docstring) in plain numpy, through :func:`separation` (a reference for the tests
    and tools/tooth_pair_pretest.py)."""
    contype, conaffinity = model.geom_contype, model.geom_conaffinity
    if not ((contype[g1] & conaffinity[g2]) or (contype[g2] & conaffinity[g1])):
        return True
    if model.nuser_geom < HEADER + 15 or model.geom_user[g1, 0] != MAGIC or model.geom_user[g2, 0] != MAGIC:
        return False
    bodies = model.geom_bodyid[g1], model.geom_bodyid[g2]
    if any(np.max(np.abs(data.xmat[b][[2, 5, 6, 7]])) > TILT for b in bodies):
        return False
    if model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_OVERRIDE:
        margin = model.opt.o_margin
    else:
        margin = max(model.geom_margin[g1], model.geom_margin[g2])
    poses = [(data.xpos[b, 0], data.xpos[b, 1], *data.xmat[b][[0, 1, 3, 4]]) for b in bodies]
    return separation(model.geom_user[g1], poses[0], model.geom_user[g2], poses[1]) > margin


def candidate_pairs(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[int, int]]:
    """The geom pairs MuJoCo's broad and mid phase hand to the contact filter at ``data``'s
    state (a diagnostic: ``mj_collision`` with a Python filter that records them and applies
    MuJoCo's own bitmask rule; the filter installed before is put back). ``data``'s contacts are
    then those of its current positions."""
    pairs: list[tuple[int, int]] = []
    contype, conaffinity = model.geom_contype, model.geom_conaffinity

    def record(m: Any, d: Any, g1: int, g2: int) -> int:
        pairs.append((g1, g2))
        return 0 if (contype[g1] & conaffinity[g2]) or (contype[g2] & conaffinity[g1]) else 1

    # The bindings know only the Python filters they set; the pre-test is set in C, so the C
    # slot itself is put back.
    slot = _slot()
    previous, previous_raw = mujoco.get_mjcb_contactfilter(), slot.value
    mujoco.set_mjcb_contactfilter(record)
    try:
        mujoco.mj_collision(model, data)
    finally:
        mujoco.set_mjcb_contactfilter(previous)
        if previous is None:
            slot.value = previous_raw
    return pairs


@functools.lru_cache(maxsize=1)
def _slot() -> ctypes.c_void_p:
    """MuJoCo's ``mjcb_contactfilter``, in the library the bindings loaded (found once: every
    twin's construction asks whether the pre-test is still installed)."""
    from mms_twin.plant import _capi

    return ctypes.c_void_p.in_dll(_capi._library(), "mjcb_contactfilter")


# ------------------------------------------------------------------ the callback

_lock = threading.Lock()
_callback: Any = None
_reason = "not installed"


def _compiled(cache: bool) -> Any:
    """The numba ``cfunc`` of ``_pretest_kernel.pretest`` (from numba's cache if ``cache``)."""
    from mms_twin._jit import numba_module

    numba = numba_module()
    from mms_twin.plant import _pretest_kernel as kernel

    signature = numba.types.int32(numba.types.intp, numba.types.intp, numba.types.int32, numba.types.int32)
    return numba.cfunc(signature, nopython=True, cache=cache)(kernel.pretest)


_CHECK_XML = """
<mujoco>
  <option o_margin="0.0123"><flag override="enable"/></option>
  <size nuser_geom="3"/>
  <worldbody>
    <body pos="0 0 0.1"><joint type="hinge" axis="0 0 1"/><geom size="0.05" user="1 2 3" margin="0.001"/></body>
  </worldbody>
</mujoco>
"""


def _check_offsets(expected: tuple[int, ...]) -> str:
    """"" if ``expected`` (:data:`~mms_twin.plant._pretest_kernel.LAYOUT_NAMES`' offsets) match
    what the bindings hold in a small model and its data: each pointer field against its
    array's address, ``nuser_geom`` against its value; else what disagrees."""
    model = mujoco.MjModel.from_xml_string(_CHECK_XML)
    data = mujoco.MjData(model)
    from mms_twin.plant._pretest_kernel import LAYOUT_NAMES

    m, d = model._address, data._address
    scalars = (
        (0, ctypes.c_int64.from_address(m + expected[0]).value, model.nuser_geom),
        (6, ctypes.c_int.from_address(m + expected[6]).value, model.opt.enableflags),
        (7, ctypes.c_double.from_address(m + expected[7]).value, model.opt.o_margin),
    )
    for i, seen, held in scalars:
        if seen != held:
            return f"the pre-test's {LAYOUT_NAMES[i]} offset disagrees with the bindings"
    arrays = ((1, m, model.geom_contype), (2, m, model.geom_conaffinity), (3, m, model.geom_bodyid),
              (4, m, model.geom_margin), (5, m, model.geom_user), (8, d, data.xpos), (9, d, data.xmat))  # fmt: skip
    for i, base, array in arrays:
        if ctypes.c_void_p.from_address(base + expected[i]).value != array.ctypes.data:
            return f"the pre-test's {LAYOUT_NAMES[i]} offset disagrees with the bindings"
    return ""


def install() -> str:
    """Install the pre-test (``_pretest_kernel.pretest``) as MuJoCo's ``mjcb_contactfilter``
    (once per process; idempotent).

    Returns "" when it is installed, else why not: the MuJoCo library not found, another
    contact filter already installed (it is kept), or the compiled pre-test failing its check.
    Safe to call from any thread; the physics of every model is unchanged either way.
    """
    global _callback, _reason
    with _lock:
        if _callback is not None:
            return _reason if not installed() else ""
        try:
            slot = _slot()
        except (OSError, ValueError) as err:
            _reason = f"MuJoCo's mjcb_contactfilter not found ({err})"
            return _reason
        if slot.value:
            _reason = "another mjcb_contactfilter is installed; it is kept"
            return _reason
        from mms_twin._jit import checked_cfunc
        from mms_twin.plant._pretest_kernel import constants, offsets

        problem = _check_offsets(offsets())
        if problem:
            _reason = problem
            return _reason
        expected = offsets() + constants()
        try:
            def reported(cb: Any) -> tuple[int, ...]:
                return tuple(cb.ctypes(0, 0, -1, i) for i in range(len(expected)))

            callback = checked_cfunc(_compiled, reported, expected)  # a stale cache entry compiled again
            if callback is None:
                _reason = "the compiled pre-test disagrees with mujoco.introspect's layout or pretest.py"
                return _reason
        except Exception as err:  # noqa: BLE001 - without it the physics is the same, only slower
            _reason = f"the pre-test did not compile ({type(err).__name__}: {err})"
            return _reason
        _callback = callback  # kept alive: MuJoCo holds only its address
        slot.value = callback.address
        _reason = ""
        return ""


def installed() -> bool:
    """Whether MuJoCo's ``mjcb_contactfilter`` is the pre-test now (someone may have replaced it)."""
    if _callback is None:
        return False
    return _slot().value == _callback.address


def uninstall() -> None:
    """Put MuJoCo's own rule back (``mjcb_contactfilter = NULL``) if the pre-test is installed."""
    global _callback, _reason
    with _lock:
        if installed():
            _slot().value = None
        _callback, _reason = None, "not installed"
