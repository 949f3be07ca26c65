"""``mms-twin bench``: speed on this machine, as ratios measured in one run.

Absolute figures depend on the machine and its load; the ratios (closed loop against bare
physics, controller tick against one control period of twin physics) are what to compare
between versions. Nothing here is asserted in tests.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from importlib import resources
from pathlib import Path

import numpy as np

from mms_twin.data import DEFAULT_SCENARIO
from mms_twin.run.build import build_controller, design_model, make_plant, seeds
from mms_twin.run.loop import Signals, run_loop
from mms_twin.run.runner import sample_signals
from mms_twin.run.scenario import Scenario, load_scenario


def _scenario(seconds: float, controller: str, kind: str = "twin") -> Scenario:
    """The default scenario (package data, a copy of ``scenarios/paper_sine.toml``) cut to
    ``seconds``, on ``kind`` of plant and run by ``controller``."""
    with resources.as_file(DEFAULT_SCENARIO) as path:
        base = load_scenario(path)
    plant = base.plant.model_copy(update={"kind": kind})
    return base.model_copy(update={"duration": seconds, "plant": plant}).with_controller(controller)


REPEATS = 3
"""Each figure is the best of this many runs: the least disturbed by other load."""


def _open_loop_period(scenario: Scenario) -> float:
    """Seconds of wall time per control period of the plant alone (reversing torque)."""
    plant = make_plant(scenario)
    n = scenario.n_ticks
    t = np.arange(n) * scenario.control_period
    torques = [np.full(4, v) for v in 0.3 * scenario.plant.torque_limit * np.sign(np.sin(2 * np.pi * 2.0 * t))]
    best = np.inf
    for _ in range(REPEATS):
        plant.reset(np.random.default_rng(0))
        plant.step(torques[0])  # compiled kernels load on first use: keep that out of the figure
        start = time.perf_counter()
        for torque in torques:
            plant.step(torque)
        best = min(best, (time.perf_counter() - start) / n)
    return best


def _closed_loop_period(scenario: Scenario):
    """Best wall time per tick of the whole closed loop (sensors, controller, trace), and the
    trace of that run."""
    plant_rng, ctrl_rng = seeds(scenario)
    plant = make_plant(scenario)
    controller = build_controller(scenario, rng=ctrl_rng)
    signals = sample_signals(scenario)
    warm = Signals(*(getattr(signals, f.name)[:5] for f in dataclasses.fields(Signals)))
    run_loop(plant, controller, warm, rng=np.random.default_rng(0))
    best, result = np.inf, None
    for _ in range(REPEATS):
        start = time.perf_counter()
        result = run_loop(plant, controller, signals, rng=seeds(scenario)[0])
        best = min(best, (time.perf_counter() - start) / max(result.ticks, 1))
    return best, result


def bench(*, seconds: float = 2.0, controller: str = "proposed") -> str:
    """Measure and format the figures (one run, same process, same load)."""
    from mms_twin.control.bench import tick_cost
    from mms_twin.io.rerun_sink import RerunSink
    from mms_twin.plant.model_tools import bare_physics_rate

    scenario = _scenario(seconds, controller)
    period = scenario.control_period
    geometry = scenario.plant.geometry
    substeps = int(round(period / geometry.physics_timestep))

    bare = max((bare_physics_rate(geometry, seconds=seconds) for _ in range(REPEATS)),
               key=lambda r: r["steps_per_second"])
    bare_period = substeps / bare["steps_per_second"]
    twin_period = _open_loop_period(scenario)
    closed_period, result = _closed_loop_period(scenario)
    design = design_model(scenario)
    ctrl_tick = tick_cost(controller, n_ticks=2000, repeats=REPEATS, design=design)

    trace = result.trace
    with tempfile.TemporaryDirectory() as tmp:
        sink = RerunSink(recording_path=Path(tmp) / "bench.rrd", backlash_half_width=design.backlash_half_width,
                         model=getattr(make_plant(scenario), "model", None))
        start = time.perf_counter()
        sink.send_chunk(trace.as_dict())
        sink.close()
        record_tick = (time.perf_counter() - start) / max(len(trace), 1)

    lumped = _scenario(seconds, controller, kind="lumped")
    lumped_open = _open_loop_period(lumped)
    lumped_closed, _ = _closed_loop_period(lumped)

    rows = [
        ("bare mj_step", f"{bare['steps_per_second']:,.0f} steps/s", f"{bare['real_time_factor']:.2f}x real time"),
        ("twin plant, open loop", f"{twin_period * 1e6:.0f} us/period", f"{period / twin_period:.2f}x real time"),
        (f"closed loop twin + {controller}", f"{closed_period * 1e6:.0f} us/tick", f"{period / closed_period:.2f}x real time"),
        (f"{controller} tick alone", f"{ctrl_tick * 1e6:.1f} us/tick", f"{ctrl_tick / twin_period:.1%} of a twin period"),
        ("Rerun recording", f"{record_tick * 1e6:.1f} us/tick", f"{record_tick / twin_period:.1%} of a twin period"),
        ("lumped plant, open loop", f"{lumped_open * 1e6:.1f} us/period", f"{period / lumped_open:.1f}x real time"),
        (f"closed loop lumped + {controller}", f"{lumped_closed * 1e6:.1f} us/tick", f"{period / lumped_closed:.1f}x real time"),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [
        f"mms-twin bench: {seconds:g} s simulated per figure, control period {period * 1e3:g} ms, "
        f"physics timestep {geometry.physics_timestep * 1e3:g} ms ({substeps} substeps); "
        f"best of {REPEATS} runs each",
    ]
    lines += [f"  {a:<{width}}  {b:>18}  {c}" for a, b, c in rows]
    lines += [
        "ratios (the figures to compare between versions; absolute times vary with machine load):",
        f"  closed loop / bare physics per control period: {closed_period / bare_period:.2f}",
        f"  closed loop / twin plant alone:                {closed_period / twin_period:.2f}",
        f"  {controller} tick / twin physics period:        {ctrl_tick / twin_period:.3f}",
    ]
    return "\n".join(lines)
