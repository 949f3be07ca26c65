"""Controllers by name: their parameter types (with documented defaults) and a factory.

The scenario's ``[controllers.<name>]`` table validates into :func:`params_type` ``(name)`` (a
frozen dataclass with ``extra="forbid"``, nested dataclasses for the ``chd``/``fof``/``wesn_*``/
``bias`` sub-tables); :func:`make_controller` builds the controller from it.

=================  ===========================================  ==============================
name               what (docs/method.md §6)                          parameters
=================  ===========================================  ==============================
``pid``            one PID on the load error, anti-windup       :class:`PIDParams`
``dsc-fof``        §4 chain, first-order filters, WESN, no bias  :class:`DSCFOFParams`
``dsc-chd``        §4 chain, CHD, WESN, no bias                  :class:`DSCCHDParams`
``dsc-chd-cbias``  ``dsc-chd`` + constant opposed-pair bias      :class:`DSCCHDConstantBiasParams`
``proposed``       ``dsc-chd`` + adaptive switching PPF bias     :class:`ProposedParams`
=================  ===========================================  ==============================
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import pydantic

from mms_twin.control.base import Controller, DesignModel
from mms_twin.control.dsc import (
    DSCCHDConstantBiasParams,
    DSCCHDParams,
    DSCFOFParams,
    ProposedParams,
    make_dsc,
)
from mms_twin.control.pid import PIDController, PIDParams

CONTROLLER_NAMES: tuple[str, ...] = ("pid", "dsc-fof", "dsc-chd", "dsc-chd-cbias", "proposed")
"""Every controller :func:`make_controller` knows, in the order comparisons list them."""

_PARAMS_TYPES: dict[str, type] = {
    "pid": PIDParams,
    "dsc-fof": DSCFOFParams,
    "dsc-chd": DSCCHDParams,
    "dsc-chd-cbias": DSCCHDConstantBiasParams,
    "proposed": ProposedParams,
}


def _check_name(name: str) -> None:
    if name not in _PARAMS_TYPES:
        raise ValueError(
            f"unknown controller {name!r}; expected one of {', '.join(CONTROLLER_NAMES)}"
        )


def params_type(name: str) -> type:
    """The frozen-dataclass type of controller ``name``'s parameters.

    Parameters
    ----------
    name : str
        One of :data:`CONTROLLER_NAMES`.

    Raises
    ------
    ValueError
        For an unknown name (the message lists the valid ones).
    """
    _check_name(name)
    return _PARAMS_TYPES[name]


def resolve_params(name: str, params: object | Mapping[str, object] | None) -> object:
    """Controller ``name``'s parameters as its dataclass.

    Parameters
    ----------
    name : str
        Controller name.
    params : dataclass instance, mapping or None
        None gives the defaults; a mapping (e.g. a TOML table, nested for sub-tables) is
        validated with unknown keys rejected; an instance of :func:`params_type` passes through.

    Raises
    ------
    ValueError
        Unknown name, wrong dataclass type, or a mapping that does not validate (the message
        names the field, e.g. ``controllers.proposed.chd.epsilon``).
    """
    kind = params_type(name)
    if params is None:
        return kind()
    if isinstance(params, kind) and type(params) is kind:
        return params
    if isinstance(params, Mapping):
        try:
            return pydantic.TypeAdapter(kind).validate_python(dict(params))
        except pydantic.ValidationError as err:
            lines = []
            for item in err.errors():
                where = ".".join(str(part) for part in item["loc"])
                lines.append(f"controllers.{name}.{where}: {item['msg']}")
            raise ValueError("; ".join(lines)) from None
    raise ValueError(
        f"controller {name!r} takes {kind.__name__} or a mapping, got {type(params).__name__}"
    )


def make_controller(
    name: str,
    params: object | Mapping[str, object] | None,
    *,
    design: DesignModel,
    control_period: float,
    rng: np.random.Generator,
) -> Controller:
    """Build controller ``name``.

    Parameters
    ----------
    name : str
        One of :data:`CONTROLLER_NAMES`.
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
    ValueError
        Unknown name or invalid parameters.
    """
    resolved = resolve_params(name, params)
    if name == "pid":
        assert isinstance(resolved, PIDParams)
        return PIDController(resolved, design=design, control_period=control_period)
    assert isinstance(resolved, DSCFOFParams | DSCCHDParams)
    return make_dsc(name, resolved, design=design, control_period=control_period, rng=rng)


def default_params(name: str) -> dict[str, object]:
    """Controller ``name``'s defaults as a nested dict (what a scenario table may override).

    Parameters
    ----------
    name : str
        One of :data:`CONTROLLER_NAMES`.
    """
    return dataclasses.asdict(params_type(name)())


__all__ = [
    "CONTROLLER_NAMES",
    "default_params",
    "make_controller",
    "params_type",
    "resolve_params",
]
