"""The ``mms-twin`` command: a thin layer over ``run/``, ``plant/`` and ``io/``.

Exit codes: :class:`mms_twin.exit_codes.ExitCode` (docs/contracts.md): 0 ok; 1 envelope or bound
violated under ``--check``; 2 invalid input or environment (one line naming the file, the field
and what was expected), or results complete but the recording failed; 3 the simulation diverged;
4 internal error (one line; the traceback only under ``--debug``); 130/143 a run stopped by
SIGINT/SIGTERM (what was recorded until then is written, marked ``interrupted``). :func:`main`
is the one place that turns exceptions into these codes.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shlex
import signal
import sys
import traceback
from collections.abc import Iterator, Sequence
from pathlib import Path

from mms_twin.exit_codes import ExitCode, InvalidInput, interrupt_code, terminate_on_sigterm

# the codes by their older names, for call sites not yet using ExitCode (one source: ExitCode)
EXIT_OK, EXIT_ENVELOPE, EXIT_INVALID, EXIT_DIVERGED = (
    ExitCode.OK, ExitCode.CHECK_FAILED, ExitCode.INVALID, ExitCode.DIVERGED,
)


def _fail(message: str, code: ExitCode = ExitCode.INVALID) -> ExitCode:
    """Print ``message`` as the one error line (whitespace, newlines included, collapsed)."""
    print(f"mms-twin: error: {' '.join(str(message).split())}", file=sys.stderr)
    return code


def _num(value: float | None, spec: str = ".3e", unit: str = " rad") -> str:
    """``value`` formatted, or ``n/a (no data)`` for a metric computed over no data."""
    if value is None or not math.isfinite(value):
        return "n/a (no data)"
    return f"{value:{spec}}{unit}"


def _unknown_controllers(names: Sequence[str]) -> str:
    """'' if every name resolves to a controller (built-in, plugin ``module:attr``, entry point),
    else the one-line reason (a plugin that will not import says so, without a traceback)."""
    from mms_twin.control.registry import ControllerError, available_controllers, resolve

    if not names:
        return f"expected one or more of {', '.join(available_controllers())} or module:attr, got none"
    for name in names:
        try:
            resolve(name)
        except ControllerError as err:
            return str(err)
    return ""


def _command_line(argv: Sequence[str]) -> str:
    return "mms-twin " + " ".join(shlex.quote(a) for a in argv)


def _load(path: str, overrides: dict | None = None):
    from mms_twin.run.scenario import load_scenario

    return load_scenario(path, overrides=overrides)


def _add_override_args(p: argparse.ArgumentParser) -> None:
    """--set KEY=VALUE (repeatable), --duration, --seed: changes to the scenario's raw data,
    validated like the file (docs/contracts.md)."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override one scenario key before validation, e.g. "
                   "plant.geometry.circular_backlash=1e-3 or reference.kind=scurve (repeatable; "
                   "VALUE is read as TOML, a bare word as a string)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (same as --set duration=S)")
    p.add_argument("--seed", type=int, metavar="N", help="master seed (same as --set seed=N)")


def _overrides(args: argparse.Namespace) -> dict:
    """The dotted-key overrides of --set/--duration/--seed, in the order given (the last wins)."""
    from mms_twin.run.overrides import OverrideError, parse_assignment
    from mms_twin.run.scenario import ScenarioError

    try:
        out = dict(parse_assignment(text) for text in args.overrides)
    except OverrideError as err:
        raise ScenarioError("--set", err.key, err.expected) from None
    if args.duration is not None:
        out["duration"] = args.duration
    if args.seed is not None:
        out["seed"] = args.seed
    return out


def _cmd_run(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from mms_twin.run.runner import default_out_dir, run_scenario

    if args.controller is not None:
        error = _unknown_controllers([args.controller] if args.controller.strip() else [])
        if error:
            return _fail(f"--controller: {error}")
    if args.connect is not None:
        from mms_twin.io.rerun_sink import check_viewer_url

        error = check_viewer_url(args.connect)
        if error:
            return _fail(f"--connect: {error}")
    scenario = _load(args.scenario, _overrides(args))
    if args.controller is not None:
        scenario = scenario.with_controller(args.controller)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario)
    outcome = run_scenario(
        scenario,
        out_dir=out_dir,
        spawn=args.spawn,
        connect_url=args.connect,
        web=args.web,
        check=args.check,
        quiet=args.quiet,
        command=_command_line(argv),
        force=args.force,
    )
    s = outcome.summary
    print(
        f"{scenario.name} [{scenario.controller}, {s['plant']}, seed {scenario.seed}] {s['termination']}: "
        f"{s['sim_time_s']:.3f} of {scenario.duration:g} s simulated in {s['wall_time_s']:.2f} s"
    )
    completed = s["termination"] == "completed"
    if not completed:
        print(f"  {s['message']}; the files hold what was recorded until then", file=sys.stderr)
    print(_run_summary_lines(s, steady_start=scenario.check.steady_start))
    for key, c in s["bound_checks"].items():
        if c["value"] is None:
            print(f"  check {key} <= {c['bound'] * 1e3:.3g} mrad: FAILED, {c['reason']}")
        else:
            print(f"  check {key} {c['value'] * 1e3:.3g} mrad <= {c['bound'] * 1e3:.3g} mrad: "
                  f"{'ok' if c['ok'] else 'FAILED'}")
    files = [f for f in s["files"].values() if f]
    print(f"results in {out_dir}/: {', '.join(files)}")
    if s["files"]["recording"]:
        print(f"  view: rerun {out_dir / 'recording.rrd'}")
    if args.web and outcome.sink is not None and outcome.sink.web_url:
        _serve_until_interrupted(outcome.sink)
    return outcome.exit_code


def _run_summary_lines(summary: dict, *, steady_start: float) -> str:
    """The console figures of a run: the headline (steady window, mrad) first, then the whole run."""
    from mms_twin.io.report import format_value, headline_items

    m = summary["metrics"]
    items = [f"{label} {value}{unit}" for label, value, unit in headline_items(m)]
    # RMS and max over the steady window; reversal peak, flank changes, bias impulse over the run
    head = f"{', '.join(items[:2])}; {', '.join(items[2:])}"
    steady = (f"  steady (t >= {steady_start:g} s): {head}\n" if summary["sim_time_s"] > steady_start
              else f"  no steady window: the run ends before t = {steady_start:g} s (check.steady_start)\n")
    return (
        steady +
        f"  whole run: RMS e {format_value(m['rms_error'], 1e3)} mrad, "
        f"max |e| {format_value(m['max_abs_error'], 1e3)} mrad (start-up included); "
        + (f"envelope not judged (run {summary['termination']})" if summary["termination"] != "completed" else
           f"envelope {'ok' if summary['envelope_ok'] else 'VIOLATED'} "
           f"({_num(m['envelope_violation_fraction'], '.2%', '')} of samples outside)")
    )


def _serve_until_interrupted(sink) -> None:
    """Keep the web viewer of a finished run up until Ctrl-C (or SIGTERM)."""
    import signal
    import time

    print(f"serving the run at {sink.web_url} until Ctrl-C", flush=True)

    def stop(*_: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        sink.stop_serving()


def _cmd_validate(args: argparse.Namespace, argv: Sequence[str]) -> int:
    if args.reference:
        from mms_twin.run.schema_doc import scenario_reference

        print(scenario_reference(), end="")
        return ExitCode.OK
    if not args.scenarios:
        return _fail("validate: give one or more SCENARIO files (or --reference)")
    for path in args.scenarios:
        scenario = _load(path)
        if args.resolved:
            import json

            print(json.dumps(scenario.resolved(), indent=2))
            continue
        print(
            f"{path}: ok ({scenario.name}: {scenario.controller} on {scenario.plant.kind}, "
            f"{scenario.duration} s, {scenario.reference.kind} reference"
            f"{', CI' if scenario.check.ci else ''})"
        )
    return ExitCode.OK


def _start_local_workers(args: argparse.Namespace, *, runs: int | None = None) -> None:
    """Start the fork server of local workers (mms_twin.run.executor) when ``--jobs`` may be
    more than one (and ``runs``, if known, too) and no ``--scheduler`` is given: it returns at
    once, and the server imports and warms up on another core while this process reads and
    validates its input."""
    if args.scheduler or min(args.jobs or os.cpu_count() or 1, runs or 2) <= 1:
        return
    from mms_twin.run.executor import start_local_workers

    start_local_workers()


def _coordinate_only(args: argparse.Namespace) -> None:
    """When ``--jobs`` may be more than one and no ``--scheduler`` is given, this process will
    mostly coordinate: cap its own thread pools before numpy and pyarrow load, so it stays
    single-threaded and its report may fork to draw the plots on the idle cores
    (mms_twin.io.forked). Call it before anything imports them."""
    if args.scheduler or (args.jobs or os.cpu_count() or 1) <= 1:
        return
    from mms_twin.io.forked import prepare_coordinator

    prepare_coordinator()


def _cmd_compare(args: argparse.Namespace, argv: Sequence[str]) -> int:
    _coordinate_only(args)
    from mms_twin.control.registry import CONTROLLER_NAMES
    from mms_twin.run.compare import compare

    names = (
        [n.strip() for n in args.controllers.split(",") if n.strip()]
        if args.controllers is not None
        else list(CONTROLLER_NAMES)
    )
    error = _unknown_controllers(names)
    if error:
        return _fail(f"--controllers: {error}")
    if args.seeds < 1:
        return _fail(f"--seeds: must be >= 1, got {args.seeds}")
    if args.jobs is not None and args.jobs < 1:
        return _fail(f"--jobs: must be >= 1, got {args.jobs}")
    _start_local_workers(args, runs=len(names) * args.seeds)  # they warm up while the scenario is validated
    scenario = _load(args.scenario, _overrides(args))
    if not scenario.outputs.trace:
        return _fail(f"{args.scenario}: outputs.trace: compare needs trace = true (its plots read the traces)")
    out_dir = Path(args.out) if args.out else _default_compare_dir(scenario, args.seeds)
    if not args.quiet:
        print(f"comparing {', '.join(names)} on {scenario.name}"
              f"{f' over {args.seeds} seeds' if args.seeds > 1 else ''} ...")
    summaries = compare(
        scenario, names, out_dir=out_dir, seeds=args.seeds, jobs=args.jobs,
        scheduler=args.scheduler, command=_command_line(argv), force=args.force, quiet=args.quiet,
    )
    if not args.quiet:
        print((out_dir / "comparison.md").read_text())
    print(f"results in {out_dir}/: comparison.json, comparison.md, *.png, one folder per controller")
    ends = {s["termination"] for s in summaries.values()}
    if "interrupted" in ends:
        by_sigterm = any("SIGTERM" in s["message"] for s in summaries.values())
        return ExitCode.TERMINATED if by_sigterm else ExitCode.INTERRUPTED
    if "errored" in ends:
        return ExitCode.INTERNAL
    return ExitCode.DIVERGED if "diverged" in ends else ExitCode.OK


def _default_compare_dir(scenario, seeds: int) -> Path:
    """``runs/<scenario>-compare-seed<S>`` (or ``-seeds<S>-<S+N-1>``) under $MMS_TWIN_RUNS."""
    tag = f"seed{scenario.seed}" if seeds == 1 else f"seeds{scenario.seed}-{scenario.seed + seeds - 1}"
    return Path(os.environ.get("MMS_TWIN_RUNS", "runs")) / f"{scenario.name}-compare-{tag}"


def _cmd_model(args: argparse.Namespace, argv: Sequence[str]) -> int:
    if args.model_command == "render" and not os.environ.get("DISPLAY") and "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: MuJoCo picks its GL backend at import
    from mms_twin.plant import model_tools
    from mms_twin.plant.geometry import GearTrainSpec

    if args.model_command == "render" and not (args.width > 0 and args.height > 0):
        return _fail(f"model render: --width and --height must be > 0, got {args.width}x{args.height}")
    geometry = _load(args.scenario).plant.geometry if getattr(args, "scenario", None) else GearTrainSpec()
    if args.model_command == "check":
        print(model_tools.check(geometry))
    elif args.model_command == "export":
        path = model_tools.export(args.out)
        print(f"wrote {path}")
    elif args.model_command == "render":
        try:
            path = model_tools.render(args.out, geometry, width=args.width, height=args.height)
        except RuntimeError as err:
            return _fail(f"model render: {err}")
        print(f"wrote {path}")
    elif args.model_command == "identify":
        from mms_twin.plant.identify import DEFAULT_IDENTIFIED_PATH, identify, write_identified

        report = identify(geometry)
        print(report.summary() if hasattr(report, "summary") else report.to_dict())
        if args.write or args.out:
            path = Path(args.out) if args.out else DEFAULT_IDENTIFIED_PATH
            write_identified(report, path)
            print(f"wrote {path}")
    return ExitCode.OK


def _cmd_bench(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from mms_twin.run.bench import bench

    error = _unknown_controllers([args.controller])
    if error:
        return _fail(f"--controller: {error}")
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= 600):
        return _fail(f"--seconds: must be a number in (0, 600], got {args.seconds}")

    print(bench(seconds=args.seconds, controller=args.controller))
    return ExitCode.OK


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2), like every other input error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"mms-twin: error: {self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(ExitCode.INVALID)


def _cmd_sweep(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``mms-twin sweep``: every point of a sweep file (mms_twin.run.sweep); exit 0 all ok, 3 some
    diverged, 4 some raised, 130/143 interrupted (continue with --resume)."""
    if args.jobs is not None and args.jobs < 1:
        return _fail(f"--jobs: must be >= 1, got {args.jobs}")
    _coordinate_only(args)
    _start_local_workers(args)  # they warm up while this process imports and validates the sweep
    from mms_twin.run.sweep import run_sweep
    from mms_twin.run.sweep_spec import load_sweep

    sweep = load_sweep(args.sweep)
    out_dir = Path(args.out) if args.out else Path(os.environ.get("MMS_TWIN_RUNS", "runs")) / "sweeps" / sweep.name
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return _fail(f"--out: cannot create the output directory {out_dir} ({err.strerror})")
    try:
        outcome = run_sweep(sweep, out_dir=out_dir, jobs=args.jobs, scheduler=args.scheduler,
                            resume=args.resume, command=_command_line(argv), quiet=args.quiet)
    except (OSError, RuntimeError) as err:
        if not args.scheduler:
            raise
        return _fail(f"--scheduler {args.scheduler}: {err}")  # no Dask, or no cluster there
    print(f"{sweep.name}: {len(outcome.rows)} of {len(sweep.runs)} runs in {out_dir}/ "
          f"({outcome.reused} reused, {outcome.ran} run now): {outcome.count('ok')} ok, "
          f"{outcome.count('diverged')} diverged, {outcome.count('error')} failed")
    print(f"results in {out_dir}/: results.parquet, sweep.json, comparison.md, *.png, runs/<run_id>/")
    return outcome.exit_code


def _cmd_calibrate(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``mms-twin calibrate LOG ... --scenario BASE``: fit the twin to machine logs."""
    from mms_twin.io.calibration_files import write_calibration
    from mms_twin.io.logs import LogError, read_log
    from mms_twin.run.calibrate import CalibrationError, calibrate, load_base

    base, data = load_base(args.scenario)
    for name, value in (("--window", args.window), ("--budget", args.budget)):
        if not value > 0:
            return _fail(f"{name}: must be > 0, got {value}")
    try:
        logs = [read_log(p, torque_limit=base.plant.torque_limit,
                         physics_timestep=base.plant.geometry.physics_timestep) for p in args.logs]
        out_dir = Path(args.out) if args.out else Path(os.environ.get("MMS_TWIN_RUNS", "runs")) / f"{base.name}-calibration"
        result = calibrate(logs, base, base_data=data, fit=args.fit, window=args.window,
                           budget=args.budget, max_iterations=args.iterations, quiet=args.quiet)
    except (LogError, CalibrationError) as err:
        return _fail(str(err))
    except KeyboardInterrupt:
        return _fail("calibrate: interrupted; nothing was written", 130)
    try:
        files = write_calibration(out_dir, result, header=(
            f"{base.name} calibrated to {', '.join(args.logs)}",
            f"by {_command_line(argv)}; fitted values are written in, everything else is BASE.",
        ))
    except OSError as err:
        return _fail(f"--out: cannot write into {out_dir} ({err.strerror})")
    r = result.report
    print(f"calibrated {base.name} to {len(logs)} log(s): residual "
          f"{r['residuals']['before']['all']['rms_over_floor']:.3g} -> "
          f"{r['match']['rms_over_noise_floor']:.3g} x the encoder noise floor ({r['match']['verdict']})")
    for name, p in r["parameters"].items():
        unc = p["relative_uncertainty"]
        print(f"  {name}: {p['start']:.6g} -> {p['fit']:.6g} {p['unit']}"
              f"{f' (±{100 * unc:.2g} %)' if unc is not None else ''}")
    print(f"results in {out_dir}/: {files['scenario']}, {files['report']}, {files['plots']}")
    return EXIT_OK


def _cmd_excite(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``mms-twin excite --scenario BASE --out PROFILE.csv``: a torque profile to record."""
    from mms_twin.run.excite import excitation_profile, write_profile

    base = _load(args.scenario)
    if not args.duration >= 2.0:
        return _fail(f"--duration: must be >= 2 s, got {args.duration}")
    time, torque = excitation_profile(base, duration=args.duration)
    try:
        path = write_profile(args.out, time, torque)
    except OSError as err:
        return _fail(f"--out: cannot write {args.out} ({err.strerror})")
    print(f"wrote {path}: {time.size} rows, {args.duration:g} s at {base.control_period:g} s, "
          f"|torque| <= {abs(torque).max():.3g} N·m (limit {base.plant.torque_limit:g}); play it "
          f"open loop, log time, motor{{i}}_torque, motor{{i}}_angle, load_angle, then "
          f"mms-twin calibrate LOG --scenario {args.scenario}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mms-twin",
        description="Digital twin of a four-motor servomechanism with contact backlash (MuJoCo), "
        "the modified-DSC/bias-torque controller and its baselines.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="run a scenario headlessly and write its result files")
    p.add_argument("scenario", help="scenario .toml (or a summary.json to re-run)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-<controller>)")
    p.add_argument("--controller", metavar="NAME",
                   help="override the scenario's controller: a built-in, an installed entry point "
                   "or a plugin factory as module:attr")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true", help="open the Rerun viewer and stream live")
    live.add_argument("--web", action="store_true",
                      help="serve the Rerun web viewer (for a headless machine): prints the URL to open, "
                      "streams the run live and keeps serving it until Ctrl-C")
    live.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer (rerun+http://host:9876/proxy)")
    p.add_argument("--check", action="store_true", help="exit 1 if the envelope or a [check] bound is violated")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_override_args(p)
    p.add_argument("--force", action="store_true",
                   help="replace an earlier run in the output folder (default: refuse, exit 2)")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("validate", help="check scenario files against the schema")
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO")
    p.add_argument("--resolved", action="store_true", help="print every value the file resolves to (JSON)")
    p.add_argument("--reference", action="store_true", help="print the reference of every scenario key (Markdown)")
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("compare", help="run one scenario per controller and compare them")
    p.add_argument("scenario")
    p.add_argument("--controllers", metavar="A,B,...",
                   help="comma-separated names, plugins as module:attr (default: every built-in)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-compare)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="runs per controller, seeds SEED..SEED+N-1 from the scenario's seed; the table shows means")
    p.add_argument("--jobs", type=int, metavar="N", help="local worker processes (default: cores)")
    p.add_argument("--scheduler", metavar="ADDR", help="Dask scheduler address, to run on a cluster")
    _add_override_args(p)
    p.add_argument("--force", action="store_true",
                   help="replace an earlier comparison in the output folder (default: refuse, exit 2)")
    p.add_argument("--quiet", action="store_true",
                   help="no line per run and no table on stdout (comparison.md has it); runs that "
                        "do not complete are still named")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("model", help="the gear-train model: check, export, render, identify, frf")
    msub = p.add_subparsers(dest="model_command", required=True, metavar="ACTION")
    m = msub.add_parser("check", help="build the model, compare with models/mms4.xml, step it briefly")
    m.add_argument("--scenario", help="use this scenario's geometry instead of the default")
    m = msub.add_parser("export", help="regenerate models/mms4.xml from the generator")
    m.add_argument("--out", metavar="PATH", help="write here instead of models/mms4.xml")
    m = msub.add_parser("render", help="render the gear train at rest to a PNG (headless: EGL)")
    m.add_argument("--scenario", help="use this scenario's geometry instead of the default")
    m.add_argument("--out", metavar="PNG", default="gear_train.png", help="image path (default gear_train.png)")
    m.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    m.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    m = msub.add_parser("identify", help="measure ratio, free play, mesh stiffness/damping, inertias on the twin")
    m.add_argument("--scenario", help="use this scenario's geometry instead of the default")
    m.add_argument("--write", action="store_true", help="write the package's identified parameters (mms_twin/data/mms4.identified.json) for scenarios to use")
    m.add_argument("--out", metavar="PATH", help="write the identification to PATH")
    _add_frf_parser(msub)
    p.set_defaults(func=_cmd_model)

    p = sub.add_parser("calibrate", help="fit the twin to logs of a real machine (docs/calibration.md)")
    p.add_argument("logs", nargs="+", metavar="LOG", help="Parquet or CSV log(s), fitted jointly")
    p.add_argument("--scenario", required=True, metavar="BASE", help="scenario to start from (bounds, everything not fitted)")
    p.add_argument("--fit", nargs="+", metavar="KEY", help="what to fit (default: the default set; 'default KEY' widens it)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/<base>-calibration)")
    p.add_argument("--window", type=float, default=0.1, help="replay window, s (default 0.1)")
    p.add_argument("--budget", type=float, default=3.0, help="replay seconds per evaluation (default 3)")
    p.add_argument("--iterations", type=int, default=20, help="Levenberg-Marquardt iterations (default 20)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("excite", help="write a torque profile to record for calibration")
    p.add_argument("--scenario", required=True, metavar="BASE")
    p.add_argument("--out", required=True, metavar="PROFILE.csv")
    p.add_argument("--duration", type=float, default=20.0, help="s (default 20)")
    p.set_defaults(func=_cmd_excite)

    p = sub.add_parser("bench", help="physics and closed-loop speed on this machine, as ratios")
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per measurement")
    p.add_argument("--controller", default="proposed", help="controller for the closed-loop figures")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("sweep", help="run a scenario over a grid / Monte Carlo of its keys, controllers and seeds")
    p.add_argument("sweep", help="sweep .toml (scenarios/sweeps/)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/sweeps/<sweep>)")
    p.add_argument("--jobs", type=int, metavar="N", help="local worker processes (default: cores)")
    p.add_argument("--scheduler", metavar="ADDR", help="Dask scheduler address (tcp://host:8786), to run on a cluster")
    p.add_argument("--resume", action="store_true", help="continue the sweep in DIR: only the missing runs are done")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar (runs that diverge or fail are still named, and the result)")
    p.set_defaults(func=_cmd_sweep)

    _add_usability_parsers(parser, sub)
    _add_debug(parser, sub)
    return parser


def _add_debug(parser: argparse.ArgumentParser, sub: argparse._SubParsersAction) -> None:
    """``--debug`` before or after the command (and the model action)."""
    text = "on an internal error, print the traceback (for a bug report)"
    parser.add_argument("--debug", action="store_true", help=text)
    for p in sub.choices.values():
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=text)
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for q in action.choices.values():
                    q.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=text)



# --- report, list, frf, --version and the help texts (issue 14) ---------------------------------

EXIT_CODES_HELP = """exit codes:
  0    ok
  1    a check violated under --check (the envelope or a [check] bound)
  2    invalid input or environment (one line naming the file, the field and what was expected)
  2    also: the results are complete but the recording or live stream failed (sink_errors)
  3    the simulation diverged (what was recorded is kept)
  4    internal error (one line; --debug shows the traceback)
  130  interrupted by Ctrl-C (SIGINT); partial results kept, marked interrupted
  143  interrupted by SIGTERM; likewise"""

_EXAMPLES: dict[str, list[str]] = {
    "": ["mms-twin run scenarios/paper_sine.toml",
         "mms-twin compare scenarios/paper_sine.toml --seeds 3",
         "mms-twin report runs/paper_sine-compare-seed1/pid runs/paper_sine-compare-seed1/proposed",
         "mms-twin list controllers"],
    "run": ["mms-twin run scenarios/paper_sine.toml",
            "mms-twin run scenarios/paper_sine.toml --controller pid --seed 7 --duration 3",
            "mms-twin run scenarios/paper_sine.toml --set plant.geometry.circular_backlash=1e-3 "
            "--set reference.frequency=0.125",
            "mms-twin run runs/paper_sine-proposed-seed1/summary.json   # re-run what a summary recorded"],
    "validate": ["mms-twin validate scenarios/*.toml",
                 "mms-twin validate scenarios/paper_sine.toml --resolved > mine.json   # a scenario too",
                 "mms-twin validate --reference"],
    "compare": ["mms-twin compare scenarios/paper_sine.toml",
                "mms-twin compare scenarios/paper_sine.toml --controllers pid,proposed --seeds 5",
                "mms-twin compare scenarios/paper_sine.toml --set plant.geometry.circular_backlash=1e-3"],
    "report": ["mms-twin report runs/paper_sine-pid-seed1 runs/paper_sine-proposed-seed1 --out runs/mine",
               "mms-twin report runs/paper_sine-compare-seeds1-3   # every run folder inside"],
    "model": ["mms-twin model check", "mms-twin model render --out gear_train.png",
              "mms-twin model identify --write", "mms-twin model frf --out frf.png"],
    "bench": ["mms-twin bench", "mms-twin bench --seconds 1 --controller pid"],
    "list": ["mms-twin list controllers", "mms-twin list scenarios", "mms-twin list references"],
}


def _allowed_values() -> str:
    """The names a user may give: controllers and reference kinds (for the help texts)."""
    from mms_twin.control.registry import CONTROLLER_NAMES

    return (f"controllers: {', '.join(CONTROLLER_NAMES)}\n"
            f"reference kinds ([reference] kind): {', '.join(_reference_kinds())}")


def _reference_kinds() -> list[str]:
    import typing

    from mms_twin.run.reference import ReferenceSpec

    return [cls.kind for cls in typing.get_args(ReferenceSpec)]


def _epilog(command: str) -> str:
    examples = "\n".join(f"  {line}" for line in _EXAMPLES.get(command, []))
    parts = [f"examples:\n{examples}"] if examples else []
    if command in {"", "run", "compare", "validate", "list", "bench"}:
        parts.append(_allowed_values())
    parts.append(EXIT_CODES_HELP)
    return "\n\n".join(parts)


def _add_frf_parser(msub) -> None:
    m = msub.add_parser(
        "frf", help="plant frequency response from a chirp on the twin, with the lumped model's (Bode PNG)",
        description="Drive the twin's four motors with one chirp torque (motor side, open loop), "
        "estimate the frequency response load angle / mean motor torque and motor angle / mean "
        "motor torque, and draw it over the lumped model's response to the same chirp.",
    )
    m.add_argument("--scenario", help="use this scenario's geometry instead of the default")
    m.add_argument("--out", metavar="PNG", default="frf.png", help="Bode plot path (default frf.png); a .json beside it holds the data")
    m.add_argument("--seconds", type=float, default=4.0, help="simulated seconds of chirp (default 4)")
    m.add_argument("--f-min", type=float, default=1.0, help="chirp start frequency, Hz (default 1)")
    m.add_argument("--f-max", type=float, default=None,
                   help="chirp end frequency, Hz (default 900, past the mesh mode, or 0.9 of the "
                   "physics step's Nyquist frequency if that is lower)")
    m.add_argument("--amplitude", type=float, default=0.5, help="chirp torque amplitude per motor, N·m motor side (default 0.5)")
    m.add_argument("--offset", type=float, default=0.0,
                   help="constant torque per motor, N·m motor side, added to the chirp (default 0: "
                   "the train crosses the backlash at every half period)")
    m.set_defaults(func=_cmd_frf)


def _cmd_frf(args: argparse.Namespace, argv: Sequence[str]) -> int:
    for name in ("seconds", "f_min", "amplitude"):
        if not getattr(args, name) > 0:
            return _fail(f"--{name.replace('_', '-')}: must be > 0, got {getattr(args, name)}")
    if args.f_max is not None and not args.f_max > args.f_min:
        return _fail(f"--f-max: must be > --f-min = {args.f_min}, got {args.f_max}")
    from mms_twin.plant.geometry import GearTrainSpec
    from mms_twin.run.frf import frf_plot, measure_frf

    geometry = _load(args.scenario).plant.geometry if args.scenario else GearTrainSpec()
    nyquist = 0.5 / geometry.physics_timestep
    f_max = args.f_max if args.f_max is not None else min(900.0, 0.9 * nyquist)
    if not f_max < nyquist:
        return _fail(f"--f-max: must be below the Nyquist frequency {nyquist:g} Hz of the physics step, got {f_max:g}")
    if not f_max > args.f_min:
        return _fail(f"--f-min: must be below --f-max = {f_max:g}, got {args.f_min:g}")
    result = measure_frf(geometry, seconds=args.seconds, f_min=args.f_min, f_max=f_max,
                         amplitude=args.amplitude, offset=args.offset)
    path = frf_plot(result, args.out)
    print(result.summary())
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return EXIT_OK


def _run_dirs(paths: Sequence[str]) -> list[Path]:
    """Each PATH that holds a summary.json, or the run folders inside it (two levels down)."""
    found: list[Path] = []
    for text in paths:
        p = Path(text)
        if p.is_file() and p.name == "summary.json":
            p = p.parent
        if (p / "summary.json").is_file():
            found.append(p)
            continue
        inner = sorted(d.parent for d in [*p.glob("*/summary.json"), *p.glob("*/*/summary.json")])
        order = []
        if (p / "comparison.json").is_file():  # a compare folder: keep its controller order
            import json

            order = list(json.loads((p / "comparison.json").read_text(encoding="utf-8")))
        inner.sort(key=lambda d: order.index(d.relative_to(p).parts[0]) if d.relative_to(p).parts[0] in order else len(order))
        if not inner:
            raise FileNotFoundError(2, "no such run folder", f"{text}: summary.json")
        found.extend(inner)
    return found


def _cmd_report(args: argparse.Namespace, argv: Sequence[str]) -> int:
    import json

    from mms_twin.run.compare import write_report

    try:
        dirs = _run_dirs(args.runs)
    except FileNotFoundError as err:
        return _fail(f"{err.filename}: not found (expected a run folder holding summary.json and trace.parquet)")
    groups: dict[str, list[tuple[dict, Path]]] = {}
    keys: dict[str, str] = {}
    scenario_names = set()
    for d in dirs:
        try:
            summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            return _fail(f"{d / 'summary.json'}: not a readable summary ({err})")
        if not (d / "trace.parquet").is_file():
            return _fail(f"{d}: trace.parquet: missing (the run had outputs.trace = false); report needs the trace")
        scenario = dict(summary.get("scenario") or {})
        scenario.pop("seed", None)
        key = json.dumps(scenario, sort_keys=True)
        label = summary["controller"]
        if label in keys and keys[label] != key:  # same controller, another scenario: name by folder
            label = f"{summary['controller']} ({d.name})"
        keys.setdefault(label, key)
        scenario_names.add(summary.get("scenario_name", "?"))
        groups.setdefault(label, []).append((summary, d))
    name = " + ".join(sorted(scenario_names))
    out_dir = Path(args.out) if args.out else Path(os.environ.get("MMS_TWIN_RUNS", "runs")) / "report"
    write_report(groups, out_dir=out_dir, scenario_name=name, command=_command_line(argv))
    print((out_dir / "comparison.md").read_text())
    print(f"results in {out_dir}/: comparison.json, comparison.md, *.png (from {len(dirs)} run folders, nothing re-simulated)")
    return EXIT_OK


def _scenario_dir() -> Path:
    """The shipped ``scenarios/`` folder (source tree), else ./scenarios."""
    shipped = Path(__file__).resolve().parents[2] / "scenarios"
    return shipped if shipped.is_dir() else Path("scenarios")


def _cmd_list(args: argparse.Namespace, argv: Sequence[str]) -> int:
    if args.what == "controllers":
        from mms_twin.control.registry import CONTROLLER_NAMES

        for name in CONTROLLER_NAMES:
            print(name)
    elif args.what == "references":
        for kind in _reference_kinds():
            print(kind)
    else:
        from mms_twin.run.scenario import ScenarioError, scenario_data

        folder = _scenario_dir()
        for path in sorted(folder.glob("*.toml")):
            try:
                data = scenario_data(path)
            except ScenarioError as err:
                print(f"{path}  (invalid: {err.expected})")
                continue
            ci = " [CI]" if data.get("check", {}).get("ci") else ""
            print(f"{os.path.relpath(path)}{ci}  {data.get('description', '')}")
    return EXIT_OK


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("mms-twin")
    except metadata.PackageNotFoundError:
        from mms_twin import __version__

        return __version__


class _VersionAction(argparse.Action):
    """``--version``: prints ``mms-twin X.Y.Z`` and exits 0 (the version looked up only then)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):  # noqa: A002
        super().__init__(option_strings, dest=dest, default=default, nargs=0,
                         help=help or "print the version and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"mms-twin {_version()}")
        parser.exit()


def _add_usability_parsers(parser: argparse.ArgumentParser, sub) -> None:
    """--version, ``report``, ``list``, and examples/allowed values/exit codes on every --help."""
    parser.add_argument("--version", action=_VersionAction)
    p = sub.add_parser("report", help="comparison table and plots from existing run folders (no re-simulation)")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR",
                   help="run folders (holding summary.json and trace.parquet), or a folder of them "
                   "(a compare output); runs of one controller on one scenario are averaged over seeds")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/report)")
    p.set_defaults(func=_cmd_report)
    p = sub.add_parser("list", help="what there is: controllers, shipped scenarios, reference kinds")
    p.add_argument("what", choices=("controllers", "scenarios", "references"))
    p.set_defaults(func=_cmd_list)

    def decorate(p: argparse.ArgumentParser, command: str) -> None:
        # the epilog imports the registry: build it only when help is shown (validate stays fast)
        p.formatter_class = argparse.RawDescriptionHelpFormatter
        plain = p.format_help

        def format_help() -> str:
            p.epilog = _epilog(command)
            return plain()

        p.format_help = format_help  # type: ignore[method-assign]

    decorate(parser, "")
    for name, p in sub.choices.items():
        decorate(p, name)
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for child in action.choices.values():
                    decorate(child, name)


@contextlib.contextmanager
def _without_gl(renders: bool) -> Iterator[None]:
    """``MUJOCO_GL=disable`` while a command that does not render runs, unless it is set or MuJoCo
    is imported already (it reads the variable at import). Only ``model render`` draws with
    OpenGL; without it ``import mujoco`` skips GLFW, whose Python package starts a second
    interpreter to ask the library's version (~40 ms of every command's start-up)."""
    if renders or "MUJOCO_GL" in os.environ or "mujoco" in sys.modules:
        yield
        return
    os.environ["MUJOCO_GL"] = "disable"
    try:
        yield
    finally:
        os.environ.pop("MUJOCO_GL", None)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; the only place exceptions become exit codes (docs/contracts.md)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    previous = terminate_on_sigterm()
    try:
        args = build_parser().parse_args(argv)  # usage errors: argparse's SystemExit(2)
        with _without_gl(getattr(args, "model_command", None) == "render"):
            return int(args.func(args, argv))
    except KeyboardInterrupt as exc:
        code = interrupt_code(exc)
        by = "SIGTERM" if code == ExitCode.TERMINATED else "SIGINT"
        print(f"mms-twin: interrupted ({by}) outside the simulation loop; nothing of this run was written",
              file=sys.stderr)
        return code
    except Exception as exc:  # noqa: BLE001 - the top-level handler
        return _handle(exc, debug=debug)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _handle(exc: Exception, *, debug: bool) -> ExitCode:
    """One line and the exit code for an exception that reached the top."""
    from mms_twin.control.registry import ControllerError
    from mms_twin.io.run_dir import OutputDirError
    from mms_twin.run.scenario import ScenarioError

    if isinstance(exc, (ScenarioError, ControllerError, OutputDirError, InvalidInput)):
        return _fail(str(exc))
    if isinstance(exc, IsADirectoryError):
        return _fail(f"{exc.filename}: is a folder, expected a file")
    if isinstance(exc, FileNotFoundError) and exc.filename:
        return _fail(f"{exc.filename}: no such file")
    if isinstance(exc, OSError):  # the environment: permissions, a full disk, a lost network
        where = f"{exc.filename}: " if exc.filename else ""
        return _fail(f"{where}{exc.strerror or ' '.join(str(exc).split())}")
    if debug:
        traceback.print_exc()
    reason = " ".join(str(exc).split())
    hint = "" if debug else " (run again with --debug for the traceback)"
    return _fail(f"internal error, please report it: {type(exc).__name__}: {reason}{hint}", ExitCode.INTERNAL)


def console_main() -> None:
    """The ``mms-twin`` console script (and ``python -m mms_twin.cli``): :func:`main`, then exit.

    Before the interpreter shuts down, the garbage collector is frozen (:func:`gc.freeze`), so
    its final passes skip every object alive now. Over numba's typing and lowering registries
    those passes cost 0.3–0.5 s of each process's exit here (docs/plant.md, "Start-up"). By
    then every file of a run is closed, and ``atexit`` handlers still run (rerun's flush,
    ``weakref.finalize``). This happens only here, never in :func:`main`, so a caller that goes
    on (tests, a notebook) keeps its collector as it was.
    """
    code = main()
    import gc

    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    console_main()
