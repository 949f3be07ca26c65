"""Files the package reads at run time, shipped inside it (package data).

Read them through these :mod:`importlib.resources` handles, never through a path relative to the
source checkout: an installed wheel (a Dask worker, a user's CI) has no checkout.

``mms4.identified.json``
    The default rig's lumped parameters, identified on the twin (:mod:`mms_twin.plant.identify`);
    the single copy, rewritten by ``mms-twin model identify --write``.
``mms4_baseline.xml``
    The default model as it was before the speed work, frozen (never regenerated): what
    ``mms-twin bench`` times the current model against.
``paper_sine.toml``
    The default scenario, the one ``mms-twin bench`` measures; a copy of
    ``scenarios/paper_sine.toml`` that a test keeps identical.
"""

from __future__ import annotations

from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

IDENTIFIED_PARAMETERS: Traversable = resources.files(__name__) / "mms4.identified.json"
"""The default rig's identified parameters (JSON of :class:`~mms_twin.plant.identify.IdentificationReport`)."""

BASELINE_MODEL: Traversable = resources.files(__name__) / "mms4_baseline.xml"
"""The frozen pre-speed-work default model (MJCF)."""

DEFAULT_SCENARIO: Traversable = resources.files(__name__) / "paper_sine.toml"
"""The default scenario (TOML), ``scenarios/paper_sine.toml``."""


def on_disk(resource: Traversable) -> Path:
    """The file behind ``resource`` as a path on disk, to write it.

    Raises
    ------
    OSError
        If the package is not installed as files (e.g. imported from a zip archive); the
        message says to pass an explicit path instead.
    """
    if isinstance(resource, Path):
        return resource
    raise OSError(f"{resource}: the package is not installed as files on disk; pass an explicit path")


__all__ = ["DEFAULT_SCENARIO", "IDENTIFIED_PARAMETERS", "on_disk"]
