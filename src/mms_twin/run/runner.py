"""One scenario run end to end: build, loop, metrics, result files, recording.

:func:`run_scenario` is what ``mms-twin run`` calls. It owns its output folder
(:func:`mms_twin.io.run_dir.claim_output_dir`: every file is written into a fresh staging folder
beside the target, which replaces the target as a whole at the end), writes ``summary.json``,
``trace.parquet`` and ``recording.rrd`` (docs/contracts.md), keeps what was recorded when the
plant diverges or the run is interrupted (SIGINT, SIGTERM), and returns a :class:`RunOutcome`
whose ``exit_code`` is a :class:`mms_twin.exit_codes.ExitCode`.

A failing recording or live stream (a Rerun error, a viewer gone, a full disk) never stops the
simulation: the sink is dropped with one line on stderr, the failure is listed in
``summary.json``'s ``sink_errors``, ``summary.json`` and ``trace.parquet`` are still written
whole, and the exit code is 2 (``ExitCode.INVALID``: results complete, recording failed) unless a
diverged, interrupted or failed-check run says more.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mms_twin.exit_codes import ExitCode, interrupt_code
from mms_twin.io.metrics import compute_metrics
from mms_twin.io.results import to_json_compatible, versions, write_json, write_results
from mms_twin.io.run_dir import claim_output_dir
from mms_twin.run.build import build_controller, design_model, make_plant, seeds
from mms_twin.run.faults import FaultSchedule
from mms_twin.run.loop import LoopResult, Signals, Termination, run_loop
from mms_twin.run.progress import Progress
from mms_twin.run.scenario import Scenario


def _warn(message: str) -> None:
    print(f"mms-twin: warning: {message}", file=sys.stderr)


@dataclasses.dataclass(frozen=True)
class RunOutcome:
    """Result of :func:`run_scenario`: the summary written, where, and the exit code."""

    summary: dict[str, Any]
    out_dir: Path
    exit_code: ExitCode
    trace: dict[str, np.ndarray]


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
    checks = {}
    for key, bound in bounds.items():
        if bound is None:
            continue
        value = metrics[key]
        if value is None or not math.isfinite(value):
            # a bound over no data (no reversal, an empty steady window) proves nothing: it fails
            what = "no reversal of the reference" if key == "reversal_peak_error" else "no finite error samples"
            checks[key] = {"value": None, "bound": bound, "ok": False, "reason": f"no data ({what})"}
        else:
            checks[key] = {"value": value, "bound": bound, "ok": bool(value <= bound)}
    return checks


class _GuardedSink:
    """The run's Rerun sink, dropped at its first failure so the simulation goes on.

    Each failure becomes one ``{"sink", "reason"}`` entry of ``errors`` and one warning line.
    """

    def __init__(self, factory: Callable[[], Any], *, file_name: str | None, live: str | None,
                 warn: Callable[[str], None]) -> None:
        self.errors: list[dict[str, str]] = []
        self._warn = warn
        self._name = " and ".join(n for n in (file_name, live) if n) or "recording"
        self.file_ok = file_name is not None
        self._sink: Any = None
        self._stream_error: str | None = None
        try:
            self._sink = factory()
        except Exception as exc:  # noqa: BLE001 - any sink failure must not stop the run
            self._fail(exc, "at start")
        self._note_stream("at start")

    def _note_stream(self, when: str) -> None:
        """Report a live stream given up by the sink (the file sink goes on), once."""
        error = getattr(self._sink, "stream_error", None)
        if error and error != self._stream_error:
            self._stream_error = error
            reason = " ".join(str(error).split())
            self.errors.append({"sink": "live stream", "when": when, "reason": reason})
            then = "the run goes on without it" if when == "at start" else "the results are complete"
            self._warn(f"live stream: {reason} ({when}); {then}")

    def _fail(self, exc: BaseException, when: str) -> None:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        self.errors.append({"sink": self._name, "when": when, "reason": reason})
        self._warn(f"{self._name}: {reason} ({when}); the simulation goes on without it")
        self.file_ok = False
        sink, self._sink = self._sink, None
        if sink is not None:
            try:
                sink.abort()
            except Exception:  # noqa: BLE001
                pass

    def send_chunk(self, columns: Any, sim_time: float) -> None:
        if self._sink is None:
            return
        try:
            self._sink.send_chunk(columns)
        except Exception as exc:  # noqa: BLE001
            self._fail(exc, f"at t = {sim_time:.3f} s")

    def close(self) -> None:
        if self._sink is None:
            return
        try:
            self._sink.close()
        except Exception as exc:  # noqa: BLE001
            self._fail(exc, "at close")
            return
        self._note_stream("at close")


def run_scenario(
    scenario: Scenario,
    *,
    out_dir: str | Path,
    spawn: bool = False,
    connect_url: str | None = None,
    check: bool = False,
    quiet: bool = False,
    command: str | None = None,
    force: bool = False,
    warn: Callable[[str], None] = _warn,
) -> RunOutcome:
    """Run ``scenario`` and write its result files into ``out_dir``.

    Parameters
    ----------
    out_dir : path-like
        The run's folder. It must be new, empty, or (with ``force``) hold an earlier run, which
        is then replaced as a whole (:func:`mms_twin.io.run_dir.claim_output_dir`).
    force : bool, optional
        Replace an earlier run in ``out_dir``.
    warn : callable, optional
        Receives the one-line message of a failing sink (default: stderr).

    Raises
    ------
    mms_twin.io.run_dir.OutputDirError
        Before the first tick, when ``out_dir`` cannot be used.
    KeyboardInterrupt
        Ctrl-C or SIGTERM before the loop started (nothing is written).
    """
    target = Path(out_dir)
    with claim_output_dir(target, force=force) as staging:
        outcome = _run_into(
            scenario, staging=staging, target=target, spawn=spawn, connect_url=connect_url,
            check=check, quiet=quiet, command=command, warn=warn,
        )
    return dataclasses.replace(outcome, out_dir=target)


def _run_into(
    scenario: Scenario,
    *,
    staging: Path,
    target: Path,
    spawn: bool,
    connect_url: str | None,
    check: bool,
    quiet: bool,
    command: str | None,
    warn: Callable[[str], None],
) -> RunOutcome:
    """The run itself, writing into ``staging``; messages and the summary name ``target``."""
    out_dir = staging
    plant_rng, controller_rng = seeds(scenario)
    plant = make_plant(scenario)
    design = design_model(scenario)
    controller = build_controller(scenario, rng=controller_rng)
    signals = sample_signals(scenario)

    sink = None
    if scenario.outputs.recording or spawn or connect_url:
        def make_sink() -> Any:
            from mms_twin.io.rerun_sink import RerunSink  # rerun import is slow: only when used

            return RerunSink(
                recording_path=out_dir / "recording.rrd" if scenario.outputs.recording else None,
                spawn=spawn,
                connect_url=connect_url,
                backlash_half_width=design.backlash_half_width,
                model=_view_model(plant, scenario),
                display_rate=scenario.outputs.display_rate,
                recording_id=f"{scenario.name}-{scenario.controller}-seed{scenario.seed}",
            )

        live = f"live viewer {connect_url}" if connect_url else ("spawned viewer" if spawn else None)
        sink = _GuardedSink(make_sink, file_name="recording.rrd" if scenario.outputs.recording else None,
                            live=live, warn=warn)
    progress = Progress(scenario.duration, label=f"{scenario.name}:{scenario.controller}", quiet=quiet)

    def on_chunk(trace, start: int, stop: int) -> None:
        if sink is not None:
            sink.send_chunk(trace.as_dict(start, stop), stop * scenario.control_period)
        progress.update(stop * scenario.control_period)

    # live viewers want frequent chunks; a file only needs few
    chunk_ticks = 200 if (spawn or connect_url) else 2000
    wall_start = time.perf_counter()
    result: LoopResult = run_loop(
        plant, controller, signals, rng=plant_rng, faults=FaultSchedule(scenario.faults),
        on_chunk=on_chunk, chunk_ticks=chunk_ticks,
    )
    if sink is not None:
        sink.close()
    wall_time = time.perf_counter() - wall_start
    progress.close()

    trace = result.trace.as_dict()
    metrics = compute_metrics(
        trace,
        backlash_half_width=design.backlash_half_width,
        steady_start=scenario.check.steady_start,
        control_period=scenario.control_period,
    )
    completed = result.termination is Termination.COMPLETED
    violation = metrics["envelope_violation_fraction"]
    envelope_ok = completed and violation == 0.0
    bound_checks = _bound_checks(scenario, metrics)
    checks_ok = envelope_ok and all(c["ok"] for c in bound_checks.values())
    sim_time = result.ticks * scenario.control_period
    sink_errors = sink.errors if sink is not None else []
    recording_ok = scenario.outputs.recording and sink is not None and sink.file_ok
    if scenario.outputs.recording and not recording_ok:
        (staging / "recording.rrd").unlink(missing_ok=True)  # never a recording that is not whole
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
        "sim_time_s": sim_time,
        "wall_time_s": wall_time,
        "real_time_factor": sim_time / wall_time if wall_time > 0 else None,
        "physics_timestep": plant.physics_timestep,
        "control_period": scenario.control_period,
        "design": dataclasses.asdict(design),
        "files": {
            "summary": "summary.json",
            "trace": "trace.parquet" if scenario.outputs.trace else None,
            "recording": "recording.rrd" if recording_ok else None,
        },
        "sink_errors": sink_errors,
        # how to regenerate this run: the given command line, else re-run the resolved scenario
        "command": command or f"mms-twin run {shlex.quote(str(target / 'summary.json'))} "
        f"--out {shlex.quote(str(target))} --force",
        "versions": versions(),
        "scenario": scenario.resolved(),
    }
    summary = to_json_compatible(summary)  # in memory exactly what the file says (NaN -> None)
    if scenario.outputs.trace:
        write_results(out_dir, summary=summary, trace=trace)
    else:
        write_json(out_dir / "summary.json", summary)

    if result.termination is Termination.DIVERGED:
        code = ExitCode.DIVERGED
    elif result.termination is Termination.INTERRUPTED:
        code = interrupt_code(result.interrupt) if result.interrupt is not None else ExitCode.INTERRUPTED
    elif check and not checks_ok:
        code = ExitCode.CHECK_FAILED
    elif sink_errors:
        code = ExitCode.INVALID  # results complete, recording or live stream failed
    else:
        code = ExitCode.OK
    return RunOutcome(summary=summary, out_dir=target, exit_code=code, trace=trace)


def default_out_dir(scenario: Scenario) -> Path:
    """``runs/<scenario>-<controller>`` under the current directory (or $MMS_TWIN_RUNS).

    The scenario's ``name`` is validated as a plain folder name (no path separators, no leading
    dot), so the folder is always directly inside the root; checked here once more.
    """
    root = Path(os.environ.get("MMS_TWIN_RUNS", "runs"))
    folder = root / f"{scenario.name}-{scenario.controller}"
    if folder.parent != root or os.path.isabs(folder.name) or folder.name.startswith("."):
        raise ValueError(f"scenario name {scenario.name!r} would leave the output root {root}")
    return folder
