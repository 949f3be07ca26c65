"""One entry of MuJoCo's table of narrow-phase functions, ``mjCOLLISIONFUNC[type1][type2]``,
replaced by a compiled ``mjfCollision`` of ours: the exact tooth-pair narrow phase
(plant/narrow.py, mesh : mesh) and the gear proxies (plant/proxy.py, box : box).

:class:`CollisionSlot` is what both install through:

1. the slot is found in the library the bindings loaded, and is taken only while it holds
   MuJoCo's own function (someone else's is kept);
2. the kernel's compiled-in struct offsets are checked against the bindings' arrays in a small
   model (:func:`check_offsets`), then against what the compiled function reports for each
   (``g1 = -1``) with numba's cache entry compiled again when they differ
   (:func:`mms_twin._jit.checked_cfunc`);
3. the kernel module's ``FALLBACK_SYMBOL`` is bound to MuJoCo's function's address before the
   kernel is compiled or loaded from the cache, so the pairs it leaves to MuJoCo reach it;
4. uninstalling puts MuJoCo's function back.

The callables a slot is made with (find the slot, MuJoCo's function, compile, check) are looked
up at each call, so a module's own ``_slot``, ``_compiled``, … stay what its tests replace.
"""

from __future__ import annotations

import ctypes
import importlib
import threading
from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import numpy as np

__all__ = ["CollisionSlot", "check_offsets", "compile_collision", "mujoco_function", "slot_address"]


def slot_address(type1: int, type2: int) -> ctypes.c_void_p:
    """``mjCOLLISIONFUNC[type1][type2]`` in the library the bindings loaded, as a writable
    pointer (OSError or ValueError when the library or the table is not found)."""
    from mms_twin.plant import _capi

    table = ctypes.addressof(ctypes.c_void_p.in_dll(_capi._library(), "mjCOLLISIONFUNC"))
    types = int(mujoco.mjtGeom.mjNGEOMTYPES)
    return ctypes.c_void_p.from_address(table + ctypes.sizeof(ctypes.c_void_p) * (int(type1) * types + int(type2)))


def mujoco_function(name: str) -> int:
    """The address of MuJoCo's collision function ``name`` (e.g. ``mjc_Convex``), 0 if none."""
    from mms_twin.plant import _capi

    return ctypes.cast(getattr(_capi._library(), name), ctypes.c_void_p).value or 0


def compile_collision(kernel: str, cache: bool) -> Any:
    """The numba ``cfunc`` ``int(mjModel*, mjData*, mjPreContact*, int, int, mjtNum)`` of the
    ``collide`` of module ``kernel`` (from numba's cache if ``cache``)."""
    from mms_twin._jit import numba_module

    numba = numba_module()
    module = importlib.import_module(kernel)
    t = numba.types
    signature = t.int32(t.intp, t.intp, t.intp, t.int32, t.int32, t.float64)
    return numba.cfunc(signature, nopython=True, cache=cache)(module.collide)


def check_offsets(expected: Sequence[int], names: Sequence[str], xml: str,
                  arrays: Callable[[mujoco.MjModel, mujoco.MjData], Sequence[tuple[int, int, np.ndarray]]],
                  who: str) -> str:
    """"" if ``expected[0]`` is ``nuser_geom``'s offset in mjModel and each ``(i, base, array)``
    of ``arrays(model, data)`` has its pointer at ``base + expected[i]``, in the model of ``xml``;
    else "``who``'s ``names[i]`` offset disagrees with the bindings"."""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    if ctypes.c_int64.from_address(model._address + expected[0]).value != model.nuser_geom:
        return f"{who} {names[0]} offset disagrees with the bindings"
    for i, base, array in arrays(model, data):
        if ctypes.c_void_p.from_address(base + expected[i]).value != array.ctypes.data:
            return f"{who} {names[i]} offset disagrees with the bindings"
    return ""


class CollisionSlot:
    """A slot of ``mjCOLLISIONFUNC`` taken by the compiled ``collide`` of a kernel module (module
    docstring). Process-global, like the table; every method is safe from any thread.

    ``pair`` names the slot (``"mesh : mesh"``), ``name`` the function (``"narrow phase"``),
    ``source`` the file its constants live in; ``slot()`` gives the slot, ``original()`` MuJoCo's
    function's address, ``compiled(cache)`` the cfunc, ``check(offsets)`` "" or what disagrees,
    and ``kernel`` is the module holding ``collide``, ``offsets``, ``constants`` and
    ``FALLBACK_SYMBOL``."""

    def __init__(self, *, pair: str, name: str, source: str, slot: Callable[[], ctypes.c_void_p],
                 original: Callable[[], int], compiled: Callable[[bool], Any], check: Callable[[tuple[int, ...]], str],
                 kernel: str) -> None:  # fmt: skip
        self._pair, self._name, self._source, self._kernel = pair, name, source, kernel
        self._slot, self._original, self._compiled, self._check = slot, original, compiled, check
        self._lock = threading.Lock()
        self._function: Any = None  # kept alive: MuJoCo holds only its address
        self._reason = "not installed"
        self._bound = False

    def install(self) -> str:
        """Take the slot (once; idempotent): "" when the function is in it, else why not."""
        with self._lock:
            if self._function is not None:
                return "" if self.installed() else self._reason
            try:
                slot, original = self._slot(), self._original()
            except (OSError, ValueError, AttributeError) as err:
                self._reason = f"MuJoCo's collision table not found ({err})"
                return self._reason
            if not original or slot.value != original:
                self._reason = f"MuJoCo's {self._pair} collision function was replaced by someone else; it is kept"
                return self._reason
            from mms_twin._jit import checked_cfunc

            kernel = importlib.import_module(self._kernel)
            problem = self._check(kernel.offsets())
            if problem:
                self._reason = problem
                return self._reason
            expected = kernel.offsets() + kernel.constants()
            try:
                if not self._bound:
                    # the name the compiled code calls for the pairs it leaves to MuJoCo, bound
                    # before the code is compiled or loaded from the cache
                    import llvmlite.binding

                    llvmlite.binding.add_symbol(kernel.FALLBACK_SYMBOL, original)
                    self._bound = True

                def reported(fn: Any) -> tuple[int, ...]:
                    return tuple(fn.ctypes(0, 0, 0, -1, i, 0.0) for i in range(len(expected)))

                function = checked_cfunc(self._compiled, reported, expected)  # a stale cache entry compiled again
                if function is None:
                    self._reason = (f"the compiled {self._name} disagrees with mujoco.introspect's layout "
                                    f"or {self._source}")  # fmt: skip
                    return self._reason
            except Exception as err:  # noqa: BLE001 - without it MuJoCo's own function stays
                self._reason = f"the {self._name} did not compile ({type(err).__name__}: {err})"
                return self._reason
            self._function = function
            slot.value = function.address
            self._reason = ""
            return ""

    def installed(self) -> bool:
        """Whether the slot holds this function now (someone may have replaced it)."""
        return self._function is not None and self._slot().value == self._function.address

    def uninstall(self) -> None:
        """Put MuJoCo's function back in the slot if this one is there."""
        with self._lock:
            if self.installed():
                self._slot().value = self._original()
            self._function, self._reason = None, "not installed"
