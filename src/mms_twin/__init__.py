"""mms-twin: a MuJoCo digital twin of a four-motor servomechanism with contact backlash.

Rooms, with dependencies pointing one way only (``control`` and ``plant`` -> ``io`` -> ``run``
-> ``cli``)::

    interface.py  Measurement, Reference, ControlOutput, the motor count (imports nothing of ours)
    control/      pure numpy controllers, their registry and tick cost (never imports MuJoCo)
    plant/        gear-train geometry -> MJCF, the MuJoCo twin, the lumped model, identification
    io/           the trace schema and buffer, metrics, result files, Rerun sink, comparison report
    run/          scenario schema and overrides, references, faults, the closed loop, runner,
                  compare, bench, the Python API
    data/         package data read through importlib.resources: the default rig's identified
                  parameters and the default scenario
    cli.py        the ``mms-twin`` command

The method is in docs/method.md, the plant in docs/plant.md, the stable contracts (file names,
CLI, summary keys, exit codes) in docs/contracts.md.

The stable path for outside code (docs/contracts.md, "Python") is this package itself:
:func:`load_scenario`, :func:`simulate` and :class:`Result` (with :class:`CheckFailed`,
:class:`ScenarioError`, :class:`ControllerError`, :func:`register_controller`); the controller interface
:class:`Measurement`, :class:`Reference`, :class:`ControlOutput`, :class:`DesignModel`,
:class:`Controller`; :data:`N_MOTORS`, :data:`MOTOR_NAMES`, :data:`LOAD_NAME`. Every name is
imported on first use, so ``import mms_twin`` itself loads nothing (no numpy, no MuJoCo).
"""

from __future__ import annotations

import importlib

TYPE_CHECKING = False  # ``typing`` itself costs more to import than this whole module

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
    "register_controller": "mms_twin.control.registry",
    "ControllerError": "mms_twin.control.registry",
    "ScenarioError": "mms_twin.run.scenario",
}

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from typing import Any

    from mms_twin.control.base import Controller, DesignModel
    from mms_twin.control.registry import ControllerError, register_controller
    from mms_twin.interface import (
        LOAD_NAME,
        MOTOR_NAMES,
        N_MOTORS,
        ControlOutput,
        Measurement,
        Reference,
    )
    from mms_twin.run.api import CheckFailed, Result, load_scenario, simulate
    from mms_twin.run.scenario import ScenarioError


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


# --- Gymnasium: register "mms_twin/MMSTwin-v0" without importing gymnasium ourselves -----------

GYM_ENV_ID = "mms_twin/MMSTwin-v0"
_GYM_ENTRY_POINT = "mms_twin.run.gym_env:MMSTwinEnv"


def _register_gym(gymnasium: Any) -> None:
    """Register the env id with a string entry point (the env module loads on ``make``)."""
    try:
        if GYM_ENV_ID not in gymnasium.registry:
            gymnasium.register(id=GYM_ENV_ID, entry_point=_GYM_ENTRY_POINT)
    except Exception:  # an incompatible gymnasium must not break ``import mms_twin``
        pass


def _install_gym_hook() -> None:
    """Register now if gymnasium is imported, else as soon as it is (a one-shot import hook)."""
    import sys

    if "gymnasium" in sys.modules:
        _register_gym(sys.modules["gymnasium"])
        return
    # duck-typed finder and loader: importlib.abc would pull in importlib.resources at import

    class _Loader:
        def __init__(self, loader: Any) -> None:
            self._loader = loader

        def __getattr__(self, name: str) -> Any:  # resources, get_code, ... of the real loader
            return getattr(self._loader, name)

        def create_module(self, spec: Any) -> Any:
            return self._loader.create_module(spec)

        def exec_module(self, module: Any) -> None:
            self._loader.exec_module(module)
            _register_gym(module)

    class _Finder:
        def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> Any:
            if fullname != "gymnasium":
                return None
            sys.meta_path.remove(self)
            import importlib.util

            spec = importlib.util.find_spec(fullname)  # every other finder (editable installs too)
            if spec is not None and spec.loader is not None:
                spec.loader = _Loader(spec.loader)
            return spec

    if not any(type(f).__name__ == "_Finder" and f.__module__ == __name__ for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())


_install_gym_hook()


__all__ = sorted(_EXPORTS)
