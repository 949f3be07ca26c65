"""mms-twin: a MuJoCo digital twin of a four-motor servomechanism with contact backlash.

Rooms, with dependencies pointing one way only::

    interface.py  Measurement, Reference, ControlOutput, the motor count (imports nothing of ours)
    control/      pure numpy controllers (never imports MuJoCo)
    plant/        gear-train geometry -> MJCF, the MuJoCo twin, the lumped model
    io/           trace buffers, result files, Rerun sink, reports
    run/          scenario schema, references, the closed loop, faults, the Python API
    cli.py        the ``mms-twin`` command

The stable path for outside code (docs/contracts.md, "Python") is this package itself:
:func:`load_scenario`, :func:`simulate` and :class:`Result`; the controller interface
:class:`Measurement`, :class:`Reference`, :class:`ControlOutput`, :class:`DesignModel`,
:class:`Controller`; :data:`N_MOTORS`, :data:`MOTOR_NAMES`, :data:`LOAD_NAME`. Every name is
imported on first use, so ``import mms_twin`` itself loads nothing (no numpy, no MuJoCo).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    "N_MOTORS": "mms_twin.interface",
    "MOTOR_NAMES": "mms_twin.interface",
    "LOAD_NAME": "mms_twin.interface",
    "Measurement": "mms_twin.interface",
    "Reference": "mms_twin.interface",
    "ControlOutput": "mms_twin.interface",
    "DesignModel": "mms_twin.control.base",
    "Controller": "mms_twin.control.base",
    "load_scenario": "mms_twin.run.api",
    "simulate": "mms_twin.run.api",
    "Result": "mms_twin.run.api",
    "CheckFailed": "mms_twin.run.api",
}

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from mms_twin.control.base import Controller, DesignModel
    from mms_twin.interface import (
        LOAD_NAME,
        MOTOR_NAMES,
        N_MOTORS,
        ControlOutput,
        Measurement,
        Reference,
    )
    from mms_twin.run.api import CheckFailed, Result, load_scenario, simulate


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


__all__ = sorted(_EXPORTS)
