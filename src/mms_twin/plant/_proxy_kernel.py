"""The compiled half of :mod:`mms_twin.plant.proxy`: a gear against a gear, as the tooth pairs
near their line of centres, as an ``mjfCollision`` of the raw ``mjModel*``/``mjData*``/
``mjPreContact*`` (compiled to a C function by ``proxy.install``; imports numba, so only a
twin's construction imports it).

For each pair of gear proxies MuJoCo passes it, the function finds the tooth pairs that can
touch (each gear's teeth within its window, a few pitches either side of the line of
centres, then each tooth's bounding circle against the other gear's reach, then the two
teeth's circles, then the pre-test's polygons, ``_pretest_kernel.polygons_apart``) and writes
the contact of each penetrating pair by the exact narrow phase's own function
(``_narrow_kernel.exact_contact``), in ascending (tooth of geom 1, tooth of geom 2) order: the
order MuJoCo leaves a body pair's tooth contacts in when every tooth is a geom. Pairs of other
geoms go to MuJoCo's own ``mjc_BoxBox`` through :data:`FALLBACK_SYMBOL`.

Struct offsets, the row layout and a checksum of the callees' files (:func:`callees_stamp`)
are module constants, compiled in and cached by numba, so ``install`` asks the compiled
function for them (``g1 = -1``) as the other hooks do.
"""

from __future__ import annotations

import math
import zlib

from numba import njit

from mms_twin.plant import _capi, _narrow_kernel, _pretest_kernel
from mms_twin.plant._capi import collision_call, load_f64, load_i32, load_ptr, struct_layout
from mms_twin.plant._narrow_kernel import exact_contact
from mms_twin.plant._pretest_kernel import polygons_apart
from mms_twin.plant.proxy import (
    CIRCLE, EXACT_AT, MAX_CONTACTS, PRETEST_AT, PROXY_MAGIC, PROXY_SIZE, TILT, TOOTH_SIZE,
)

FALLBACK_SYMBOL = "mms_twin_mjc_boxbox_fallback"
"""The C symbol the kernel calls for pairs it leaves to MuJoCo (bound to ``mjc_BoxBox``)."""

LAYOUT_NAMES = ("nuser_geom", "geom_bodyid", "geom_user", "numeric_adr", "numeric_data", "xpos", "xmat",
                "sizeof(mjPreContact)")  # fmt: skip
"""What the kernel reads: mjModel's fields (the first five), mjData's, and the stride of the
contacts it writes (their fields are ``_narrow_kernel.exact_contact``'s)."""


def offsets() -> tuple[int, ...]:
    """Byte offsets of :data:`LAYOUT_NAMES` in this MuJoCo's structs, the last sizeof(mjPreContact)."""
    model, data, pre = struct_layout("mjModel"), struct_layout("mjData"), struct_layout("mjPreContact")
    return tuple(model[n] for n in LAYOUT_NAMES[:5]) + tuple(data[n] for n in LAYOUT_NAMES[5:7]) + (pre["__size__"],)


def callees_stamp() -> int:
    """A checksum of the files whose compiled code this kernel calls (the exact contact, the
    pre-test's polygons, the struct intrinsics): numba's cache of a C function watches only its
    own file, so the compiled function reports the checksum it was compiled with and ``install``
    compiles it again after an edit of any of them."""
    total = 0
    for module in (_narrow_kernel, _pretest_kernel, _capi):
        with open(module.__file__, "rb") as source:
            total = zlib.crc32(source.read(), total)
    return total & 0x7FFFFFFF  # reported through an int32


def constants() -> tuple[int, ...]:
    """The row layout and tolerances as integers, then :func:`callees_stamp`, as :func:`collide`
    reports them."""
    return (PROXY_SIZE, TOOTH_SIZE, CIRCLE, PRETEST_AT, EXACT_AT, MAX_CONTACTS,
            int(PROXY_MAGIC - 1099511627776.0), int(round(TILT * 1e15)), callees_stamp())  # fmt: skip


_CALLEES = callees_stamp()


(_M_NUSER_GEOM, _M_BODYID, _M_USER, _M_NUMERIC_ADR, _M_NUMERIC_DATA, _D_XPOS, _D_XMAT, _P_SIZE) = offsets()


_fallback = collision_call(FALLBACK_SYMBOL)
"""``mjc_BoxBox(m, d, con, g1, g2, margin)`` through :data:`FALLBACK_SYMBOL`."""


@njit(cache=True, inline="always")
def _window(row, mat, pos, opos):  # type: ignore[no-untyped-def]
    """The first tooth (raw index, may be < 0) of the teeth of the gear of proxy row ``row`` that
    face the centre ``opos``: (lo, count, n_teeth), teeth lo … lo + count - 1 modulo n_teeth."""
    n = int(load_f64(row + 16))
    pitch, first, half = load_f64(row + 24), load_f64(row + 32), int(load_f64(row + 40))
    toward = math.atan2(load_f64(opos + 8) - load_f64(pos + 8), load_f64(opos) - load_f64(pos))
    turned = math.atan2(load_f64(mat + 24), load_f64(mat))  # the body's rotation about z
    centre = int(math.floor((toward - turned - first) / pitch + 0.5)) % n
    return centre - half, 2 * half + 1, n


@njit(cache=True, inline="always")
def _sorted_tooth(lo, count, n, i):  # type: ignore[no-untyped-def]
    """Tooth ``i`` (0 … count-1) of the window lo … lo+count-1 modulo n, in ascending tooth order."""
    if lo < 0:
        shift = -lo
    elif lo + count > n:
        shift = count - (lo + count - n)
    else:
        shift = 0
    return (lo + (i + shift) % count) % n


def collide(m, d, con, g1, g2, margin):  # type: ignore[no-untyped-def]
    """``mjfCollision`` for box : box (plant/proxy.py): writes at most :data:`MAX_CONTACTS`
    contacts to ``con`` and returns how many. ``g1 = -1`` returns the compiled-in value number
    ``g2`` of :func:`offsets` + :func:`constants` instead."""
    if g1 < 0:
        compiled_in = (_M_NUSER_GEOM, _M_BODYID, _M_USER, _M_NUMERIC_ADR, _M_NUMERIC_DATA, _D_XPOS,
                       _D_XMAT, _P_SIZE, PROXY_SIZE, TOOTH_SIZE, CIRCLE,
                       PRETEST_AT, EXACT_AT, MAX_CONTACTS, int(PROXY_MAGIC - 1099511627776.0),
                       int(round(TILT * 1e15)), _CALLEES)  # fmt: skip
        return compiled_in[g2] if 0 <= g2 < len(compiled_in) else -1
    n_user = load_ptr(m + _M_NUSER_GEOM)  # mjtSize
    if n_user < PROXY_SIZE:
        return _fallback(m, d, con, g1, g2, margin)
    user = load_ptr(m + _M_USER)
    row1, row2 = user + 8 * n_user * g1, user + 8 * n_user * g2
    if load_f64(row1) != PROXY_MAGIC or load_f64(row2) != PROXY_MAGIC:
        return _fallback(m, d, con, g1, g2, margin)
    bodyid = load_ptr(m + _M_BODYID)
    b1, b2 = load_i32(bodyid + 4 * g1), load_i32(bodyid + 4 * g2)
    xmat, xpos = load_ptr(d + _D_XMAT), load_ptr(d + _D_XPOS)
    mat1, mat2 = xmat + 72 * b1, xmat + 72 * b2
    pos1, pos2 = xpos + 24 * b1, xpos + 24 * b2
    for mat in (mat1, mat2):
        # a gear off its hinge's axis is not its polygons swept along z: no contact (a proxy
        # model is built only for gears on hinges about z, plant/proxy.py)
        if (abs(load_f64(mat + 16)) > TILT or abs(load_f64(mat + 40)) > TILT
                or abs(load_f64(mat + 48)) > TILT or abs(load_f64(mat + 56)) > TILT):  # fmt: skip
            return 0
    adr, data = load_ptr(m + _M_NUMERIC_ADR), load_ptr(m + _M_NUMERIC_DATA)
    teeth1 = data + 8 * load_i32(adr + 4 * int(load_f64(row1 + 8)))
    teeth2 = data + 8 * load_i32(adr + 4 * int(load_f64(row2 + 8)))
    reach1, reach2 = load_f64(row1 + 48), load_f64(row2 + 48)  # circles holding each gear's teeth
    # ``margin`` is the pair's as MuJoCo gives it (the larger geom margin, or the override's):
    # the filters below keep every pair within it; a contact is written only below zero
    # distance, as the proxy model is made only without a margin (plant/proxy.py)
    lo1, count1, n1 = _window(row1, mat1, pos1, pos2)
    lo2, count2, n2 = _window(row2, mat2, pos2, pos1)
    r0, r1, r3, r4 = load_f64(mat1), load_f64(mat1 + 8), load_f64(mat1 + 24), load_f64(mat1 + 32)
    o0, o1, o3, o4 = load_f64(mat2), load_f64(mat2 + 8), load_f64(mat2 + 24), load_f64(mat2 + 32)
    p1x, p1y, p2x, p2y = load_f64(pos1), load_f64(pos1 + 8), load_f64(pos2), load_f64(pos2 + 8)
    # gear 2's teeth that reach into gear 1's tip circle: a bit each, in window order
    near2 = 0
    for i in range(count2):
        t2 = teeth2 + 8 * TOOTH_SIZE * _sorted_tooth(lo2, count2, n2, i)
        cx, cy, rad = load_f64(t2), load_f64(t2 + 8), load_f64(t2 + 16)
        wx, wy = p2x + o0 * cx + o1 * cy - p1x, p2y + o3 * cx + o4 * cy - p1y
        if wx * wx + wy * wy < (reach1 + rad) * (reach1 + rad):
            near2 |= 1 << i
    written = 0
    for i1 in range(count1):
        t1 = teeth1 + 8 * TOOTH_SIZE * _sorted_tooth(lo1, count1, n1, i1)
        cx, cy, rad1 = load_f64(t1), load_f64(t1 + 8), load_f64(t1 + 16)
        w1x, w1y = p1x + r0 * cx + r1 * cy, p1y + r3 * cx + r4 * cy
        if (w1x - p2x) * (w1x - p2x) + (w1y - p2y) * (w1y - p2y) >= (reach2 + rad1) * (reach2 + rad1):
            continue
        for i2 in range(count2):
            if not near2 & (1 << i2):
                continue
            t2 = teeth2 + 8 * TOOTH_SIZE * _sorted_tooth(lo2, count2, n2, i2)
            cx, cy, rad2 = load_f64(t2), load_f64(t2 + 8), load_f64(t2 + 16)
            wx, wy = p2x + o0 * cx + o1 * cy - w1x, p2y + o3 * cx + o4 * cy - w1y
            if wx * wx + wy * wy >= (rad1 + rad2 + margin) * (rad1 + rad2 + margin):
                continue
            if polygons_apart(t1 + 8 * PRETEST_AT, mat1, pos1, t2 + 8 * PRETEST_AT, mat2, pos2, margin):
                continue
            if written == MAX_CONTACTS:
                return written  # MuJoCo has room for no more (mj_maxContact of two boxes)
            # 1 written; 0 apart; -1 (faces overlapping along z by less than the depth: no flank
            # contact, not in a gear train on parallel axes) no contact either
            if exact_contact(t1 + 8 * EXACT_AT, mat1, pos1, t2 + 8 * EXACT_AT, mat2, pos2,
                             con + _P_SIZE * written, 0.0) > 0:  # fmt: skip
                written += 1
    return written
