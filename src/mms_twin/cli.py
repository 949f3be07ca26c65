"""The ``mms-twin`` command: a thin layer over ``run/``, ``plant/`` and ``io/``.

Exit codes (docs/contracts.md): 0 ok; 1 envelope or bound violated under ``--check``; 2 invalid input
(one line naming the file, the field and what was expected); 3 the simulation diverged; 130 a
run stopped by Ctrl-C (what was recorded until then is written, marked ``interrupted``).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

EXIT_OK, EXIT_ENVELOPE, EXIT_INVALID, EXIT_DIVERGED = 0, 1, 2, 3


def _fail(message: str, code: int = EXIT_INVALID) -> int:
    print(f"mms-twin: error: {message}", file=sys.stderr)
    return code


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

    scenario = _load(args.scenario)
    if args.controller:
        error = _unknown_controllers([args.controller])
        if error:
            return _fail(f"--controller: {error}")
        scenario = scenario.with_controller(args.controller)
    out_dir = Path(args.out) if args.out else default_out_dir(scenario)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        return _fail(f"--out: cannot create the output directory {out_dir} ({err.strerror})")
    outcome = run_scenario(
        scenario,
        out_dir=out_dir,
        spawn=args.spawn,
        connect_url=args.connect,
        check=args.check,
        quiet=args.quiet,
        command=_command_line(argv),
    )
    s, m = outcome.summary, outcome.summary["metrics"]
    print(
        f"{scenario.name} [{scenario.controller}, {s['plant']}] {s['termination']}: "
        f"{s['sim_time_s']:.3f} of {scenario.duration:g} s simulated in {s['wall_time_s']:.2f} s"
    )
    if s["termination"] != "completed":
        print(f"  {s['message']}; the files hold what was recorded until then", file=sys.stderr)
    print(
        f"  rms error {m['rms_error']:.3e} rad, max |e| {m['max_abs_error']:.3e} rad, "
        f"reversal peak {m['reversal_peak_error']:.3e} rad, "
        f"envelope {'ok' if s['envelope_ok'] else 'VIOLATED'} "
        f"({m['envelope_violation_fraction']:.2%} of samples outside)"
    )
    for key, c in s["bound_checks"].items():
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
        return EXIT_OK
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
    return EXIT_OK


def _cmd_compare(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from mms_twin.control.registry import CONTROLLER_NAMES
    from mms_twin.run.compare import compare

    scenario = _load(args.scenario)
    names = (
        [n.strip() for n in args.controllers.split(",") if n.strip()]
        if args.controllers is not None
        else list(CONTROLLER_NAMES)
    )
    error = _unknown_controllers(names)
    if error:
        return _fail(f"--controllers: {error}")
    out_dir = Path(args.out) if args.out else Path(os.environ.get("MMS_TWIN_RUNS", "runs")) / f"{scenario.name}-compare"
    print(f"comparing {', '.join(names)} on {scenario.name}"
          f"{f' over {args.seeds} seeds' if args.seeds > 1 else ''} ...")
    if args.seeds < 1:
        return _fail(f"--seeds: must be >= 1, got {args.seeds}")
    if not scenario.outputs.trace:
        return _fail(f"{args.scenario}: outputs.trace: compare needs trace = true (its plots read the traces)")
    summaries = compare(
        scenario, names, out_dir=out_dir, seeds=args.seeds, jobs=args.jobs,
        scheduler=args.scheduler, command=_command_line(argv),
    )
    print((out_dir / "comparison.md").read_text())
    print(f"results in {out_dir}/: comparison.json, comparison.md, *.png, one folder per controller")
    diverged = [n for n, s in summaries.items() if s["termination"] == "diverged"]
    return EXIT_DIVERGED if diverged else EXIT_OK


def _cmd_model(args: argparse.Namespace, argv: Sequence[str]) -> int:
    if args.model_command == "render" and not os.environ.get("DISPLAY") and "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless: MuJoCo picks its GL backend at import
    from mms_twin.plant import model_tools
    from mms_twin.plant.geometry import GearTrainSpec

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
    return EXIT_OK


def _cmd_bench(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from mms_twin.run.bench import bench

    error = _unknown_controllers([args.controller])
    if error:
        return _fail(f"--controller: {error}")
    if not args.seconds > 0:
        return _fail(f"--seconds: must be > 0, got {args.seconds}")

    print(bench(seconds=args.seconds, controller=args.controller))
    return EXIT_OK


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
    parser = argparse.ArgumentParser(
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from mms_twin.run.scenario import ScenarioError

    try:
        return args.func(args, argv)
    except ScenarioError as err:
        return _fail(str(err))
    except FileNotFoundError as err:
        return _fail(f"{err.filename}: no such file")


if __name__ == "__main__":
    sys.exit(main())
