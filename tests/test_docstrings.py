"""Meta-test: every public parameter in ``mms_twin.control`` is documented (cf. python-control's
docstrings_test). Fields of the parameter dataclasses must appear as ``name :`` entries in the
class docstring (or a base class's); public functions, methods and constructors must document
every argument and have a docstring."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import re

import pytest

from mms_twin.control.registry import CONTROLLER_NAMES, params_type

MODULES = [
    "mms_twin.control.chd",
    "mms_twin.control.fof",
    "mms_twin.control.wesn",
    "mms_twin.control.ppf",
    "mms_twin.control.bias_torque",
    "mms_twin.control.dsc",
    "mms_twin.control.pid",
    "mms_twin.control.registry",
    "mms_twin.control.bench",
]


def _documented_names(doc: str) -> set[str]:
    names: set[str] = set()
    for line in (doc or "").splitlines():
        m = re.match(r"^\s*([A-Za-z_][\w, ]*?)\s*:(\s|$)", line)
        if m:
            names.update(part.strip() for part in m.group(1).split(","))
    return names


def _dataclasses_of(kind):
    seen = []
    stack = [kind]
    while stack:
        k = stack.pop()
        if k in seen:
            continue
        seen.append(k)
        for f in dataclasses.fields(k):
            if f.default_factory is not dataclasses.MISSING:
                value = f.default_factory()
                if dataclasses.is_dataclass(value):
                    stack.append(type(value))
    return seen


PARAM_TYPES = sorted(
    {k for name in CONTROLLER_NAMES for k in _dataclasses_of(params_type(name))},
    key=lambda k: k.__name__,
)


@pytest.mark.parametrize("kind", PARAM_TYPES, ids=lambda k: k.__name__)
def test_every_parameter_field_is_documented(kind):
    documented = set()
    for base in kind.__mro__:
        documented |= _documented_names(base.__doc__ or "")
    missing = [f.name for f in dataclasses.fields(kind) if f.name not in documented]
    assert not missing, f"{kind.__name__}: undocumented fields {missing}"


def _public_callables():
    for modname in MODULES:
        module = importlib.import_module(modname)
        for name in getattr(module, "__all__", []):
            obj = getattr(module, name)
            if inspect.isclass(obj):
                if dataclasses.is_dataclass(obj) or issubclass(obj, tuple):
                    continue
                if obj.__module__ != modname:
                    continue
                yield f"{modname}.{name}", obj, obj.__init__, obj.__doc__
                for meth_name, meth in vars(obj).items():
                    if meth_name.startswith("_") or not inspect.isfunction(meth):
                        continue
                    yield f"{modname}.{name}.{meth_name}", None, meth, meth.__doc__
            else:
                func = getattr(obj, "py_func", obj)  # numba dispatchers
                if inspect.isfunction(func):
                    yield f"{modname}.{name}", None, func, func.__doc__


CALLABLES = list(_public_callables())


@pytest.mark.parametrize(("qualname", "cls", "func", "doc"), CALLABLES, ids=[c[0] for c in CALLABLES])
def test_every_public_callable_documents_its_arguments(qualname, cls, func, doc):
    assert doc and doc.strip(), f"{qualname} has no docstring"
    if cls is not None and func is object.__init__:
        return
    try:
        sig = inspect.signature(func)
    except (TypeError, ValueError):
        return
    args = [p for p in sig.parameters if p not in ("self", "cls")]
    documented = _documented_names(doc)
    missing = [a for a in args if a not in documented]
    assert not missing, f"{qualname}: undocumented arguments {missing}"
