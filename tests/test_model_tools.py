"""model check/export/bench helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import DEFAULT_MODEL_PATH, to_xml
from mms_twin.plant.model_tools import bare_physics_rate, check, export


REPO = Path(__file__).resolve().parents[1]


def test_check_reports_ratio_and_committed_file(monkeypatch) -> None:
    monkeypatch.chdir(REPO)
    text = check()
    assert "matches the generator" in text and "ratio 5.0" in text


def test_check_outside_a_checkout_uses_the_generator_and_refuses_a_stale_copy(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert "not a checkout); generator used" in check(seconds=0.05)
    stale = tmp_path / DEFAULT_MODEL_PATH
    stale.parent.mkdir()
    stale.write_text(to_xml(GearTrainSpec()).replace("mms4", "mms4-edited", 1))
    with pytest.raises(RuntimeError, match=r"models/mms4\.xml differs from the generator output"):
        check(seconds=0.05)


def test_check_other_geometry_skips_the_committed_file() -> None:
    text = check(GearTrainSpec(circular_backlash=1e-3), seconds=0.1)
    assert "committed" not in text and "free play 2α = 4 mrad" in text


def test_export_writes_the_generator_output(tmp_path) -> None:
    path = export(tmp_path / "m.xml")
    assert path.read_text() == to_xml(GearTrainSpec()) == (REPO / DEFAULT_MODEL_PATH).read_text()


def test_bare_rate_is_positive_and_consistent() -> None:
    rate = bare_physics_rate(seconds=0.05)
    assert rate["steps_per_second"] > 0
    assert rate["real_time_factor"] == pytest.approx(rate["steps_per_second"] * rate["physics_timestep"])
    assert rate["mean_contacts"] > 0


@pytest.mark.slow
def test_render_draws_the_gear_train_headless(tmp_path):
    """`mms-twin model render` in a fresh process (MuJoCo picks its GL backend at import)."""
    import subprocess
    import sys

    from matplotlib.image import imread

    out = tmp_path / "gears.png"
    env = {k: v for k, v in os.environ.items() if k not in {"DISPLAY", "MUJOCO_GL"}}
    proc = subprocess.run(
        [sys.executable, "-m", "mms_twin.cli", "model", "render", "--out", str(out), "--width", "160", "--height", "120"],
        capture_output=True, text=True, env=env, timeout=120,
    )
    # Mesa's EGL is installed by .ci/run: without it this fails rather than skips
    assert proc.returncode == 0, proc.stderr
    image = imread(out)
    assert image.shape[:2] == (120, 160)
    # not a blank frame: the gears are lit, the background is dark
    assert image[..., :3].std() > 0.05


def test_check_says_which_model_it_drove() -> None:
    assert "24 geoms (gear proxies" in check(seconds=0.05)
    # with a contact margin the tooth model, and why
    assert "geoms (every tooth a geom: contact_margin is 1e-05 m" in check(GearTrainSpec(contact_margin=1e-5), seconds=0.05)
