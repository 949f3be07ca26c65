"""Dotted-key overrides of scenario data: ``plant.geometry.circular_backlash = 1e-3``.

One mechanism serves ``mms-twin run --set KEY=VALUE``, ``mms_twin.load_scenario(path, **overrides)``
and the ``[grid]`` of a sweep file: each override replaces one leaf of the raw scenario mapping
*before* validation, so an overridden value is checked exactly like the same value in a file, with
the same one-line error naming the key.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Mapping
from typing import Any

__all__ = ["OverrideError", "apply_overrides", "parse_assignment"]


class OverrideError(ValueError):
    """A malformed override; ``key`` is the dotted key (or the raw text) it concerns."""

    def __init__(self, key: str, expected: str) -> None:
        self.key, self.expected = key, expected
        super().__init__(f"{key}: {expected}")


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"a.b.c=VALUE"`` -> ``("a.b.c", value)``, VALUE read as a TOML value.

    A VALUE that is not valid TOML (``sinus``, ``paper run``) is taken as a string, so
    ``--set reference.kind=scurve`` needs no quotes; ``"0.125"`` in quotes stays a string and is
    then refused by the schema where a number is expected.

    Raises
    ------
    OverrideError
        Without ``=``, or with an empty key.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise OverrideError(text, "expected KEY=VALUE, e.g. plant.geometry.circular_backlash=1e-3")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of ``data`` with each dotted key of ``overrides`` set to its value.

    Intermediate tables are created when missing (``controllers.pid.kp`` on a file without a
    ``[controllers.pid]`` table). Keys are not checked here: an unknown key reaches the schema,
    which rejects it with its usual message.

    Raises
    ------
    OverrideError
        When a key's path runs through a value that is not a table (``duration.x``), or a key has
        an empty part (``plant..kind``).
    """
    out = copy.deepcopy(dict(data))
    for key, value in overrides.items():
        parts = key.split(".")
        if any(not p for p in parts):
            raise OverrideError(key, "a dotted key must not have empty parts")
        node: dict[str, Any] = out
        for depth, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                prefix = ".".join(parts[: depth + 1])
                raise OverrideError(key, f"{prefix} is a value, not a table")
            node = child
        node[parts[-1]] = copy.deepcopy(value)
    return out
