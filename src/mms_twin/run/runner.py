"""One scenario run end to end: build, loop, metrics, result files, recording.

:func:`execute` is the one closed-loop run behind both ``mms-twin run`` (:func:`run_scenario`,
which adds the files and the exit code) and the Python API's :func:`mms_twin.simulate`.

:func:`run_scenario` owns its output folder (:func:`mms_twin.io.run_dir.claim_output_dir`: every
file is written into a fresh staging folder beside the target, which replaces the target as a
whole at the end), writes ``summary.json``, ``trace.parquet``, ``recording.rrd`` and
``quicklook.png`` (docs/contracts.md; ``[outputs]`` switches each but the summary off), keeps what
was recorded when the plant diverges or the run is interrupted (SIGINT, SIGTERM), and returns a
:class:`RunOutcome` whose ``exit_code`` is a :class:`mms_twin.exit_codes.ExitCode`.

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

from mms_twin.control.base import Controller, DesignModel
from mms_twin.exit_codes import ExitCode, interrupt_code
from mms_twin.io.metrics import SETTLE_BAND_FRACTION, compute_metrics, step_responses
from mms_twin.io.results import SUMMARY_FILE, TRACE_FILE, to_json_compatible, versions, write_json, write_trace
from mms_twin.io.run_dir import claim_output_dir
from mms_twin.run.build import build_controller, design_model, make_plant, seeds
from mms_twin.run.faults import FaultSchedule
from mms_twin.run.loop import LoopResult, Signals, Termination, run_loop
from mms_twin.run.progress import Progress
from mms_twin.run.scenario import Scenario
from mms_twin.run.startup import probe_first_tick



def _warn(message: str) -> None:
    print(f"mms-twin: warning: {message}", file=sys.stderr)


@dataclasses.dataclass(frozen=True)
class RunOutcome:
    """Result of :func:`run_scenario`: the summary written, where, and the exit code.

    ``sink`` is the Rerun sink of the run (closed), or ``None``; with ``web`` its server still
    serves the run until ``sink.stop_serving()``.
    """

    summary: dict[str, Any]
    out_dir: Path
    exit_code: ExitCode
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


def _recording_properties(scenario: Scenario, label: str, metrics: dict[str, Any],
                          termination: str) -> dict[str, dict[str, Any]]:
    """What the Rerun recording says about itself: scenario, controller, headline and all metrics."""
    import json

    resolved = scenario.resolved()
    params = resolved["controllers"].get(scenario.controller, {})
    return {
        "scenario": {
            "name": scenario.name, "description": scenario.description, "plant": scenario.plant.kind,
            "seed": scenario.seed, "duration_s": scenario.duration,
            "reference": scenario.reference.kind, "termination": termination,
            "resolved_json": json.dumps(resolved, sort_keys=True),
        },
        "controller": {"name": label, "params_json": json.dumps(params, sort_keys=True)},
        "metrics": {k: (float(v) if v is not None else None) for k, v in metrics.items()},
    }  # fmt: skip


class _GuardedSink:
    """The run's Rerun sink, dropped at its first failure so the simulation goes on.

    Each failure becomes one ``{"sink", "reason"}`` entry of ``errors`` and one warning line.
    ``after_loop``: the sink is made once the loop has ended (a file-only recording), so a
    failure's line says the results are complete rather than that the simulation goes on.
    """

    def __init__(self, factory: Callable[[], Any], *, file_name: str | None, live: str | None,
                 warn: Callable[[str], None], after_loop: bool = False) -> None:
        self.errors: list[dict[str, str]] = []
        self._warn = warn
        self._after_loop = after_loop
        self._name = " and ".join(n for n in (file_name, live) if n) or "recording"
        self.file_ok = file_name is not None
        self._sink: Any = None
        self._stream_error: str | None = None
        self.interrupt: KeyboardInterrupt | None = None
        try:
            self._sink = factory()
        except Exception as exc:  # noqa: BLE001 - any sink failure must not stop the run
            self._fail(exc, "at start")
        except KeyboardInterrupt as exc:
            self._interrupted(exc, "at start")
        self._note_stream("at start")

    def _interrupted(self, exc: KeyboardInterrupt, when: str) -> None:
        """Ctrl-C or SIGTERM while the recording is written after the loop: the recording is
        dropped like a failed one and the signal kept in ``interrupt`` (exit 130/143), so the
        results of the finished loop are still written. During the loop the signal goes on to
        the loop, which keeps what it recorded."""
        if not self._after_loop:
            raise exc
        self.interrupt = exc
        self._fail(exc, when, reason=f"interrupted ({getattr(exc, 'signal_name', 'SIGINT')})")

    def _note_stream(self, when: str) -> None:
        """Report a live stream given up by the sink (the file sink goes on), once."""
        error = getattr(self._sink, "stream_error", None)
        if error and error != self._stream_error:
            self._stream_error = error
            reason = " ".join(str(error).split())
            self.errors.append({"sink": "live stream", "when": when, "reason": reason})
            then = "the run goes on without it" if when == "at start" else "the results are complete"
            self._warn(f"live stream: {reason} ({when}); {then}")

    def _fail(self, exc: BaseException, when: str, *, reason: str | None = None) -> None:
        reason = reason or " ".join(str(exc).split()) or type(exc).__name__
        self.errors.append({"sink": self._name, "when": when, "reason": reason})
        then = "the results are complete without it" if self._after_loop else "the simulation goes on without it"
        self._warn(f"{self._name}: {reason} ({when}); {then}")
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
        except KeyboardInterrupt as exc:
            self._interrupted(exc, f"at t = {sim_time:.3f} s")

    # -- what the live viewers left for the user (spawned viewer, web viewer) ------------------

    @property
    def viewer(self) -> Any:
        return getattr(self._sink, "viewer", None)

    @property
    def web_url(self) -> str | None:
        return getattr(self._sink, "web_url", None)

    def stop_serving(self) -> None:
        if self._sink is not None:
            self._sink.stop_serving()

    def set_properties(self, properties: Any, *, name: str) -> None:
        if self._sink is None:
            return
        try:
            self._sink.set_properties(properties, name=name)
        except Exception as exc:  # noqa: BLE001
            self._fail(exc, "at close")
        except KeyboardInterrupt as exc:
            self._interrupted(exc, "at close")

    def close(self) -> None:
        if self._sink is None:
            return
        try:
            self._sink.close()
        except Exception as exc:  # noqa: BLE001
            self._fail(exc, "at close")
            return
        except KeyboardInterrupt as exc:
            self._interrupted(exc, "at close")
            return
        self._note_stream("at close")


RECORD_BLOCK_TICKS = 10_000
"""Ticks per block sent to a file-only Rerun recording (10 s at 1 kHz; live viewers get 200)."""


ControllerBuilder = Callable[[DesignModel, np.random.Generator], Controller]
"""Builds the run's controller from the design model and the controller's generator."""


@dataclasses.dataclass(frozen=True)
class Execution:
    """What :func:`execute` returns: one closed-loop run, nothing written yet.

    Attributes
    ----------
    summary : dict
        The summary ``summary.json`` holds (metrics, checks, resolved scenario, versions).
    trace : dict str -> ndarray
        One row per completed tick, the ``trace.parquet`` columns in schema order.
    termination : Termination
        How the loop ended.
    checks_ok : bool
        Envelope and every ``[check]`` bound held over a completed run.
    sink : RerunSink or None
        The run's Rerun sink, closed; with ``web`` its server still serves the run until
        ``sink.stop_serving()``.
    interrupt : KeyboardInterrupt or None
        The Ctrl-C or SIGTERM that ended the loop, or else one that came while the recording
        was written after a completed loop (its results are whole, the recording dropped).
    """

    summary: dict[str, Any]
    trace: dict[str, np.ndarray]
    termination: Termination
    checks_ok: bool
    sink: Any = None
    interrupt: Any = None


def execute(
    scenario: Scenario,
    *,
    build: ControllerBuilder | None = None,
    controller_label: str | None = None,
    out_dir: Path | None = None,
    recording: bool | None = None,
    spawn: bool = False,
    connect_url: str | None = None,
    web: bool = False,
    quiet: bool = False,
    command: str | None = None,
    target: Path | None = None,
    warn: Callable[[str], None] = _warn,
) -> Execution:
    """Build the plant and the controller, run the closed loop, compute metrics and the summary.

    The one code path of ``mms-twin run`` (:func:`run_scenario`) and of :func:`mms_twin.simulate`;
    it writes only ``recording.rrd``, never the summary or trace. A live viewer's sink streams
    while the loop runs; a file-only recording is written after the loop from the same chunks,
    so rerun is not imported before the first tick (docs/plant.md, "Start-up").

    Parameters
    ----------
    scenario : Scenario
        The run.
    build : callable, optional
        ``build(design, rng)`` returns the controller; default: the scenario's ``controller``
        through the registry with its ``[controllers.<name>]`` table.
    controller_label : str, optional
        What the summary calls the controller (default ``scenario.controller``).
    out_dir : Path, optional
        Where ``recording.rrd`` goes (a staging folder while :func:`run_scenario` runs); None: no
        recording file, ``files`` all None.
    target : Path, optional
        The folder the summary's ``command`` names (default ``out_dir``).
    warn : callable, optional
        Receives the one-line message of a failing sink (default: stderr).
    recording : bool, optional
        Write ``recording.rrd`` (needs ``out_dir``); default ``scenario.outputs.recording``.
    spawn, connect_url, web
        Stream live to a new Rerun viewer, a running one, or the web viewer served for the run.
    quiet : bool
        No progress bar.
    command : str, optional
        The command line recorded in the summary.
    """
    plant_rng, controller_rng = seeds(scenario)
    plant = make_plant(scenario)
    design = design_model(scenario)
    if build is None:
        controller = build_controller(scenario, rng=controller_rng)
    else:
        controller = build(design, controller_rng)
    label = controller_label or scenario.controller
    signals = sample_signals(scenario)
    record = (scenario.outputs.recording if recording is None else recording) and out_dir is not None
    write_trace = scenario.outputs.trace and out_dir is not None

    live = bool(spawn or connect_url or web)

    def open_sink(*, after_loop: bool) -> _GuardedSink:
        def make_sink() -> Any:
            from mms_twin.io.rerun_sink import RerunSink  # rerun import is slow: only when used

            return RerunSink(
                recording_path=out_dir / "recording.rrd" if record and out_dir is not None else None,
                spawn=spawn,
                connect_url=connect_url,
                backlash_half_width=design.backlash_half_width,
                model=_view_model(plant, scenario),
                display_rate=scenario.outputs.display_rate,
                recording_id=f"{scenario.name}-{label}-seed{scenario.seed}",
                web=web,
            )

        what = (f"live viewer {connect_url}" if connect_url else
                "spawned viewer" if spawn else "web viewer" if web else None)
        return _GuardedSink(make_sink, file_name="recording.rrd" if record else None, live=what, warn=warn,
                            after_loop=after_loop)

    # A live viewer watches the run as it goes: its sink streams from the first chunk. A file
    # alone is written after the loop from the same chunks, so neither importing rerun nor
    # setting up the recording is on the path to the first tick (docs/plant.md, "Start-up").
    sink = None
    if live:
        sink = open_sink(after_loop=False)
        if sink.viewer is not None:
            print(f"live view: Rerun viewer at {sink.viewer.url} (pid {sink.viewer.process.pid})", file=sys.stderr)
        if sink.web_url:
            print(f"live view: open {sink.web_url} in a browser", file=sys.stderr)
    progress = Progress(scenario.duration, label=f"{scenario.name}:{label}", quiet=quiet)

    # A live sink gets a chunk every 200 ticks. A file-only recording is sent after the loop in
    # blocks of RECORD_BLOCK_TICKS: every chunk costs a fixed ~45 send_columns calls, one per
    # entity (docs/plant.md, "The closed loop against bare physics"). Progress moves every chunk.
    chunk_ticks = 200 if live else 2000
    sent = 0

    def send(trace, stop: int) -> None:
        nonlocal sent
        if sink is not None and stop > sent:
            sink.send_chunk(trace.as_dict(sent, stop), stop * scenario.control_period)
        sent = stop

    def on_chunk(trace, start: int, stop: int) -> None:
        send(trace, stop)  # only a live sink exists during the loop
        progress.update(stop * scenario.control_period)

    if scenario.plant.kind == "twin" and not scenario.faults:
        from mms_twin.run.fused import warm_up

        warm_up(plant, controller)  # the compiled loop's kernel, outside the timed loop
    probe_first_tick(plant)
    wall_start, cpu_start = time.perf_counter(), time.process_time()
    result: LoopResult = run_loop(
        plant, controller, signals, rng=plant_rng, faults=FaultSchedule(scenario.faults),
        on_chunk=on_chunk, chunk_ticks=chunk_ticks,
    )
    send(result.trace, result.ticks)  # the rows since the last block
    loop_time, loop_cpu = time.perf_counter() - wall_start, time.process_time() - cpu_start
    progress.close()

    trace = result.trace.as_dict()
    metrics = compute_metrics(
        trace,
        backlash_half_width=design.backlash_half_width,
        steady_start=scenario.check.steady_start,
        control_period=scenario.control_period,
    )
    if record and not live:
        sink = open_sink(after_loop=True)  # made outside the timed part, as a live sink is made before the loop
    close_start, close_cpu = time.perf_counter(), time.process_time()
    if sink is not None and not live:
        for start in range(0, result.ticks, RECORD_BLOCK_TICKS):
            stop = min(start + RECORD_BLOCK_TICKS, result.ticks)
            sink.send_chunk(result.trace.as_dict(start, stop), stop * scenario.control_period)
    if sink is not None:
        sink.set_properties(_recording_properties(scenario, label, metrics, result.termination.value),
                            name=f"{scenario.name} · {label} · seed {scenario.seed}")
        sink.close()
    wall_time = loop_time + (time.perf_counter() - close_start)  # the loop and the recording
    cpu_time = loop_cpu + (time.process_time() - close_cpu)  # the same span in CPU time, all threads
    completed = result.termination is Termination.COMPLETED
    envelope_ok = completed and metrics["envelope_violation_fraction"] == 0.0
    bound_checks = _bound_checks(scenario, metrics)
    checks_ok = envelope_ok and all(c["ok"] for c in bound_checks.values())
    sim_time = result.ticks * scenario.control_period
    quicklook = scenario.outputs.quicklook and write_trace and result.ticks > 1
    sink_errors = sink.errors if sink is not None else []
    recording_ok = record and sink is not None and sink.file_ok
    if record and not recording_ok and out_dir is not None:
        (out_dir / "recording.rrd").unlink(missing_ok=True)  # never a recording that is not whole
        (out_dir / ".recording.rrd.partial").unlink(missing_ok=True)  # a sink stopped while made
    if out_dir is not None:
        named = target if target is not None else out_dir
        files = {
            "summary": SUMMARY_FILE,
            "trace": TRACE_FILE if write_trace else None,
            "recording": "recording.rrd" if recording_ok else None,
            "quicklook": "quicklook.png" if quicklook else None,
        }
        # how to regenerate this run: the given command line, else re-run the resolved scenario
        command = command or (f"mms-twin run {shlex.quote(str(named / 'summary.json'))} "
                              f"--out {shlex.quote(str(named))} --force")
    else:
        files = {"summary": None, "trace": None, "recording": None, "quicklook": None}
    summary: dict[str, Any] = {
        "scenario_name": scenario.name,
        "controller": label,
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
        "cpu_time_s": cpu_time,
        "real_time_factor": sim_time / wall_time if wall_time > 0 else None,
        "physics_timestep": plant.physics_timestep,
        "control_period": scenario.control_period,
        "design": dataclasses.asdict(design),
        "files": files,
        "sink_errors": sink_errors,
        "command": command,
        "versions": versions(),
        "scenario": scenario.resolved(),
    }
    summary = to_json_compatible(summary)  # in memory exactly what the file says (NaN -> None)
    # a signal during the loop ends the loop; one while the file is written after it, the file
    interrupt = result.interrupt if result.interrupt is not None else getattr(sink, "interrupt", None)
    return Execution(summary=summary, trace=trace, termination=result.termination, checks_ok=checks_ok,
                     sink=sink, interrupt=interrupt)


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
    build: ControllerBuilder | None = None,
    controller_label: str | None = None,
    recording: bool | None = None,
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

    ``build``, ``controller_label`` and ``recording`` pass through to :func:`execute` (the
    Python API's controller objects; a recording forced on or off).

    Raises
    ------
    mms_twin.io.run_dir.OutputDirError
        Before the first tick, when ``out_dir`` cannot be used.
    KeyboardInterrupt
        Ctrl-C or SIGTERM before the loop started (nothing is written).
    """
    target = Path(out_dir)
    with claim_output_dir(target, force=force) as staging:
        run = execute(
            scenario, build=build, controller_label=controller_label, out_dir=staging, target=target,
            recording=recording, spawn=spawn, connect_url=connect_url, web=web, quiet=quiet,
            command=command, warn=warn,
        )
        summary, trace = run.summary, run.trace
        if summary["files"]["trace"]:
            write_trace(staging / TRACE_FILE, trace)
        if summary["files"]["quicklook"]:
            from mms_twin.io.quicklook import write_quicklook

            write_quicklook(
                staging / "quicklook.png", trace, backlash_half_width=summary["design"]["backlash_half_width"],
                steady_start=scenario.check.steady_start,
                title=f"{scenario.name}: {summary['controller']} on {scenario.plant.kind}, seed {scenario.seed} "
                f"({summary['termination']})",
            )
        write_json(staging / SUMMARY_FILE, summary)  # last: a summary next to a trace means it is whole

    if run.termination is Termination.DIVERGED:
        code = ExitCode.DIVERGED
    elif run.termination is Termination.INTERRUPTED:
        code = interrupt_code(run.interrupt) if run.interrupt is not None else ExitCode.INTERRUPTED
    elif run.interrupt is not None:  # the loop completed; the recording after it was interrupted
        code = interrupt_code(run.interrupt)
    elif check and not run.checks_ok:
        code = ExitCode.CHECK_FAILED
    elif summary["sink_errors"]:
        code = ExitCode.INVALID  # results complete, recording or live stream failed
    else:
        code = ExitCode.OK
    return RunOutcome(summary=summary, out_dir=target, exit_code=code, trace=trace, sink=run.sink)


def default_out_dir(scenario: Scenario) -> Path:
    """``runs/<scenario>-<controller>-seed<seed>`` under the current directory (or $MMS_TWIN_RUNS),
    so runs of different seeds do not overwrite each other.

    The scenario's ``name`` is validated as a plain folder name (no path separators, no leading
    dot), so the folder is always directly inside the root; checked here once more (a plugin
    controller's ``module:attr`` name is made safe the same way).
    """
    import re

    root = Path(os.environ.get("MMS_TWIN_RUNS", "runs"))
    label = re.sub(r"[^A-Za-z0-9_.+=-]", "_", scenario.controller)
    folder = root / f"{scenario.name}-{label}-seed{scenario.seed}"
    if folder.parent != root or os.path.isabs(folder.name) or folder.name.startswith("."):
        raise ValueError(f"scenario name {scenario.name!r} would leave the output root {root}")
    return folder
