"""The scenario key reference is generated from the schema and documents every key."""

from __future__ import annotations

from pathlib import Path

from mms_twin.run.schema_doc import rows, scenario_reference
from mms_twin.run.scenario import Scenario

DOC = Path(__file__).parents[1] / "docs" / "scenarios.md"


def test_committed_reference_is_what_the_schema_generates():
    assert DOC.read_text(encoding="utf-8") == scenario_reference(), (
        "docs/scenarios.md is stale: mms-twin validate --reference > docs/scenarios.md"
    )


def test_every_scenario_key_has_a_description():
    text = scenario_reference()
    missing = [line for line in text.splitlines() if line.startswith("| `") and line.endswith("|  |")]
    assert not missing, f"undocumented keys: {missing}"


def test_nested_keys_are_listed_with_their_full_path():
    keys = {key for key, _, _ in rows(Scenario)}
    assert {"plant.geometry.circular_backlash", "plant.friction_load.coulomb", "envelope.rho_inf"} <= keys
