"""The compiled half of :mod:`mms_twin.plant.pretest`: MuJoCo's ``mjcb_contactfilter`` as a
numba function of the raw ``mjModel*``/``mjData*`` (compiled to a C callback by
``pretest.install``; imports numba, so only a twin's construction imports it).

The struct offsets are module constants, compiled in: numba caches the callback, and a cache
made under another MuJoCo would carry that MuJoCo's offsets (or one made before an edit of
pretest.py's constants, a file numba does not watch for this one), so ``install`` asks the
compiled callback for them (``g1 = -1``) and, when they differ, drops that cache entry and
compiles it again.
"""

from __future__ import annotations

import math

import mujoco
from numba import njit

from mms_twin.plant._capi import load_f64, load_i32, load_ptr, struct_layout
from mms_twin.plant.pretest import HEADER, MAGIC, TILT

LAYOUT_NAMES = ("nuser_geom", "geom_contype", "geom_conaffinity", "geom_bodyid", "geom_margin",
                 "geom_user", "opt.enableflags", "opt.o_margin", "xpos", "xmat")  # fmt: skip
"""The fields the callback reads: mjModel's (the first eight; ``opt.``: in its mjOption) and
mjData's."""
OVERRIDE = int(mujoco.mjtEnableBit.mjENBL_OVERRIDE)
"""``opt.enableflags`` bit of MuJoCo's contact override: its ``o_margin`` is then every pair's
margin."""


def constants() -> tuple[int, ...]:
    """:data:`HEADER`, MAGIC − 2**40, TILT·1e15 and :data:`OVERRIDE` as integers, as
    :func:`pretest` reports them."""
    return HEADER, int(MAGIC - 1099511627776.0), int(round(TILT * 1e15)), OVERRIDE


def offsets() -> tuple[int, ...]:
    """Byte offsets of :data:`LAYOUT_NAMES` in this MuJoCo's mjModel (first eight) and mjData."""
    model, option, data = struct_layout("mjModel"), struct_layout("mjOption"), struct_layout("mjData")
    return (tuple(model[n] for n in LAYOUT_NAMES[:6])
            + tuple(model["opt"] + option[n.removeprefix("opt.")] for n in LAYOUT_NAMES[6:8])
            + tuple(data[n] for n in LAYOUT_NAMES[8:]))  # fmt: skip


(_M_NUSER_GEOM, _M_CONTYPE, _M_CONAFFINITY, _M_BODYID, _M_MARGIN, _M_USER, _M_ENABLEFLAGS, _M_O_MARGIN,
 _D_XPOS, _D_XMAT) = offsets()  # fmt: skip


@njit(cache=True, inline="always")
def polygons_apart(row1, mat1, pos1, row2, mat2, pos2, limit):  # type: ignore[no-untyped-def]
    """Whether two pre-test polygons (rows at ``row1``/``row2``: MAGIC, K, K × (x, y, nx, ny, c)),
    placed by their bodies' rotations (``mat``) and positions (``pos``), are further apart than
    ``limit`` along an edge normal of either: the separating-axis test of the module docstring
    (also the gear proxies' filter, plant/_proxy_kernel.py)."""
    k1, k2 = int(load_f64(row1 + 8)), int(load_f64(row2 + 8))
    for side in range(2):
        if side == 0:
            row, mat, pos, k, other, omat, opos, ok = row1, mat1, pos1, k1, row2, mat2, pos2, k2
        else:
            row, mat, pos, k, other, omat, opos, ok = row2, mat2, pos2, k2, row1, mat1, pos1, k1
        r0, r1 = load_f64(mat), load_f64(mat + 8)
        r3, r4 = load_f64(mat + 24), load_f64(mat + 32)
        o0, o1 = load_f64(omat), load_f64(omat + 8)
        o3, o4 = load_f64(omat + 24), load_f64(omat + 32)
        px, py = load_f64(pos), load_f64(pos + 8)
        qx, qy = load_f64(opos), load_f64(opos + 8)
        for e in range(k):
            at = row + 8 * (HEADER + 5 * e)
            ex, ey = load_f64(at + 16), load_f64(at + 24)
            nx, ny = r0 * ex + r1 * ey, r3 * ex + r4 * ey  # the edge normal in the world
            # the other polygon's vertices v_j in the world are q + O v_j: n·(q + O v_j)
            # = n·q + (Oᵀn)·v_j, so project its body-frame vertices on Oᵀn
            mx, my = o0 * nx + o3 * ny, o1 * nx + o4 * ny
            lowest = math.inf
            for j in range(ok):
                vat = other + 8 * (HEADER + 5 * j)
                lowest = min(lowest, mx * load_f64(vat) + my * load_f64(vat + 8))
            if nx * qx + ny * qy + lowest - (load_f64(at + 32) + nx * px + ny * py) > limit:
                return True
    return False


def pretest(m, d, g1, g2):  # type: ignore[no-untyped-def]
    """``mjcb_contactfilter(m, d, g1, g2)``: 1 drops the pair (plant/pretest.py). ``g1 = -1``
    returns the compiled-in value number ``g2`` of :func:`offsets` + :func:`constants` instead
    (:func:`mms_twin.plant.pretest.install` checks them)."""
    if g1 < 0:
        # what was compiled in: the offsets, then the row layout and tolerances (constants()),
        # which live in pretest.py, a file numba's cache of this one does not watch
        compiled_in = (_M_NUSER_GEOM, _M_CONTYPE, _M_CONAFFINITY, _M_BODYID, _M_MARGIN, _M_USER, _M_ENABLEFLAGS,
                       _M_O_MARGIN, _D_XPOS, _D_XMAT, HEADER, int(MAGIC - 1099511627776.0),
                       int(round(TILT * 1e15)), OVERRIDE)  # fmt: skip
        return compiled_in[g2] if 0 <= g2 < len(compiled_in) else -1
    contype, conaffinity = load_ptr(m + _M_CONTYPE), load_ptr(m + _M_CONAFFINITY)
    if not ((load_i32(contype + 4 * g1) & load_i32(conaffinity + 4 * g2))
            or (load_i32(contype + 4 * g2) & load_i32(conaffinity + 4 * g1))):  # fmt: skip
        return 1
    n_user = load_ptr(m + _M_NUSER_GEOM)  # mjtSize
    if n_user < HEADER + 15:
        return 0
    user = load_ptr(m + _M_USER)
    row1, row2 = user + 8 * n_user * g1, user + 8 * n_user * g2
    if load_f64(row1) != MAGIC or load_f64(row2) != MAGIC:
        return 0
    k1, k2 = int(load_f64(row1 + 8)), int(load_f64(row2 + 8))
    most = (n_user - HEADER) // 5
    if k1 < 3 or k2 < 3 or k1 > most or k2 > most:
        return 0
    bodyid = load_ptr(m + _M_BODYID)
    b1, b2 = load_i32(bodyid + 4 * g1), load_i32(bodyid + 4 * g2)
    xmat, xpos = load_ptr(d + _D_XMAT), load_ptr(d + _D_XPOS)
    mat1, mat2 = xmat + 72 * b1, xmat + 72 * b2
    for mat in (mat1, mat2):
        # the body's z axis along the world's (the off-axis terms of its rotation below TILT:
        # a tooth's projection then moves by < 1e-13 m); tilted, its projection is not the polygon
        if (abs(load_f64(mat + 16)) > TILT or abs(load_f64(mat + 40)) > TILT
                or abs(load_f64(mat + 48)) > TILT or abs(load_f64(mat + 56)) > TILT):  # fmt: skip
            return 0
    # MuJoCo makes a contact below the pair's margin: the larger geom margin, or the override's
    if load_i32(m + _M_ENABLEFLAGS) & OVERRIDE:
        limit = load_f64(m + _M_O_MARGIN)
    else:
        margin_ptr = load_ptr(m + _M_MARGIN)
        limit = max(load_f64(margin_ptr + 8 * g1), load_f64(margin_ptr + 8 * g2))
    return 1 if polygons_apart(row1, mat1, xpos + 24 * b1, row2, mat2, xpos + 24 * b2, limit) else 0
