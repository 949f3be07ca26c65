"""The compiled half of :mod:`mms_twin.plant.narrow`: the tooth-pair contact as an
``mjfCollision`` of the raw ``mjModel*``/``mjData*``/``mjPreContact*`` (compiled to a C function
by ``narrow.install``; imports numba, so only a twin's construction imports it).

Struct offsets and the row layout are module constants, compiled in and cached by numba, so
``install`` asks the compiled function for them (``g1 = -1``) and compiles it again when they
differ, as the pre-test does. Geom pairs it does not handle go to MuJoCo's own ``mjc_Convex``
through the symbol :data:`FALLBACK_SYMBOL`, which ``install`` binds to that function's address
in this process before the kernel is compiled or loaded (a name, not an address, is what the
cached machine code holds).
"""

from __future__ import annotations

import math

from numba import njit

from mms_twin.plant._capi import collision_call, load_f64, load_i32, load_ptr, store_f64, struct_layout
from mms_twin.plant.narrow import EXACT, EXACT_HEADER, MAGIC, STRIDE, TILT

FALLBACK_SYMBOL = "mms_twin_mjc_convex_fallback"
"""The C symbol the kernel calls for pairs it leaves to MuJoCo (bound to ``mjc_Convex``)."""

LAYOUT_NAMES = ("nuser_geom", "geom_bodyid", "geom_user", "xpos", "xmat",
                "mjPreContact.dist", "mjPreContact.pos", "mjPreContact.normal", "mjPreContact.tangent")  # fmt: skip
"""The fields the kernel reads or writes: mjModel's (the first three), mjData's, mjPreContact's."""


def offsets() -> tuple[int, ...]:
    """Byte offsets of :data:`LAYOUT_NAMES` in this MuJoCo's structs."""
    model, data, pre = struct_layout("mjModel"), struct_layout("mjData"), struct_layout("mjPreContact")
    return (tuple(model[n] for n in LAYOUT_NAMES[:3]) + tuple(data[n] for n in LAYOUT_NAMES[3:5])
            + tuple(pre[n.removeprefix("mjPreContact.")] for n in LAYOUT_NAMES[5:]))  # fmt: skip


def constants() -> tuple[int, ...]:
    """The row layout and tolerance as integers (:data:`EXACT`, :data:`EXACT_HEADER`,
    :data:`STRIDE`, MAGIC − 2**40, TILT·1e15), as :func:`collide` reports them."""
    return EXACT, EXACT_HEADER, STRIDE, int(MAGIC - 1099511627776.0), int(round(TILT * 1e15))


(_M_NUSER_GEOM, _M_BODYID, _M_USER, _D_XPOS, _D_XMAT, _P_DIST, _P_POS, _P_NORMAL, _P_TANGENT) = offsets()


_fallback = collision_call(FALLBACK_SYMBOL)
"""``mjc_Convex(m, d, con, g1, g2, margin)`` through :data:`FALLBACK_SYMBOL`."""


@njit(cache=True, inline="always")
def exact_contact(poly1, mat1, pos1, poly2, mat2, pos2, con, margin):  # type: ignore[no-untyped-def]
    """The contact of two exact tooth polygons (narrow.py's part of a row: K, the faces' z range,
    K × (x, y, nx, ny, c)) placed by their bodies' rotations (``mat``) and positions (``pos``),
    written to the ``mjPreContact`` at ``con``: 1 when written, 0 when they do not penetrate
    (no margin), -1 for MuJoCo's narrow phase to decide (apart within a margin; faces
    overlapping along z by less than the depth). Steps 2 and 3 of narrow.py's docstring; the
    gear proxies write their contacts through it too (plant/_proxy_kernel.py)."""
    k1, k2 = int(load_f64(poly1)), int(load_f64(poly2))
    z_low = max(load_f64(pos1 + 16) + load_f64(poly1 + 8), load_f64(pos2 + 16) + load_f64(poly2 + 8))
    z_high = min(load_f64(pos1 + 16) + load_f64(poly1 + 16), load_f64(pos2 + 16) + load_f64(poly2 + 16))
    # Separating-axis theorem on the two convex polygons: the largest separation over the edge
    # normals of both is their distance when negative (the penetration depth), and an edge
    # with the other polygon wholly beyond it proves them apart. The other polygon's lowest
    # vertex along an edge normal moves forward round it as the normals turn (rotating
    # calipers), so each side costs ~3 (k1 + k2) dot products instead of k1·k2.
    best = -math.inf
    best_side, best_ex, best_ey, best_vx, best_vy = 0, 0.0, 0.0, 0.0, 0.0
    for side in range(2):
        if side == 0:
            poly, mat, pos, k, other, omat, opos, ok = poly1, mat1, pos1, k1, poly2, mat2, pos2, k2
        else:
            poly, mat, pos, k, other, omat, opos, ok = poly2, mat2, pos2, k2, poly1, mat1, pos1, k1
        r0, r1, r3, r4 = load_f64(mat), load_f64(mat + 8), load_f64(mat + 24), load_f64(mat + 32)
        o0, o1, o3, o4 = load_f64(omat), load_f64(omat + 8), load_f64(omat + 24), load_f64(omat + 32)
        dx, dy = load_f64(opos) - load_f64(pos), load_f64(opos + 8) - load_f64(pos + 8)
        # In this body's frame an edge's normal e and offset c; the other polygon's vertex b
        # (its body frame) is at Rᵀ(q - p) + RᵀO b, so its height over the edge's line is
        # (OᵀR e)·b + e·Rᵀ(q - p) - c: one 2x2 product per edge.
        m00, m01 = o0 * r0 + o3 * r3, o0 * r1 + o3 * r4
        m10, m11 = o1 * r0 + o4 * r3, o1 * r1 + o4 * r4
        tx, ty = r0 * dx + r3 * dy, r1 * dx + r4 * dy
        lowest_at = -1
        for e in range(k):
            at = poly + 8 * (EXACT_HEADER + STRIDE * e)
            ex, ey = load_f64(at + 16), load_f64(at + 24)
            mx, my = m00 * ex + m01 * ey, m10 * ex + m11 * ey
            if lowest_at < 0:
                lowest = math.inf
                for j in range(ok):
                    vat = other + 8 * (EXACT_HEADER + STRIDE * j)
                    value = mx * load_f64(vat) + my * load_f64(vat + 8)
                    if value < lowest:
                        lowest, lowest_at = value, j
            else:
                vat = other + 8 * (EXACT_HEADER + STRIDE * lowest_at)
                lowest = mx * load_f64(vat) + my * load_f64(vat + 8)
                while True:
                    ahead = lowest_at + 1 if lowest_at + 1 < ok else 0
                    vat = other + 8 * (EXACT_HEADER + STRIDE * ahead)
                    value = mx * load_f64(vat) + my * load_f64(vat + 8)
                    if value >= lowest:
                        break
                    lowest, lowest_at = value, ahead
            s = lowest + ex * tx + ey * ty - load_f64(at + 32)
            if s >= 0.0:
                # not penetrating: no contact without a margin (MuJoCo makes one only below
                # zero distance); with one, the distance is not the largest separation
                # (corners), so MuJoCo measures it
                return 0 if margin <= 0.0 else -1
            if s > best:
                vat = other + 8 * (EXACT_HEADER + STRIDE * lowest_at)
                vx, vy = load_f64(vat), load_f64(vat + 8)
                best, best_side = s, side
                best_ex, best_ey = r0 * ex + r1 * ey, r3 * ex + r4 * ey  # the normal in the world
                best_vx, best_vy = load_f64(opos) + o0 * vx + o1 * vy, load_f64(opos + 8) + o3 * vx + o4 * vy
    if z_high - z_low <= -best:
        # the faces overlap along z by less than the depth in the plane: not a flank contact
        return -1
    # The deepest vertex v of the other polygon lies -best inside this one's edge: the witness
    # points are v and v - best·n, the contact midway, its normal from geom 1 to geom 2.
    best_nx, best_ny = best_ex, best_ey
    if best_side == 1:
        best_nx, best_ny = -best_nx, -best_ny
        half = -0.5 * best
    else:
        half = 0.5 * best
    store_f64(con + _P_DIST, best)
    store_f64(con + _P_POS, best_vx - half * best_nx)
    store_f64(con + _P_POS + 8, best_vy - half * best_ny)
    store_f64(con + _P_POS + 16, 0.5 * (z_low + z_high))
    store_f64(con + _P_NORMAL, best_nx)
    store_f64(con + _P_NORMAL + 8, best_ny)
    store_f64(con + _P_NORMAL + 16, 0.0)
    store_f64(con + _P_TANGENT, 0.0)
    store_f64(con + _P_TANGENT + 8, 0.0)
    store_f64(con + _P_TANGENT + 16, 0.0)
    return 1


def collide(m, d, con, g1, g2, margin):  # type: ignore[no-untyped-def]
    """``mjfCollision`` for mesh : mesh (plant/narrow.py): writes at most one contact to ``con``
    and returns how many. ``g1 = -1`` returns the compiled-in value number ``g2`` of
    :func:`offsets` + :func:`constants` instead."""
    if g1 < 0:
        compiled_in = (_M_NUSER_GEOM, _M_BODYID, _M_USER, _D_XPOS, _D_XMAT, _P_DIST, _P_POS, _P_NORMAL,
                       _P_TANGENT, EXACT, EXACT_HEADER, STRIDE, int(MAGIC - 1099511627776.0),
                       int(round(TILT * 1e15)))  # fmt: skip
        return compiled_in[g2] if 0 <= g2 < len(compiled_in) else -1
    n_user = load_ptr(m + _M_NUSER_GEOM)  # mjtSize
    if n_user < EXACT + EXACT_HEADER + 3 * STRIDE:
        return _fallback(m, d, con, g1, g2, margin)
    user = load_ptr(m + _M_USER)
    row1, row2 = user + 8 * n_user * g1, user + 8 * n_user * g2
    if load_f64(row1) != MAGIC or load_f64(row2) != MAGIC:
        return _fallback(m, d, con, g1, g2, margin)
    poly1, poly2 = row1 + 8 * EXACT, row2 + 8 * EXACT
    k1, k2 = int(load_f64(poly1)), int(load_f64(poly2))
    most = (n_user - EXACT - EXACT_HEADER) // STRIDE
    if k1 < 3 or k2 < 3 or k1 > most or k2 > most:
        return _fallback(m, d, con, g1, g2, margin)
    bodyid = load_ptr(m + _M_BODYID)
    b1, b2 = load_i32(bodyid + 4 * g1), load_i32(bodyid + 4 * g2)
    xmat, xpos = load_ptr(d + _D_XMAT), load_ptr(d + _D_XPOS)
    mat1, mat2 = xmat + 72 * b1, xmat + 72 * b2
    for mat in (mat1, mat2):
        # a body turning about the world's z (as the pre-test asks): tilted, the tooth is not
        # its polygon swept along z, and MuJoCo's 3D narrow phase decides
        if (abs(load_f64(mat + 16)) > TILT or abs(load_f64(mat + 40)) > TILT
                or abs(load_f64(mat + 48)) > TILT or abs(load_f64(mat + 56)) > TILT):  # fmt: skip
            return _fallback(m, d, con, g1, g2, margin)
    got = exact_contact(poly1, mat1, xpos + 24 * b1, poly2, mat2, xpos + 24 * b2, con, margin)
    return _fallback(m, d, con, g1, g2, margin) if got < 0 else got
