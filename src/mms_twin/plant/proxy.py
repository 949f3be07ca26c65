"""Gear proxies: one collision geom per gear instead of one per tooth, the same contacts bit for bit.

In the tooth model (every tooth a convex mesh geom, :func:`mms_twin.plant.mjcf.build_spec`)
MuJoCo's collision pipeline spends most of a step finding the few tooth pairs near each line
of centres: the box-tree descent over the teeth of each gear pair, the pre-test on the
candidates, and the per-geom work on 180 tooth geoms (their poses and bounding boxes, ~245
instructions a geom and step, whether or not they touch anything) (docs/plant.md, "Speed
levers"). The proxy model (``build_spec(..., proxies=True)``) gives each gear one box geom,
centred on its hinge and holding its tip circle, that carries the teeth's contact settings,
and stores the teeth in a ``<numeric>`` per gear: per tooth its bounding circle, its pre-test
polygon (plant/pretest.py) and its exact polygon (plant/narrow.py). :func:`install` puts a
compiled collision function (``_proxy_kernel.collide``) in MuJoCo's table of narrow-phase
functions, ``mjCOLLISIONFUNC[mjGEOM_BOX][mjGEOM_BOX]``, which for a pair of proxies

1. takes each gear's teeth within its window of the line of centres (from the gear's
   rotation; :func:`proxy_row` sizes it so that no tooth outside it can reach the other gear),
   keeps the ones whose bounding circle reaches into the circle holding the other gear's
   teeth, and of those the pairs whose circles overlap and whose pre-test polygons are not
   apart;
2. writes the exact contact of each penetrating pair (the exact narrow phase's own compiled
   function, ``_narrow_kernel.exact_contact``) in ascending (tooth of geom 1, tooth of geom 2)
   order, at most :data:`MAX_CONTACTS` (MuJoCo's room for two boxes).

MuJoCo sorts the contacts of a body pair by their geom ids (a stable sort), and in the tooth
model geom 1 is always the load's tooth and geom 2 the pinion's: so the proxy model's contacts
come in the tooth model's order with the same values, and every step is the same bits
(``tests/test_proxy.py`` steps both). What differs: a contact's ``geom`` is the two proxies, not
the two teeth. Pairs of other boxes go to MuJoCo's own ``mjc_BoxBox``.

A proxy model is only right with this function installed (without it MuJoCo collides the two
boxes), and only for gears on hinges about z with no contact margin (the tooth model's
fallbacks to MuJoCo's 3D narrow phase, a tilted gear and a pair apart within a margin, need
tooth geoms): :func:`mms_twin.plant.mjcf.build_model` makes one only then, the tooth model
otherwise.
"""

from __future__ import annotations

import ctypes
import functools
import math
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from mms_twin.plant import _collision_slot, narrow, pretest

__all__ = [
    "CIRCLE", "EXACT_AT", "MAX_CONTACTS", "PRETEST_AT", "PROXY_MAGIC", "PROXY_SIZE", "TOOTH_SIZE",
    "install", "installed", "proxy_row", "reach", "tooth_rows", "uninstall",
]

PROXY_MAGIC = 1099511629183.25
"""First value of a proxy's ``geom_user`` row (2**40 + 1407.25: exact in float64, not the
pre-test's marker)."""
TILT = pretest.TILT
PROXY_SIZE = 7
"""A proxy's ``geom_user`` row: PROXY_MAGIC, the id of its gear's ``<numeric>`` of teeth, the
tooth count N, the pitch (rad), the angle of tooth 0's centre line in the body frame (rad), the
window's half width (teeth either side of the line of centres), the gear's reach (the radius
of a circle about its hinge holding every tooth's bounding circle, m)."""
CIRCLE = 3
"""Per tooth first: its bounding circle's centre (x, y) in the body frame and radius, m."""
PRETEST_AT = CIRCLE
"""Where a tooth's pre-test row (pretest.py's ``geom_user`` row) starts."""
EXACT_AT = CIRCLE + narrow.EXACT
"""Where a tooth's exact polygon (narrow.py's part of the ``geom_user`` row) starts."""
TOOTH_SIZE = CIRCLE + narrow.USER_SIZE
"""Values per tooth in a gear's ``<numeric>`` (408)."""
MAX_CONTACTS = 8
"""Most contacts written for one gear pair: MuJoCo's ``mj_maxContact`` of two boxes (a pinion has
had at most 3 tooth contacts at ±5 N·m)."""


def tooth_rows(user_rows: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """A gear's ``<numeric>`` of teeth (N × :data:`TOOTH_SIZE`, flat) from its teeth's
    ``geom_user`` rows in the tooth model (N, ≥ narrow.USER_SIZE), in tooth order: each row's
    bounding circle (about its exact polygon's vertex mean) ahead of the row."""
    rows = np.asarray(user_rows, dtype=np.float64)[:, : narrow.USER_SIZE]
    out = np.zeros((len(rows), TOOTH_SIZE))
    for k, row in enumerate(rows):
        exact = row[narrow.EXACT :]
        count = int(exact[0])
        if count < 3 or row[0] != pretest.MAGIC:
            raise ValueError(f"tooth {k} has no exact or pre-test polygon")
        vertices = exact[narrow.EXACT_HEADER : narrow.EXACT_HEADER + narrow.STRIDE * count].reshape(count, narrow.STRIDE)[:, :2]
        centre = vertices.mean(axis=0)
        # a little more than the farthest vertex: rounding must never cut a touching pair
        radius = float(np.max(np.linalg.norm(vertices - centre, axis=1))) * (1 + 1e-9) + 1e-12
        out[k, :CIRCLE] = (*centre, radius)
        out[k, CIRCLE:] = row
    return out.ravel()


def reach(teeth: npt.NDArray[np.float64]) -> float:
    """The radius, m, of the circle about a gear's hinge that holds every one of its teeth's
    bounding circles (``teeth``: a :func:`tooth_rows` array)."""
    table = np.asarray(teeth, dtype=np.float64).reshape(-1, TOOTH_SIZE)
    return float(np.max(np.linalg.norm(table[:, :2], axis=1) + table[:, 2]))


def proxy_row(numeric_id: int, teeth: npt.NDArray[np.float64], first_angle: float, other_reach: float,
              centre_distance: float) -> npt.NDArray[np.float64]:
    """A proxy's ``geom_user`` row (:data:`PROXY_SIZE`,) for the gear whose teeth (a
    :func:`tooth_rows` array, N × TOOTH_SIZE) are ``<numeric>`` ``numeric_id``, tooth 0's centre
    line at ``first_angle`` (rad, body frame), meshing with gears of reach ``other_reach`` (m) at
    ``centre_distance`` (m). The window's half width: the most teeth either side of the middle one
    (the tooth nearest the line of centres) whose bounding circles can reach into the other
    gear's circle, with the teeth evenly spaced."""
    table = np.asarray(teeth, dtype=np.float64).reshape(-1, TOOTH_SIZE)
    n = len(table)
    pitch = 2.0 * math.pi / n
    centres, radii = table[:, :2], table[:, 2]
    distance = np.linalg.norm(centres, axis=1)
    # a tooth's circle, at distance r from its hinge with radius ρ, reaches a circle of radius R
    # about a centre C away only within an angle acos((r² + C² - (R + ρ)²) / (2 r C)) of the line
    # of centres; the circle's centre is off its tooth's centre line k·pitch + first by δ_k
    offset = np.angle(np.exp(1j * (np.arctan2(centres[:, 1], centres[:, 0]) - first_angle - pitch * np.arange(n))))
    cos = (distance**2 + centre_distance**2 - (other_reach + radii) ** 2) / (2.0 * distance * centre_distance)
    angle = float(np.max(np.arccos(np.clip(cos, -1.0, 1.0)) + np.abs(offset)))
    # the window's middle tooth is the one whose centre line is nearest the line of centres (within
    # half a pitch), so a tooth j teeth on is at least (j - 1/2) pitches off it
    half = int(math.ceil(angle / pitch + 0.5))
    if 2 * half + 1 > min(n, 63):
        raise ValueError(f"a window of {2 * half + 1} of {n} teeth: too coarse a gear for a proxy")
    row = np.zeros(PROXY_SIZE)
    row[:] = (PROXY_MAGIC, numeric_id, n, pitch, first_angle, half, reach(table))
    return row


# ------------------------------------------------------------------ the collision function


@functools.lru_cache(maxsize=1)
def _slot() -> ctypes.c_void_p:
    """``mjCOLLISIONFUNC[mjGEOM_BOX][mjGEOM_BOX]`` in the library the bindings loaded."""
    box = int(mujoco.mjtGeom.mjGEOM_BOX)
    return _collision_slot.slot_address(box, box)


@functools.lru_cache(maxsize=1)
def _mjc_boxbox() -> int:
    """The address of MuJoCo's ``mjc_BoxBox`` (what the slot holds before :func:`install`)."""
    return _collision_slot.mujoco_function("mjc_BoxBox")


def _compiled(cache: bool) -> Any:
    """The numba ``cfunc`` of ``_proxy_kernel.collide`` (from numba's cache if ``cache``)."""
    return _collision_slot.compile_collision(_KERNEL, cache)


_CHECK_XML = """
<mujoco>
  <size nuser_geom="3"/>
  <custom><numeric name="n" data="1 2 3"/></custom>
  <worldbody>
    <body pos="0 0 0.1"><joint type="hinge" axis="0 0 1"/><geom size="0.05" user="1 2 3"/></body>
  </worldbody>
</mujoco>
"""


def _check_offsets(expected: tuple[int, ...]) -> str:
    """"" if ``expected`` (the kernel's model and data offsets) match the bindings' arrays and
    ``nuser_geom`` in a small model, else what disagrees."""
    from mms_twin.plant._proxy_kernel import LAYOUT_NAMES

    def arrays(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[int, int, np.ndarray]]:
        m, d = model._address, data._address
        return [(1, m, model.geom_bodyid), (2, m, model.geom_user), (3, m, model.numeric_adr),
                (4, m, model.numeric_data), (5, d, data.xpos), (6, d, data.xmat)]  # fmt: skip

    return _collision_slot.check_offsets(expected, LAYOUT_NAMES, _CHECK_XML, arrays, "the proxy function's")


_KERNEL = "mms_twin.plant._proxy_kernel"
_hook = _collision_slot.CollisionSlot(
    pair="box : box", name="proxy function", source="proxy.py", slot=lambda: _slot(),
    original=lambda: _mjc_boxbox(), compiled=lambda cache: _compiled(cache),
    check=lambda expected: _check_offsets(expected), kernel=_KERNEL,
)  # fmt: skip


def install() -> str:
    """Install the gear-proxy function in ``mjCOLLISIONFUNC[box][box]`` (once per process;
    idempotent; plant/_collision_slot.py). Returns "" when it is installed, else why not (as
    :func:`narrow.install`). Other models' boxes collide as before (MuJoCo's ``mjc_BoxBox``),
    bit for bit."""
    return _hook.install()


def installed() -> bool:
    """Whether ``mjCOLLISIONFUNC[box][box]`` is the gear-proxy function now."""
    return _hook.installed()


def uninstall() -> None:
    """Put MuJoCo's ``mjc_BoxBox`` back in the slot if the proxy function is there."""
    _hook.uninstall()
