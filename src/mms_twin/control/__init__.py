"""Controllers: pure numpy, no MuJoCo. They see only what a rig's controller sees.

``control.base`` holds the interface (:class:`Measurement`, :class:`Reference`,
:class:`ControlOutput`, :class:`DesignModel`, :class:`Controller`); each block of the method
(CHD, WESN, PPF, bias torque) is a module of its own; :func:`make_controller` looks controllers
up by name in the open registry (built-ins, ``module:attr`` plugins, entry points).
"""

from __future__ import annotations

import importlib
from typing import Any

# Re-exported lazily, so importing the interface (``control.base``) does not build the
# controllers (numba) first.
_EXPORTS = {
    "CONTROLLER_NAMES": "registry",
    "ControllerError": "registry",
    "available_controllers": "registry",
    "register_controller": "registry",
    "make_controller": "registry",
    "params_type": "registry",
    "resolve_params": "registry",
    "tick_cost": "bench",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
