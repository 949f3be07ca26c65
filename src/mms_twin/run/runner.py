"""One scenario run end to end: build, loop, metrics, result files, recording.

:func:`run_scenario` is what ``mms-twin run`` calls. It writes ``summary.json``,
``trace.parquet``, ``recording.rrd`` and ``quicklook.png`` into the output directory
(docs/contracts.md; ``[outputs]`` switches each but the summary off), keeps
what was recorded when the plant diverges, and returns a :class:`RunOutcome` whose ``exit_code``
follows the CLI contract (0 ok, 1 envelope violated under ``check``, 3 diverged; 130 when
stopped by Ctrl-C, with the rows recorded until then written as for a divergence).
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mms_twin.io.metrics import SETTLE_BAND_FRACTION, compute_metrics, step_responses
from mms_twin.io.results import SUMMARY_FILE, TRACE_FILE, versions, write_json, write_trace
from mms_twin.run.build import build_controller, design_model, make_plant, seeds
from mms_twin.run.faults import FaultSchedule
from mms_twin.run.loop import LoopResult, Signals, Termination, run_loop
from mms_twin.run.progress import Progress
from mms_twin.run.scenario import Scenario

EXIT_OK, EXIT_ENVELOPE, EXIT_INVALID, EXIT_DIVERGED = 0, 1, 2, 3
EXIT_INTERRUPTED = 130  # the shell's convention for a run stopped by Ctrl-C (SIGINT)


@dataclasses.dataclass(frozen=True)
class RunOutcome:
    """Result of :func:`run_scenario`: the summary written, where, and the exit code.

    ``sink`` is the Rerun sink of the run (closed), or ``None``; with ``web`` its server still
    serves the run until ``sink.stop_serving()``.
    """

    summary: dict[str, Any]
    out_dir: Path
    exit_code: int
    trace: dict[str, np.ndarray]
    sink: Any = None


def sample_signals(scenario: Scenario) -> Signals:
    """Reference and envelope on the control grid t_k = k·T, k = 0..n_ticks−1."""
    t = np.arange(scenario.n_ticks) * scenario.control_period
    angle, velocity, acceleration = scenario.reference.sample(t)
    env = scenario.envelope
    return Signals(
        time=t,
        reference_angle=angle,
        reference_velocity=velocity,
        reference_acceleration=acceleration,
        envelope=env.sample(t),
    )


def _view_model(plant, scenario: Scenario):
    """The MuJoCo model to draw in the 3D view: the twin's own, or for the lumped plant the
    model built from the same geometry (display only; it steps nothing)."""
    model = getattr(plant, "model", None)
    if model is None:
        from mms_twin.plant.mjcf import build_model

        model = build_model(scenario.plant.geometry)
    return model


def _bound_checks(scenario: Scenario, metrics: dict[str, float]) -> dict[str, dict[str, Any]]:
    bounds = {
        "rms_error": scenario.check.max_rms_error,
        "max_abs_error": scenario.check.max_abs_error,
        "reversal_peak_error": scenario.check.max_reversal_peak_error,
    }
    return {
        key: {"value": metrics[key], "bound": bound, "ok": bool(metrics[key] <= bound)}
        for key, bound in bounds.items()
        if bound is not None
    }


def _recording_properties(scenario: Scenario, metrics: dict[str, Any], termination: str) -> dict[str, dict[str, Any]]:
    """What the Rerun recording says about itself: scenario, controller, headline and all metrics."""
    import json

    params = scenario.resolved()["controllers"].get(scenario.controller, {})
    return {
        "scenario": {
            "name": scenario.name, "description": scenario.description, "plant": scenario.plant.kind,
            "seed": scenario.seed, "duration_s": scenario.duration,
            "reference": scenario.reference.kind, "termination": termination,
            "resolved_json": json.dumps(scenario.resolved(), sort_keys=True),
        },
        "controller": {"name": scenario.controller, "params_json": json.dumps(params, sort_keys=True)},
        "metrics": {k: (float(v) if v is not None else None) for k, v in metrics.items()},
    }  # fmt: skip


def run_scenario(
    scenario: Scenario,
    *,
    out_dir: str | Path,
    spawn: bool = False,
    connect_url: str | None = None,
    web: bool = False,
    check: bool = False,
    quiet: bool = False,
    command: str | None = None,
) -> RunOutcome:
    """Run ``scenario`` and write its result files into ``out_dir`` (created if needed)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plant_rng, controller_rng = seeds(scenario)
    plant = make_plant(scenario)
    design = design_model(scenario)
    controller = build_controller(scenario, rng=controller_rng)
    signals = sample_signals(scenario)

    sink = None
    if scenario.outputs.recording or spawn or connect_url or web:
        from mms_twin.io.rerun_sink import RerunSink  # rerun import is slow: only when used

        sink = RerunSink(
            recording_path=out_dir / "recording.rrd" if scenario.outputs.recording else None,
            spawn=spawn,
            connect_url=connect_url,
            backlash_half_width=design.backlash_half_width,
            model=_view_model(plant, scenario),
            display_rate=scenario.outputs.display_rate,
            recording_id=f"{scenario.name}-{scenario.controller}-seed{scenario.seed}",
            web=web,
        )
        # Live viewers are optional: say once why one is missing, or where it is, and go on.
        if sink.viewer_error:
            print(f"mms-twin: warning: {sink.viewer_error}; the run goes on without it", file=sys.stderr)
        if sink.viewer is not None:
            print(f"live view: Rerun viewer at {sink.viewer.url} (pid {sink.viewer.process.pid})", file=sys.stderr)
        if sink.web_url:
            print(f"live view: open {sink.web_url} in a browser", file=sys.stderr)
    progress = Progress(scenario.duration, label=f"{scenario.name}:{scenario.controller}", quiet=quiet)

    def on_chunk(trace, start: int, stop: int) -> None:
        if sink is not None:
            sink.send_chunk(trace.as_dict(start, stop))
        progress.update(stop * scenario.control_period)

    # live viewers want frequent chunks; a file only needs few
    chunk_ticks = 200 if (spawn or connect_url or web) else 2000
    wall_start = time.perf_counter()
    result: LoopResult = run_loop(
        plant, controller, signals, rng=plant_rng, faults=FaultSchedule(scenario.faults),
        on_chunk=on_chunk, chunk_ticks=chunk_ticks,
    )
    loop_time = time.perf_counter() - wall_start
    progress.close()

    trace = result.trace.as_dict()
    metrics = compute_metrics(
        trace,
        backlash_half_width=design.backlash_half_width,
        steady_start=scenario.check.steady_start,
        control_period=scenario.control_period,
    )
    close_start = time.perf_counter()
    if sink is not None:
        sink.set_properties(_recording_properties(scenario, metrics, result.termination.value),
                            name=f"{scenario.name} · {scenario.controller} · seed {scenario.seed}")
        sink.close()
    wall_time = loop_time + (time.perf_counter() - close_start)  # the loop and the recording
    completed = result.termination is Termination.COMPLETED
    envelope_ok = completed and metrics["envelope_violation_fraction"] == 0.0
    bound_checks = _bound_checks(scenario, metrics)
    checks_ok = envelope_ok and all(c["ok"] for c in bound_checks.values())
    sim_time = result.ticks * scenario.control_period
    quicklook = scenario.outputs.quicklook and scenario.outputs.trace and result.ticks > 1
    summary: dict[str, Any] = {
        "scenario_name": scenario.name,
        "controller": scenario.controller,
        "seed": scenario.seed,
        "plant": scenario.plant.kind,
        "termination": result.termination.value,
        "message": result.message,
        "envelope_ok": envelope_ok,
        "checks_ok": checks_ok,
        "bound_checks": bound_checks,
        "metrics": metrics,
        # per move of a positioning reference (io/metrics.py step_responses); [] for a sine
        "steps": step_responses(trace, settle_band=SETTLE_BAND_FRACTION * design.backlash_half_width),
        "sim_time_s": sim_time,
        "wall_time_s": wall_time,
        "real_time_factor": sim_time / wall_time if wall_time > 0 else None,
        "physics_timestep": plant.physics_timestep,
        "control_period": scenario.control_period,
        "design": dataclasses.asdict(design),
        "files": {
            "summary": "summary.json",
            "trace": "trace.parquet" if scenario.outputs.trace else None,
            "recording": "recording.rrd" if scenario.outputs.recording else None,
            "quicklook": "quicklook.png" if quicklook else None,
        },
        # how to regenerate this run: the given command line, else re-run the resolved scenario
        "command": command or f"mms-twin run {shlex.quote(str(out_dir / 'summary.json'))} "
        f"--out {shlex.quote(str(out_dir))}",
        "versions": versions(),
        "scenario": scenario.resolved(),
    }
    if scenario.outputs.trace:
        write_trace(out_dir / TRACE_FILE, trace)
        if quicklook:
            from mms_twin.io.quicklook import write_quicklook

            write_quicklook(
                out_dir / "quicklook.png", trace, backlash_half_width=design.backlash_half_width,
                steady_start=scenario.check.steady_start,
                title=f"{scenario.name}: {scenario.controller} on {scenario.plant.kind}, seed {scenario.seed} "
                f"({result.termination.value})",
            )
    write_json(out_dir / SUMMARY_FILE, summary)  # last: a summary next to a trace means it is whole

    if result.termination is Termination.DIVERGED:
        code = EXIT_DIVERGED
    elif result.termination is Termination.INTERRUPTED:
        code = EXIT_INTERRUPTED
    elif check and not checks_ok:
        code = EXIT_ENVELOPE
    else:
        code = EXIT_OK
    return RunOutcome(summary=summary, out_dir=out_dir, exit_code=code, trace=trace, sink=sink)


def default_out_dir(scenario: Scenario) -> Path:
    """``runs/<scenario>-<controller>-seed<seed>`` under the current directory (or $MMS_TWIN_RUNS),
    so runs of different seeds do not overwrite each other."""
    root = Path(os.environ.get("MMS_TWIN_RUNS", "runs"))
    return root / f"{scenario.name}-{scenario.controller}-seed{scenario.seed}"
