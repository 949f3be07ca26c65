"""MuJoCo's C API and struct fields from compiled code.

The twin's compiled control period (:mod:`mms_twin.plant.period`) calls ``mj_step`` and reads
``mjData`` fields (``ncon``, ``contact[i].dist``, ``nefc``, the ``efc_*`` arrays) from inside a
numba function, with no Python between the substeps. This module is everything that needs:

- :func:`capi` finds MuJoCo's shared library, the one the ``mujoco`` bindings have loaded
  (``libmujoco.so.*`` in the package folder, opened with ``RTLD_NOLOAD``: dlopen then returns the
  handle of the library already in the process, or fails — it never loads a second copy), and
  takes the addresses of ``mj_step`` and ``mj_isSparse`` from it;
- :func:`struct_layout` computes C field offsets and ``sizeof`` of ``mjData`` and ``mjContact``
  from ``mujoco.introspect`` (the struct declarations with their field types, generated from
  the headers of this MuJoCo), with the x86-64/AArch64 LP64 sizes and alignments;
- :func:`verify` checks the layout against the Python views of a live ``MjData`` (pointer
  fields read with ctypes at the computed offsets against ``.ctypes.data`` of the bindings'
  arrays, ``ncon``/``nefc``, a contact's ``dist``/``geom`` and stride, the warning counters)
  and checks that ``mj_step`` called through the address gives the same bits as
  ``mujoco.mj_step`` on a small model with contacts; any disagreement is a reason string, and
  the twin then keeps its Python path (ctypes here, so start-up compiles and loads no kernel
  for the check; the kernels' own reads are checked against the Python path by
  tests/test_capi.py);
- the numba intrinsics :func:`call_void_pp`, :func:`call_int_p`, :func:`load_i32`,
  :func:`load_f64` and :func:`load_ptr`: integer address → pointer (LLVM ``inttoptr``), a load
  or a call through a function pointer.

Addresses are always passed as integers at call time, never baked into compiled code: the
library is mapped at another address in every process (ASLR), and numba's cache keeps the
machine code of a kernel across processes. (A ctypes function object used inside a kernel would
be such a baked address: numba refuses to cache it, "uses dynamic globals".)

Differences from the bindings' ``mujoco.mj_step`` (python/mujoco/functions.cc): the bindings
release the GIL (the compiled period is ``nogil`` too) and catch a MuJoCo *fatal* error
(``mju_error``) as ``mujoco.FatalError`` by a thread-local log handler and ``longjmp``; called
from compiled code a fatal error goes to MuJoCo's global handler, which prints it and ends the
process (so :class:`~mms_twin.plant.twin.TwinPlant` goes back to the bindings once MuJoCo's
arena passes ``twin.ARENA_GUARD`` of its size, long before it could be exhausted). Warnings (the divergence guard's ``mjWARN_*`` counters) are the same on both paths.
"""

from __future__ import annotations

import ctypes
import dataclasses
import glob
import os
from typing import Any

import mujoco
import numpy as np
from numba import types
from numba.extending import intrinsic

from mms_twin._jit import register_sources

__all__ = [
    "CApi", "MjLayout", "call_int_p", "call_void_pp", "capi", "collision_call", "load_f64", "load_i32",
    "load_ptr", "mjdata_layout", "store_f64", "struct_layout", "verify",
]

# ------------------------------------------------------------------ intrinsics


@intrinsic
def load_i32(typingctx: Any, address: Any) -> Any:
    """``*(int32_t*)address`` (address: an integer)."""
    from llvmlite import ir

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.load(builder.inttoptr(args[0], ir.IntType(32).as_pointer()))

    return types.int32(types.intp), codegen


@intrinsic
def load_f64(typingctx: Any, address: Any) -> Any:
    """``*(double*)address`` (address: an integer)."""
    from llvmlite import ir

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.load(builder.inttoptr(args[0], ir.DoubleType().as_pointer()))

    return types.float64(types.intp), codegen


@intrinsic
def load_ptr(typingctx: Any, address: Any) -> Any:
    """``*(void**)address`` as an integer (address: an integer)."""
    from llvmlite import ir

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        word = context.get_value_type(types.intp)
        return builder.load(builder.inttoptr(args[0], word.as_pointer()))

    return types.intp(types.intp), codegen


@intrinsic
def store_f64(typingctx: Any, address: Any, value: Any) -> Any:
    """``*(double*)address = value`` (address: an integer)."""
    from llvmlite import ir

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        builder.store(args[1], builder.inttoptr(args[0], ir.DoubleType().as_pointer()))
        return context.get_dummy_value()

    return types.void(types.intp, types.float64), codegen


@intrinsic
def call_void_pp(typingctx: Any, function: Any, first: Any, second: Any) -> Any:
    """``((void (*)(void*, void*))function)(first, second)``, all three integers
    (``mj_step(m, d)``)."""
    from llvmlite import ir

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        vp = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [vp, vp])
        fn = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(fn, [builder.inttoptr(args[1], vp), builder.inttoptr(args[2], vp)])
        return context.get_dummy_value()

    return types.void(types.intp, types.intp, types.intp), codegen


@intrinsic
def call_int_p(typingctx: Any, function: Any, first: Any) -> Any:
    """``((int (*)(void*))function)(first)``, both integers (``mj_isSparse(m)``)."""
    from llvmlite import ir

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        vp = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.IntType(32), [vp])
        fn = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(fn, [builder.inttoptr(args[1], vp)])

    return types.int32(types.intp, types.intp), codegen


def collision_call(symbol: str) -> Any:
    """A numba intrinsic ``call(m, d, con, g1, g2, margin)`` of the ``mjfCollision`` C function
    named ``symbol`` (all but ``g1``, ``g2`` and ``margin`` integer addresses; returns its int).
    The name must be bound to the function's address (``llvmlite.binding.add_symbol``) before a
    kernel that uses it is compiled or loaded from numba's cache: the cached machine code holds
    the name, not the address. The twin's collision functions hand the pairs they leave to
    MuJoCo back through it (plant/narrow.py, plant/proxy.py)."""

    @intrinsic
    def call(typingctx: Any, m: Any, d: Any, con: Any, g1: Any, g2: Any, margin: Any) -> Any:
        from llvmlite import ir
        from numba.core import cgutils

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            vp = ir.IntType(8).as_pointer()
            fnty = ir.FunctionType(ir.IntType(32), [vp, vp, vp, ir.IntType(32), ir.IntType(32), ir.DoubleType()])
            fn = cgutils.get_or_insert_function(builder.module, fnty, symbol)
            return builder.call(fn, [builder.inttoptr(args[0], vp), builder.inttoptr(args[1], vp),
                                     builder.inttoptr(args[2], vp), args[3], args[4], args[5]])  # fmt: skip

        return types.int32(types.intp, types.intp, types.intp, types.int32, types.int32, types.float64), codegen

    register_sources(call, __file__)
    return call


# A kernel that uses these is compiled again when this file changes (mms_twin._jit's stamp).
for _obj in (load_i32, load_f64, load_ptr, store_f64, call_void_pp, call_int_p):
    register_sources(_obj, __file__)

# ------------------------------------------------------------------ struct layout

_POINTER = 8
_SCALARS: dict[str, int] = {
    "char": 1, "unsigned char": 1, "signed char": 1, "mjtByte": 1, "mjtBool": 1,
    "short": 2, "unsigned short": 2,
    "int": 4, "unsigned int": 4, "float": 4, "int32_t": 4, "uint32_t": 4,
    "double": 8, "mjtNum": 8, "mjtSize": 8, "size_t": 8, "uintptr_t": 8, "int64_t": 8,
    "uint64_t": 8, "long": 8, "unsigned long": 8, "long long": 8, "unsigned long long": 8,
}
"""Size (= alignment) of the scalar types in MuJoCo's struct declarations, LP64 with
``mjtNum`` = double (checked by :func:`verify` through the dtype of ``qpos``)."""


class LayoutError(ValueError):
    """A struct declaration this module cannot lay out (the compiled period is then not used)."""


def _size_align(field_type: Any) -> tuple[int, int]:
    from mujoco.introspect import ast_nodes

    if isinstance(field_type, ast_nodes.PointerType):
        return _POINTER, _POINTER
    if isinstance(field_type, ast_nodes.ArrayType):
        size, align = _size_align(field_type.inner_type)
        for extent in field_type.extents:
            size *= int(extent)
        return size, align
    if isinstance(field_type, (ast_nodes.AnonymousStructDecl, ast_nodes.AnonymousUnionDecl)):
        # a member of an unnamed struct or union type (mjModel's visual settings): laid out
        # like a struct, or all at offset 0 for a union
        union = isinstance(field_type, ast_nodes.AnonymousUnionDecl)
        offset, max_align = 0, 1
        for member in field_type.fields:
            size, align = _size_align(member.type)
            offset = max(offset, size) if union else -(-offset // align) * align + size
            max_align = max(max_align, align)
        return -(-offset // max_align) * max_align, max_align
    if isinstance(field_type, ast_nodes.ValueType):
        name = field_type.name
        if name in _SCALARS:
            return _SCALARS[name], _SCALARS[name]
        from mujoco.introspect import structs

        if name in structs.STRUCTS:
            layout = struct_layout(name)
            return layout["__size__"], layout["__align__"]
        from mujoco.introspect import enums

        if name in enums.ENUMS:
            return 4, 4
    raise LayoutError(f"no size for field type {field_type!r}")


def struct_layout(name: str) -> dict[str, int]:
    """C layout of MuJoCo struct ``name`` from ``mujoco.introspect.structs``: field name →
    byte offset, plus ``__size__`` (sizeof) and ``__align__``.

    Each field at the next multiple of its alignment, the size rounded up to the largest
    alignment (the C rule). Raises :class:`LayoutError` for a declaration it cannot lay out
    (anonymous unions or structs, an unknown type).
    """
    from mujoco.introspect import ast_nodes, structs

    decl = structs.STRUCTS.get(name)
    if decl is None:
        raise LayoutError(f"mujoco.introspect has no struct {name}")
    offset, max_align, out = 0, 1, {}
    for field in decl.fields:
        if not isinstance(field, ast_nodes.StructFieldDecl):
            raise LayoutError(f"{name}: unsupported member {type(field).__name__}")
        size, align = _size_align(field.type)
        offset = -(-offset // align) * align
        out[field.name] = offset
        offset += size
        max_align = max(max_align, align)
    out["__size__"] = -(-offset // max_align) * max_align
    out["__align__"] = max_align
    return out


@dataclasses.dataclass(frozen=True, slots=True)
class MjLayout:
    """Byte offsets in ``mjData`` (``ncon``, ``nefc``: int; ``maxuse_arena``: size_t;
    ``warning_number``: the int
    ``warning[0].number``, the next counters ``warning_size`` = sizeof(mjWarningStat) apart; the
    rest pointers) and in ``mjContact`` (``contact_dist``: mjtNum, ``contact_geom``: int[2]),
    and ``contact_size`` = sizeof(mjContact)."""

    ncon: int
    nefc: int
    maxuse_arena: int
    qpos: int
    qvel: int
    ctrl: int
    qfrc_applied: int
    contact: int
    efc_type: int
    efc_id: int
    efc_J_rownnz: int
    efc_J_rowadr: int
    efc_J_colind: int
    efc_J: int
    efc_force: int
    warning_number: int
    warning_size: int
    contact_size: int
    contact_dist: int
    contact_geom: int


def mjdata_layout() -> MjLayout:
    """The :class:`MjLayout` of this MuJoCo from its introspection (:func:`struct_layout`)."""
    data, contact = struct_layout("mjData"), struct_layout("mjContact")
    warning = struct_layout("mjWarningStat")
    names = [f.name for f in dataclasses.fields(MjLayout)
             if not f.name.startswith(("contact_", "warning_"))]
    return MjLayout(
        **{n: data[n] for n in names},
        warning_number=data["warning"] + warning["number"],
        warning_size=warning["__size__"],
        contact_size=contact["__size__"],
        contact_dist=contact["dist"],
        contact_geom=contact["geom"],
    )


# ------------------------------------------------------------------ the library


@dataclasses.dataclass(frozen=True, slots=True)
class CApi:
    """Addresses of the C functions (valid in this process only) and the verified layout."""

    mj_step: int
    mj_isSparse: int
    layout: MjLayout


def _library() -> ctypes.CDLL:
    """The MuJoCo library the bindings loaded (``RTLD_NOLOAD``: OSError if not loaded)."""
    folder = os.path.dirname(mujoco.__file__)
    paths = sorted(glob.glob(os.path.join(folder, f"libmujoco.so.{mujoco.__version__}")))
    others = glob.glob(os.path.join(folder, "libmujoco.so*")) + glob.glob(os.path.join(folder, "libmujoco*.dylib"))
    paths += sorted(set(others) - set(paths))
    if not paths:
        raise OSError(f"no libmujoco.so* or libmujoco*.dylib in {folder}")
    errors = []
    for path in paths:
        try:
            return ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_NOW)
        except OSError as err:
            errors.append(str(err))
    raise OSError("; ".join(errors))


_VERIFY_XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body pos="0 0 0.045"><freejoint/><geom type="sphere" size="0.05"/></body>
    <body pos="0.2 0 0.04"><freejoint/><geom type="box" size="0.05 0.05 0.05"/></body>
  </worldbody>
</mujoco>
"""
"""A sphere and a box resting in a plane: contacts from the first step (for :func:`verify`)."""


def _verify_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(_VERIFY_XML)


def verify(api: CApi, model: mujoco.MjModel, data: mujoco.MjData) -> str | None:
    """None if ``api`` agrees with the bindings on ``data`` (a live ``MjData`` of ``model``),
    else the first disagreement, one line.

    Checks: ``mjtNum`` is float64; the pointers read at ``qpos``, ``qvel``, ``ctrl``,
    ``qfrc_applied`` equal the bindings' array addresses and ``ncon``/``nefc`` their values;
    then on a small model with resting contacts, stepped 3 times by ``mujoco.mj_step`` and 3
    times through ``api.mj_step`` from the same state, the same bits (qpos, qvel, time), the
    same ``ncon``, and ``contact.dist``/``contact.geom``/``efc_*`` at the computed offsets
    (address and stride) of both; ``mj_isSparse`` through its address equals the bindings'.
    """
    lay = api.layout
    if data.qpos.dtype != np.float64:
        return f"mjtNum is {data.qpos.dtype}, not float64"

    def fields(d: mujoco.MjData) -> str | None:
        addr = d._address
        for name in ("qpos", "qvel", "ctrl", "qfrc_applied"):
            view = getattr(d, name)
            if view.size == 0:  # an empty view is numpy's own allocation, not MuJoCo's
                continue
            got = _read_pointer(addr + getattr(lay, name))
            want = view.ctypes.data
            if got != want:
                return f"mjData.{name} at offset {getattr(lay, name)}: {got:#x} != {want:#x}"
        counters = d.warning.number
        if (counters.ctypes.data != addr + lay.warning_number
                or counters.strides[0] != lay.warning_size):
            return (f"mjData.warning[].number at offset {lay.warning_number}, sizeof(mjWarningStat) "
                    f"{lay.warning_size}: disagrees with the bindings' view")
        for name in ("ncon", "nefc"):
            got = _read_int(addr + getattr(lay, name))
            if got != getattr(d, name):
                return f"mjData.{name} at offset {getattr(lay, name)}: {got} != {getattr(d, name)}"
        got = ctypes.c_size_t.from_address(addr + lay.maxuse_arena).value
        if got != d.maxuse_arena:
            return f"mjData.maxuse_arena at offset {lay.maxuse_arena}: {got} != {d.maxuse_arena}"
        if d.ncon:
            contact = _read_pointer(addr + lay.contact)
            dist, geom = d.contact.dist, d.contact.geom
            for name, view, offset in (("dist", dist, lay.contact_dist), ("geom", geom, lay.contact_geom)):
                if view.ctypes.data != contact + offset or view.strides[0] != lay.contact_size:
                    return (f"mjContact.{name} at offset {offset}, sizeof(mjContact) "
                            f"{lay.contact_size}: {contact + offset:#x} stride {lay.contact_size} != "
                            f"{view.ctypes.data:#x} stride {view.strides[0]}")
        if d.nefc:
            for name in ("efc_type", "efc_id", "efc_J", "efc_force", "efc_J_rownnz",
                         "efc_J_rowadr", "efc_J_colind"):
                got = _read_pointer(addr + getattr(lay, name))
                want = getattr(d, name).ctypes.data
                if got != want:
                    return f"mjData.{name} at offset {getattr(lay, name)}: {got:#x} != {want:#x}"
        return None

    reason = fields(data)
    if reason:
        return reason
    small = _verify_model()
    by_bindings, by_address = mujoco.MjData(small), mujoco.MjData(small)
    mujoco.mj_step(small, by_bindings, 3)
    step = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(api.mj_step)
    for _ in range(3):
        step(small._address, by_address._address)
    for name in ("qpos", "qvel"):
        if not np.array_equal(getattr(by_bindings, name), getattr(by_address, name)):
            return f"mj_step through its address gives another {name} than mujoco.mj_step"
    if by_bindings.time != by_address.time or by_bindings.ncon != by_address.ncon:
        return "mj_step through its address gives another time or ncon than mujoco.mj_step"
    if by_address.ncon == 0 or by_address.nefc == 0:
        return "the verification model has no contact to check the mjContact layout on"
    reason = fields(by_address)
    if reason:
        return reason
    is_sparse = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p)(api.mj_isSparse)
    if is_sparse(model._address) != int(mujoco.mj_isSparse(model)):
        return "mj_isSparse through its address disagrees with mujoco.mj_isSparse"
    return None


def _read_pointer(address: int) -> int:
    return ctypes.c_void_p.from_address(address).value or 0


def _read_int(address: int) -> int:
    return ctypes.c_int.from_address(address).value


_CACHED: list[CApi | str] = []


def capi() -> CApi | str:
    """The :class:`CApi` of this process, or why there is none (one line): the library not
    loaded or without the symbols, or a struct declaration that :func:`struct_layout` cannot lay
    out. Found once per process; :func:`verify` is separate (it needs a live ``MjData``)."""
    if not _CACHED:
        try:
            lib = _library()
            step = ctypes.cast(lib.mj_step, ctypes.c_void_p).value
            sparse = ctypes.cast(lib.mj_isSparse, ctypes.c_void_p).value
            _CACHED.append(CApi(mj_step=int(step), mj_isSparse=int(sparse), layout=mjdata_layout()))
        except (OSError, AttributeError, LayoutError, KeyError, ImportError) as err:
            _CACHED.append(f"MuJoCo's C API is not usable from compiled code: {err}")
    return _CACHED[0]
