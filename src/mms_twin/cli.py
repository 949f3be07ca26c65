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
import math
import os
import shlex
import signal
import sys
import traceback
from collections.abc import Sequence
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
    """'' if every name is a registered controller, else the one-line reason."""
    from mms_twin.control.registry import CONTROLLER_NAMES

    if not names:
        return f"expected one or more of {', '.join(CONTROLLER_NAMES)}, got none"
    unknown = [n for n in names if n not in CONTROLLER_NAMES]
    if unknown:
        return f"must be among {', '.join(CONTROLLER_NAMES)}, got {', '.join(map(repr, unknown))}"
    return ""


def _command_line(argv: Sequence[str]) -> str:
    return "mms-twin " + " ".join(shlex.quote(a) for a in argv)


def _load(path: str):
    from mms_twin.run.scenario import load_scenario

    return load_scenario(path)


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
    scenario = _load(args.scenario)
    if args.controller is not None:
        scenario = scenario.with_controller(args.controller)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario)
    outcome = run_scenario(
        scenario,
        out_dir=out_dir,
        spawn=args.spawn,
        connect_url=args.connect,
        check=args.check,
        quiet=args.quiet,
        command=_command_line(argv),
        force=args.force,
    )
    s, m = outcome.summary, outcome.summary["metrics"]
    print(
        f"{scenario.name} [{scenario.controller}, {s['plant']}] {s['termination']}: "
        f"{s['sim_time_s']:.3f} of {scenario.duration:g} s simulated in {s['wall_time_s']:.2f} s"
    )
    completed = s["termination"] == "completed"
    if not completed:
        print(f"  {s['message']}; the files hold what was recorded until then", file=sys.stderr)
    fraction = m["envelope_violation_fraction"]
    if not completed:
        envelope = f"envelope not judged (run {s['termination']})"
    else:
        envelope = (f"envelope {'ok' if s['envelope_ok'] else 'VIOLATED'} "
                    f"({_num(fraction, '.2%', '')} of samples outside)")
    print(
        f"  rms error {_num(m['rms_error'])}, max |e| {_num(m['max_abs_error'])}, "
        f"reversal peak {_num(m['reversal_peak_error'])}, {envelope}"
    )
    for key, c in s["bound_checks"].items():
        if c["value"] is None:
            print(f"  {key} <= {c['bound']:.3e}: FAILED, {c['reason']}")
        else:
            print(f"  {key} {c['value']:.3e} <= {c['bound']:.3e}: {'ok' if c['ok'] else 'FAILED'}")
    files = [f for f in s["files"].values() if f]
    print(f"results in {out_dir}/: {', '.join(files)}")
    if s["files"]["recording"]:
        print(f"  view: rerun {out_dir / 'recording.rrd'}")
    return outcome.exit_code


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


def _cmd_compare(args: argparse.Namespace, argv: Sequence[str]) -> int:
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
    scenario = _load(args.scenario)
    if not scenario.outputs.trace:
        return _fail(f"{args.scenario}: outputs.trace: compare needs trace = true (its plots read the traces)")
    out_dir = Path(args.out) if args.out else Path(os.environ.get("MMS_TWIN_RUNS", "runs")) / f"{scenario.name}-compare"
    print(f"comparing {', '.join(names)} on {scenario.name}"
          f"{f' over {args.seeds} seeds' if args.seeds > 1 else ''} ...")
    summaries = compare(
        scenario, names, out_dir=out_dir, seeds=args.seeds, jobs=args.jobs,
        scheduler=args.scheduler, command=_command_line(argv), force=args.force,
    )
    print((out_dir / "comparison.md").read_text())
    print(f"results in {out_dir}/: comparison.json, comparison.md, *.png, one folder per controller")
    ends = {s["termination"] for s in summaries.values()}
    if "interrupted" in ends:
        by_sigterm = any("SIGTERM" in s["message"] for s in summaries.values())
        return ExitCode.TERMINATED if by_sigterm else ExitCode.INTERRUPTED
    if "errored" in ends:
        return ExitCode.INTERNAL
    return ExitCode.DIVERGED if "diverged" in ends else ExitCode.OK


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
    p.add_argument("--controller", metavar="NAME", help="override the scenario's controller")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--spawn", action="store_true", help="open the Rerun viewer and stream live")
    live.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer (rerun+http://host:9876/proxy)")
    p.add_argument("--check", action="store_true", help="exit 1 if the envelope or a [check] bound is violated")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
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
    p.add_argument("--controllers", metavar="A,B,...", help="comma-separated names (default: all)")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-compare)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="runs per controller, seeds SEED..SEED+N-1 from the scenario's seed; the table shows means")
    p.add_argument("--jobs", type=int, metavar="N", help="local worker processes (default: cores)")
    p.add_argument("--scheduler", metavar="ADDR", help="Dask scheduler address, to run on a cluster")
    p.add_argument("--force", action="store_true",
                   help="replace an earlier comparison in the output folder (default: refuse, exit 2)")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("model", help="the gear-train model: check, export, identify")
    msub = p.add_subparsers(dest="model_command", required=True, metavar="ACTION")
    m = msub.add_parser("check", help="build the model, compare with models/mms4.xml, step it briefly")
    m.add_argument("--scenario", help="use this scenario's geometry instead of the default")
    m = msub.add_parser("export", help="regenerate models/mms4.xml from the generator")
    m.add_argument("--out", metavar="PATH", help="write here instead of models/mms4.xml")
    m = msub.add_parser("render", help="render the gear train at rest to a PNG (headless: EGL)")
    m.add_argument("--scenario", help="use this scenario's geometry instead of the default")
    m.add_argument("--out", metavar="PNG", default="gear_train.png", help="image path (default gear_train.png)")
    m.add_argument("--width", type=int, default=640)
    m.add_argument("--height", type=int, default=480)
    m = msub.add_parser("identify", help="measure ratio, free play, mesh stiffness/damping, inertias on the twin")
    m.add_argument("--scenario", help="use this scenario's geometry instead of the default")
    m.add_argument("--write", action="store_true", help="write models/mms4.identified.json for scenarios to use")
    m.add_argument("--out", metavar="PATH", help="write the identification to PATH")
    p.set_defaults(func=_cmd_model)

    p = sub.add_parser("bench", help="physics and closed-loop speed on this machine, as ratios")
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per measurement")
    p.add_argument("--controller", default="proposed", help="controller for the closed-loop figures")
    p.set_defaults(func=_cmd_bench)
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


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; the only place exceptions become exit codes (docs/contracts.md)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    previous = terminate_on_sigterm()
    try:
        args = build_parser().parse_args(argv)  # usage errors: argparse's SystemExit(2)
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
    from mms_twin.io.run_dir import OutputDirError
    from mms_twin.run.scenario import ScenarioError

    if isinstance(exc, (ScenarioError, OutputDirError, InvalidInput)):
        return _fail(str(exc))
    if isinstance(exc, IsADirectoryError):
        return _fail(f"{exc.filename}: is a folder, expected a file")
    if isinstance(exc, OSError):  # the environment: permissions, a full disk, a lost network
        where = f"{exc.filename}: " if exc.filename else ""
        return _fail(f"{where}{exc.strerror or ' '.join(str(exc).split())}")
    if debug:
        traceback.print_exc()
    reason = " ".join(str(exc).split())
    hint = "" if debug else " (run again with --debug for the traceback)"
    return _fail(f"internal error, please report it: {type(exc).__name__}: {reason}{hint}", ExitCode.INTERNAL)


if __name__ == "__main__":
    sys.exit(main())
