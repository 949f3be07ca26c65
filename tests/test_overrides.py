"""Dotted-key overrides (run/overrides.py): set leaves, create tables, refuse bad paths."""

from __future__ import annotations

import pytest

from mms_twin.run.overrides import OverrideError, apply_overrides, parse_assignment


def test_an_override_replaces_one_leaf_and_leaves_the_input_alone():
    data = {"plant": {"geometry": {"circular_backlash": 5e-4, "load_teeth": 100}}, "duration": 10.0}
    out = apply_overrides(data, {"plant.geometry.circular_backlash": 1e-3, "duration": 3})
    assert out["plant"]["geometry"] == {"circular_backlash": 1e-3, "load_teeth": 100}
    assert out["duration"] == 3
    assert data["plant"]["geometry"]["circular_backlash"] == 5e-4  # a copy, not the caller's data


def test_missing_tables_are_created():
    assert apply_overrides({}, {"controllers.pid.kp": 2.0}) == {"controllers": {"pid": {"kp": 2.0}}}


def test_a_path_through_a_value_is_refused_naming_the_key():
    with pytest.raises(OverrideError, match=r"^duration\.x: duration is a value, not a table$"):
        apply_overrides({"duration": 1.0}, {"duration.x": 2})
    with pytest.raises(OverrideError, match="empty parts"):
        apply_overrides({}, {"plant..kind": "twin"})


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("duration=3", ("duration", 3)),
        ("plant.geometry.circular_backlash=1e-3", ("plant.geometry.circular_backlash", 1e-3)),
        ("reference.kind=scurve", ("reference.kind", "scurve")),
        ('reference.frequency="0.125"', ("reference.frequency", "0.125")),  # quoted: a string
        ("outputs.recording=false", ("outputs.recording", False)),
        ("faults=[]", ("faults", [])),
    ],
)
def test_values_are_read_as_toml(text, expected):
    assert parse_assignment(text) == expected


@pytest.mark.parametrize("text", ["duration", "=3", ""])
def test_an_assignment_needs_a_key_and_an_equals_sign(text):
    with pytest.raises(OverrideError, match="expected KEY=VALUE"):
        parse_assignment(text)
