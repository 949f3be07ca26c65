"""model check/export/bench helpers."""

from __future__ import annotations

import pytest

from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import DEFAULT_MODEL_PATH, to_xml
from mms_twin.plant.model_tools import bare_physics_rate, check, export


def test_check_reports_ratio_and_committed_file() -> None:
    text = check()
    assert "matches the generator" in text and "ratio 5.0" in text


def test_check_other_geometry_skips_the_committed_file() -> None:
    text = check(GearTrainSpec(circular_backlash=1e-3), seconds=0.1)
    assert "committed" not in text and "backlash 4 mrad" in text


def test_export_writes_the_generator_output(tmp_path) -> None:
    path = export(tmp_path / "m.xml")
    assert path.read_text() == to_xml(GearTrainSpec()) == DEFAULT_MODEL_PATH.read_text()


def test_bare_rate_is_positive_and_consistent() -> None:
    rate = bare_physics_rate(seconds=0.05)
    assert rate["steps_per_second"] > 0
    assert rate["real_time_factor"] == pytest.approx(rate["steps_per_second"] * rate["physics_timestep"])
    assert rate["mean_contacts"] > 0
