"""The adaptive PPF bias on the twin (docs/method.md §5): the engagement funnel holds while the
bias is on, and the bias impulse does not rest on knowing the backlash α exactly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mms_twin.run.runner import run_scenario
from mms_twin.run.scenario import load_scenario, parse_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
DURATION = 4.0  # s: the start, where a wrong α cost most, and the reversals at 1 and 3 s


def _run(stem, tmp_path):
    data = load_scenario(SCENARIOS / f"{stem}.toml").resolved()
    data.update(duration=DURATION, controller="proposed")
    data["outputs"].update(recording=False)
    outcome = run_scenario(parse_scenario(data), out_dir=tmp_path / stem, quiet=True)
    assert outcome.summary["termination"] == "completed", outcome.summary["message"]
    return outcome


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bias")
    return {stem: _run(stem, tmp) for stem in
            ("paper_sine", "paper_sine_alpha_low", "paper_sine_alpha_high")}


@pytest.mark.slow
def test_engagement_funnel_holds_at_every_tick_while_the_bias_is_on(runs):
    for stem, outcome in runs.items():
        trace = outcome.trace
        on = np.asarray(trace["ctrl.bias_active"]) > 0
        assert on.sum() > 0.1 * on.size, stem  # it does switch on
        assert np.all(np.asarray(trace["ctrl.bias_outside_funnel"])[on] == 0.0), stem


@pytest.mark.slow
def test_bias_impulse_stays_within_1_5x_of_nominal_with_alpha_off_by_20_percent(runs):
    nominal = runs["paper_sine"].summary["metrics"]["bias_impulse"]
    assert nominal > 0
    for stem in ("paper_sine_alpha_low", "paper_sine_alpha_high"):
        impulse = runs[stem].summary["metrics"]["bias_impulse"]
        assert impulse < 1.5 * nominal, (stem, impulse, nominal)
        assert impulse > nominal / 1.5, (stem, impulse, nominal)
