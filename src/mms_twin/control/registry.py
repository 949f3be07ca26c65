"""Controllers by name: one open registry for the built-in controllers and for plugins.

A controller is made by a *factory*: a class, a function or any callable, called as::

    factory(design=DesignModel, control_period=float, rng=numpy.random.Generator, params=...)

``params`` is an instance of the factory's ``Params`` attribute (a dataclass) validated from the
scenario's ``[controllers.<name>]`` table, or None when the factory has no ``Params``. What the
factory returns must satisfy :class:`mms_twin.control.base.Controller`.

A name is looked up, in this order, as

1. a registered name (:func:`register_controller`; the built-in five are registered so, with the
   same ``module:attr`` targets a plugin would use);
2. ``module:attr`` (``my_pkg.my_module:MyController``): the module is imported and ``attr``
   (dotted for nested attributes) is the factory;
3. an installed package's entry point in the group :data:`ENTRY_POINT_GROUP`
   (``[project.entry-points."mms_twin.controllers"] my-pd = "my_pkg.my_module:MyController"``).

Every failure (a module that will not import, a missing attribute, a ``Params`` that is not a
dataclass, a table that does not validate, an object that does not satisfy the protocol) is a
:class:`ControllerError`, a ``ValueError`` whose text is one line naming the controller.

=================  ===========================================  ==============================
name               what (docs/method.md §6)                     factory
=================  ===========================================  ==============================
``pid``            one PID on the load error, anti-windup       :class:`~mms_twin.control.pid.PIDController`
``dsc-fof``        §4 chain, first-order filters, WESN, no bias ``mms_twin.control.dsc:DSC_FOF``
``dsc-chd``        §4 chain, CHD, WESN, no bias                 ``mms_twin.control.dsc:DSC_CHD``
``dsc-chd-cbias``  ``dsc-chd`` + constant opposed-pair bias     ``mms_twin.control.dsc:DSC_CHD_CBIAS``
``proposed``       ``dsc-chd`` + adaptive switching PPF bias    ``mms_twin.control.dsc:PROPOSED``
=================  ===========================================  ==============================
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import typing
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pydantic

from mms_twin.control.base import Controller, DesignModel

ENTRY_POINT_GROUP = "mms_twin.controllers"
"""Entry-point group through which installed packages offer controllers."""

CONTROLLER_NAMES: tuple[str, ...] = ("pid", "dsc-fof", "dsc-chd", "dsc-chd-cbias", "proposed")
"""The built-in controllers, in the order comparisons list them."""

_BUILTIN_TARGETS: tuple[tuple[str, str], ...] = (
    ("pid", "mms_twin.control.pid:PIDController"),
    ("dsc-fof", "mms_twin.control.dsc:DSC_FOF"),
    ("dsc-chd", "mms_twin.control.dsc:DSC_CHD"),
    ("dsc-chd-cbias", "mms_twin.control.dsc:DSC_CHD_CBIAS"),
    ("proposed", "mms_twin.control.dsc:PROPOSED"),
)


class ControllerError(ValueError):
    """A controller that cannot be found, built or validated; ``str(err)`` is one line.

    Parameters
    ----------
    name : str
        The controller name as given (kept as ``.name``).
    message : str
        The one-line text.
    errors : list of dict, optional
        For parameter errors, pydantic-style ``{"loc", "msg", "type"}`` entries (``loc`` relative
        to the ``[controllers.<name>]`` table), kept as ``.errors``; empty otherwise.
    """

    def __init__(self, name: str, message: str, errors: list[dict[str, Any]] | None = None) -> None:
        self.name = name
        self.errors = errors or []
        super().__init__(message)


@dataclasses.dataclass(frozen=True)
class ControllerEntry:
    """A resolved controller name.

    Attributes
    ----------
    name : str
        The name it was looked up by (what scenarios and summaries record).
    target : str
        Where the factory came from (``module:attr``), for messages.
    factory : callable
        Called as ``factory(design=..., control_period=..., rng=..., params=...)``.
    params_type : type or None
        The factory's ``Params`` dataclass, or None when it takes no parameters.
    """

    name: str
    target: str
    factory: Callable[..., Any]
    params_type: type | None


_registered: dict[str, str | Callable[..., Any]] = {}
_resolved: dict[str, ControllerEntry] = {}


def register_controller(name: str, factory: str | Callable[..., Any]) -> None:
    """Make ``name`` refer to ``factory`` (a ``module:attr`` string or the factory itself).

    The built-in controllers are registered through this function at import. Registering the
    same name again with a different factory is an error; with the same one it does nothing.

    Parameters
    ----------
    name : str
        The name scenarios and ``--controller`` will use.
    factory : str or callable
        ``module:attr`` (imported on first use) or the factory object.

    Raises
    ------
    ControllerError
        Empty name, a name containing ``:`` (reserved for ``module:attr``), or a conflict.
    """
    if not name or ":" in name:
        raise ControllerError(name, f"controller name {name!r} must be non-empty and contain no ':'")
    previous = _registered.get(name)
    if previous is not None and previous != factory:
        raise ControllerError(name, f"controller {name!r} is already registered as {previous!r}")
    _registered[name] = factory
    _resolved.pop(name, None)


for _name, _target in _BUILTIN_TARGETS:
    register_controller(_name, _target)


@functools.cache
def _entry_points() -> dict[str, str]:
    from importlib.metadata import entry_points

    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_controllers() -> tuple[str, ...]:
    """Every name :func:`resolve` knows without a ``module:attr``: built-ins first, then other
    registered names, then installed entry points."""
    extra = [n for n in _registered if n not in CONTROLLER_NAMES]
    eps = [n for n in sorted(_entry_points()) if n not in _registered]
    return (*CONTROLLER_NAMES, *extra, *eps)


def _unknown(name: str) -> ControllerError:
    return ControllerError(
        name,
        f"unknown controller {name!r}; expected one of {', '.join(available_controllers())} "
        "or a plugin as module:attr",
    )


def _import_target(name: str, target: str) -> Callable[..., Any]:
    module_name, sep, attr = target.partition(":")
    if not sep or not module_name or not attr:
        raise ControllerError(name, f"controller {name!r}: expected module:attr, got {target!r}")
    try:
        obj: Any = importlib.import_module(module_name)
    except Exception as err:  # a plugin's import error of any kind is the user's input
        detail = str(err).splitlines()[0] if str(err) else ""
        raise ControllerError(
            name,
            f"controller {name!r}: cannot import module {module_name!r} "
            f"({type(err).__name__}{': ' + detail if detail else ''})",
        ) from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ControllerError(
                name, f"controller {name!r}: module {module_name!r} has no attribute {attr!r}"
            ) from None
    return obj


def _entry(name: str, target: str, factory: Any) -> ControllerEntry:
    if not callable(factory):
        raise ControllerError(
            name, f"controller {name!r}: {target} is a {type(factory).__name__}, not a callable factory"
        )
    kind = getattr(factory, "Params", None)
    if kind is not None and not (isinstance(kind, type) and dataclasses.is_dataclass(kind)):
        raise ControllerError(
            name, f"controller {name!r}: {target}.Params must be a dataclass type, got {kind!r}"
        )
    return ControllerEntry(name=name, target=target, factory=factory, params_type=kind)


def resolve(name: str) -> ControllerEntry:
    """Look ``name`` up (registered name, ``module:attr``, entry point; module notes).

    Parameters
    ----------
    name : str
        The controller name.

    Raises
    ------
    ControllerError
        Unknown name, a module that will not import, a missing attribute, a non-callable, or a
        ``Params`` that is not a dataclass.
    """
    if not isinstance(name, str) or not name.strip():
        raise ControllerError(str(name), f"controller name must be a non-empty string, got {name!r}")
    cached = _resolved.get(name)
    if cached is not None:
        return cached
    if name in _registered:
        target = _registered[name]
    elif ":" in name:
        target = name
    elif name in _entry_points():
        target = _entry_points()[name]
    else:
        raise _unknown(name)
    if isinstance(target, str):
        entry = _entry(name, target, _import_target(name, target))
    else:
        label = f"{getattr(target, '__module__', '?')}:{getattr(target, '__qualname__', repr(target))}"
        entry = _entry(name, label, target)
    _resolved[name] = entry
    return entry


def params_type(name: str) -> type | None:
    """The ``Params`` dataclass of controller ``name``'s factory, or None if it has none.

    Parameters
    ----------
    name : str
        Any name :func:`resolve` accepts.

    Raises
    ------
    ControllerError
        For a name :func:`resolve` cannot resolve (the message lists the known ones).
    """
    return resolve(name).params_type


@functools.cache
def _field_types(kind: type) -> dict[str, Any]:
    """Field name -> resolved annotation of dataclass ``kind``, once per process
    (``typing.get_type_hints`` costs ~0.2 ms a class, several ms per run of a sweep)."""
    try:
        hints = typing.get_type_hints(kind)
    except Exception:  # unresolvable annotations: fall back to the raw ones
        hints = {}
    return {f.name: hints.get(f.name, f.type) for f in dataclasses.fields(kind)}


def _unknown_keys(kind: type, table: Mapping[str, Any], loc: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """Keys of ``table`` that are no field of dataclass ``kind`` (recursing into sub-tables whose
    field is itself a dataclass): a plugin's plain dataclass would let pydantic ignore them."""
    fields = _field_types(kind)
    errors: list[dict[str, Any]] = []
    for key, value in table.items():
        if key not in fields:
            errors.append({"loc": (*loc, key), "msg": "Unexpected keyword argument",
                           "type": "unexpected_keyword_argument"})
        elif isinstance(value, Mapping) and isinstance(fields[key], type) and dataclasses.is_dataclass(fields[key]):
            errors += _unknown_keys(fields[key], value, (*loc, key))
    return errors


def resolve_params(name: str, params: object | Mapping[str, object] | None) -> object:
    """Controller ``name``'s parameters as its ``Params`` dataclass (None if it has none).

    Parameters
    ----------
    name : str
        Controller name.
    params : dataclass instance, mapping or None
        None gives the defaults; a mapping (e.g. a TOML table, nested for sub-tables) is
        validated with unknown keys rejected; an instance of :func:`params_type` passes through.

    Raises
    ------
    ControllerError
        Unknown name, wrong dataclass type, or a mapping that does not validate (the message
        names the field, e.g. ``controllers.proposed.chd.epsilon``; ``errors`` holds them all).
    """
    kind = params_type(name)
    if kind is None:
        if params is None or (isinstance(params, Mapping) and not params):
            return None
        raise ControllerError(
            name, f"controllers.{name}: this controller takes no parameters (its factory has no Params)",
            [{"loc": (), "msg": "this controller takes no parameters (its factory has no Params)",
              "type": "value_error"}],
        )
    return _validate(name, kind, params)


@functools.cache
def params_adapter(kind: type) -> pydantic.TypeAdapter[Any]:
    """The pydantic validator of a ``Params`` dataclass, built once per process (building one
    costs ~10 ms, a noticeable share of a short run in a sweep)."""
    return pydantic.TypeAdapter(kind)


def _validate(name: str, kind: type, params: object) -> object:
    if params is None:
        params = {}
    if isinstance(params, kind) and type(params) is kind:
        return params
    if isinstance(params, Mapping):
        table = dict(params)
        try:
            value = params_adapter(kind).validate_python(table)
        except pydantic.ValidationError as err:
            errors = [dict(e) for e in err.errors()]
        else:
            errors = _unknown_keys(kind, table)
            if not errors:
                return value
        lines = [
            f"controllers.{'.'.join(str(p) for p in (name, *e['loc']))}: {e['msg']}" for e in errors
        ]
        raise ControllerError(name, "; ".join(lines), errors)
    raise ControllerError(
        name, f"controller {name!r} takes {kind.__name__} or a mapping, got {type(params).__name__}"
    )


def check_controller(name: str, controller: object) -> Controller:
    """``controller`` if it satisfies the :class:`Controller` protocol, else a one-line error.

    Parameters
    ----------
    name : str
        The controller's name, for the message.
    controller : object
        What a factory returned.

    Raises
    ------
    ControllerError
        Missing ``name``/``signal_names``/``reset``/``step``, or signal names that are not a
        sequence of distinct strings.
    """
    missing = [a for a in ("name", "signal_names", "reset", "step") if not hasattr(controller, a)]
    if not missing:
        missing = [a for a in ("reset", "step") if not callable(getattr(controller, a))]
    if missing:
        raise ControllerError(
            name, f"controller {name!r}: {type(controller).__name__} does not satisfy "
            f"mms_twin.Controller (missing or not callable: {', '.join(missing)})",
        )
    signals = controller.signal_names  # type: ignore[attr-defined]
    if (isinstance(signals, str) or not all(isinstance(s, str) for s in signals)
            or len(set(signals)) != len(tuple(signals))):
        raise ControllerError(
            name, f"controller {name!r}: signal_names must be a tuple of distinct strings, got {signals!r}"
        )
    assert isinstance(controller, Controller)
    return controller


def make_controller(
    name: str,
    params: object | Mapping[str, object] | None,
    *,
    design: DesignModel,
    control_period: float,
    rng: np.random.Generator,
) -> Controller:
    """Build controller ``name``: resolve it, validate its parameters, call its factory.

    Parameters
    ----------
    name : str
        A built-in name, a registered name, ``module:attr`` or an entry-point name.
    params : dataclass instance, mapping or None
        Its parameters (see :func:`resolve_params`); None: the documented defaults.
    design : DesignModel
        Nominal plant the controller is designed with (load-referred).
    control_period : float
        s, > 0.
    rng : numpy.random.Generator
        Randomness of the controller (the WESN reservoirs), drawn once here: the same seed
        gives identical runs.

    Raises
    ------
    ControllerError
        Unknown name, invalid parameters, a factory that refuses the call (``TypeError`` or
        ``ValueError`` from it), or a result that does not satisfy the protocol.
    """
    return build_entry(resolve(name), params, design=design, control_period=control_period, rng=rng)


def factory_entry(name: str, factory: Callable[..., Any]) -> ControllerEntry:
    """A :class:`ControllerEntry` for a factory object that has no importable name (a class
    defined inside a function, say): what :func:`resolve` would give if it were registered.

    Parameters
    ----------
    name : str
        What messages and summaries call it.
    factory : callable
        The factory.

    Raises
    ------
    ControllerError
        Not callable, or a ``Params`` that is not a dataclass.
    """
    label = f"{getattr(factory, '__module__', '?')}:{getattr(factory, '__qualname__', repr(factory))}"
    return _entry(name, label, factory)


def build_entry(
    entry: ControllerEntry,
    params: object | Mapping[str, object] | None,
    *,
    design: DesignModel,
    control_period: float,
    rng: np.random.Generator,
) -> Controller:
    """Validate ``params`` against ``entry``'s ``Params``, call its factory, check the result.

    Parameters
    ----------
    entry : ControllerEntry
        From :func:`resolve` or :func:`factory_entry`.
    params : dataclass instance, mapping or None
        As for :func:`make_controller`.
    design : DesignModel
        Nominal plant.
    control_period : float
        s, > 0.
    rng : numpy.random.Generator
        The controller's randomness.

    Raises
    ------
    ControllerError
        As for :func:`make_controller`.
    """
    name = entry.name
    if entry.params_type is None:
        if params is not None and not (isinstance(params, Mapping) and not params):
            raise ControllerError(name, f"controllers.{name}: this controller takes no parameters "
                                  "(its factory has no Params)")
        resolved = None
    else:
        resolved = _validate(name, entry.params_type, params)
    try:
        controller = entry.factory(
            design=design, control_period=control_period, rng=rng, params=resolved
        )
    except (TypeError, ValueError) as err:
        detail = str(err).splitlines()[0] if str(err) else ""
        raise ControllerError(
            name, f"controller {name!r}: {entry.target}(design=..., control_period=..., rng=..., "
            f"params=...) failed: {type(err).__name__}{': ' + detail if detail else ''}",
        ) from err
    return check_controller(name, controller)


def default_params(name: str) -> dict[str, object]:
    """Controller ``name``'s defaults as a nested dict (what a scenario table may override;
    empty for a factory without ``Params``).

    Parameters
    ----------
    name : str
        Any name :func:`resolve` accepts.
    """
    kind = params_type(name)
    return {} if kind is None else dataclasses.asdict(kind())


__all__ = [
    "CONTROLLER_NAMES",
    "ENTRY_POINT_GROUP",
    "ControllerEntry",
    "ControllerError",
    "available_controllers",
    "check_controller",
    "build_entry",
    "default_params",
    "factory_entry",
    "make_controller",
    "params_type",
    "register_controller",
    "resolve",
    "resolve_params",
]
