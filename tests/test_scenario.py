"""Scenario schema: every shipped file validates, unknown keys and bad values are refused with
file, field and rule named, and a resolved scenario round-trips."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest

from mms_twin.control.registry import CONTROLLER_NAMES, params_type
from mms_twin.run.scenario import ScenarioError, load_scenario, parse_scenario

SCENARIOS = sorted((Path(__file__).parents[1] / "scenarios").glob("*.toml"))


def test_there_are_scenarios_and_one_default():
    names = {p.stem for p in SCENARIOS}
    assert {"paper_sine", "scurve_positioning", "load_disturbance", "wide_backlash", "noisy_encoder"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_shipped_scenario_validates_and_says_what_it_shows(path):
    scenario = load_scenario(path)
    assert scenario.name == path.stem
    assert path.read_text().lstrip().startswith("#"), "each scenario opens with a comment saying what it shows"


def _leaves(table, prefix=()):
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _leaves(value, (*prefix, key))
        else:
            yield (*prefix, key), value


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_each_controller_table_reaches_the_parameters_and_the_rest_stays_default(path):
    scenario = load_scenario(path)
    tables = tomllib.loads(path.read_text())["controllers"]
    for name in CONTROLLER_NAMES:
        params = scenario.controller_params(name)
        assert type(params) is params_type(name)
        table = dict(_leaves(tables.get(name, {})))
        defaults = dict(_leaves(dataclasses.asdict(params_type(name)())))
        for key, value in _leaves(dataclasses.asdict(params)):
            expected = table.get(key, defaults[key])
            assert value == (tuple(expected) if isinstance(expected, list) else expected), (name, key)
    assert scenario.controller_params() == scenario.controller_params(scenario.controller)


def test_the_packaged_default_scenario_is_scenarios_paper_sine():
    from mms_twin.data import DEFAULT_SCENARIO

    assert DEFAULT_SCENARIO.read_text() == (SCENARIOS[0].parent / "paper_sine.toml").read_text(), (
        "src/mms_twin/data/paper_sine.toml must be a copy of scenarios/paper_sine.toml"
    )


@pytest.mark.parametrize(
    "section",
    ["", "plant", "plant.geometry", "plant.friction_load", "plant.disturbance", "plant.sensors",
     "design", "reference", "envelope", "outputs", "check"],
)
def test_an_unknown_key_in_any_section_is_an_error_naming_it(section):
    data: dict = {"name": "x"}
    node = data
    for part in filter(None, section.split(".")):
        node = node.setdefault(part, {})
    if section == "reference":
        node["kind"] = "sine"
    node["bogus_key"] = 1
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, source="x.toml")
    field = f"{section}.bogus_key" if section else "bogus_key"
    assert str(err.value).startswith(f"x.toml: {field}: unknown key")


def test_an_unknown_key_in_a_controller_table_is_an_error():
    with pytest.raises(ScenarioError, match=r"x.toml: controllers.proposed.bogus: unknown key"):
        parse_scenario({"name": "x", "controllers": {"proposed": {"bogus": 1}}}, source="x.toml")


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"controller": "lqr"}, r"x.toml: controller: unknown controller 'lqr'; expected one of pid, .* or a plugin as module:attr"),
        ({"duration": -1.0}, r"x.toml: duration: must be > 0, got -1.0"),
        ({"control_period": 1.3e-3}, r"x.toml: control_period: must be a whole multiple of plant.geometry.physics_timestep=0.0005 s, got 0.0013"),
        ({"reference": {"kind": "square"}}, r"x.toml: reference: unknown kind"),
        ({"envelope": {"rho0": 1e-3, "rho_inf": 2e-3}}, r"x.toml: envelope: must have rho0 >= rho_inf > 0"),
        ({"faults": [{"kind": "motor_loss", "start": 1.0, "motor": "motor9"}]}, r"x.toml: faults\[0\].motor: must be one of"),
        ({"plant": {"kind": "rig"}}, r"x.toml: plant.kind: must be one of 'twin', 'lumped', got the string 'rig'"),
    ],
)
def test_bad_values_name_the_field_and_the_rule(data, message):
    with pytest.raises(ScenarioError, match=message):
        parse_scenario({"name": "x", **data}, source="x.toml")


def test_bad_toml_and_missing_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = = 3\n")
    with pytest.raises(ScenarioError, match=r"bad.toml: not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match=r"nope.toml: no such file"):
        load_scenario(tmp_path / "nope.toml")


def test_resolved_scenario_round_trips_through_a_summary(tmp_path):
    scenario = load_scenario(SCENARIOS[0])
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"scenario": scenario.resolved()}))
    again = load_scenario(summary)
    assert again.resolved() == scenario.resolved()
    assert again.controller_params() == scenario.controller_params()


def test_defaults_fill_every_section():
    scenario = parse_scenario({"name": "x"})
    resolved = scenario.resolved()
    for key in ("plant", "design", "reference", "envelope", "controllers", "outputs", "check"):
        assert key in resolved
    assert resolved["controllers"].keys() == {"proposed"}
