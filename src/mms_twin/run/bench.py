"""``mms-twin bench``: speed on this machine, as ratios measured in one run.

Absolute figures depend on the machine and its load; the ratios (closed loop against bare
physics, controller tick against one control period of twin physics) are what to compare
between versions. Nothing here is asserted in tests.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from typing import Any
from importlib import resources
from pathlib import Path

import numpy as np

from mms_twin.data import DEFAULT_SCENARIO
from mms_twin.interface import N_MOTORS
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


def _default_duration() -> float:
    """s, the duration of the default scenario itself (``mms-twin run scenarios/paper_sine.toml``)."""
    with resources.as_file(DEFAULT_SCENARIO) as path:
        return load_scenario(path).duration


REPEATS = 3
"""Each figure is the best of this many runs: the least disturbed by other load."""


def _open_loop_period(scenario: Scenario) -> float:
    """Seconds of wall time per control period of the plant alone (reversing torque)."""
    plant = make_plant(scenario)
    n = scenario.n_ticks
    t = np.arange(n) * scenario.control_period
    torques = [np.full(N_MOTORS, v) for v in 0.3 * scenario.plant.torque_limit * np.sign(np.sin(2 * np.pi * 2.0 * t))]
    best = np.inf
    for _ in range(REPEATS):
        plant.reset(np.random.default_rng(0))
        plant.step(torques[0])  # compiled kernels load on first use: keep that out of the figure
        start = time.perf_counter()
        for torque in torques:
            plant.step(torque)
        best = min(best, (time.perf_counter() - start) / n)
    return best


def _closed_loop_period(scenario: Scenario, *, compiled: bool = True):
    """Best wall time per tick of the whole closed loop (sensors, controller, trace), and the
    trace of that run; ``compiled=False`` keeps every tick on the protocol path (no compiled
    blocks, run/fused.py)."""
    plant_rng, ctrl_rng = seeds(scenario)
    plant = make_plant(scenario)
    controller = build_controller(scenario, rng=ctrl_rng)
    signals = sample_signals(scenario)
    warm = Signals(*(getattr(signals, f.name)[:5] for f in dataclasses.fields(Signals)))
    run_loop(plant, controller, warm, rng=np.random.default_rng(0), compiled=compiled)
    best, result = np.inf, None
    for _ in range(REPEATS):
        start = time.perf_counter()
        result = run_loop(plant, controller, signals, rng=seeds(scenario)[0], compiled=compiled)
        best = min(best, (time.perf_counter() - start) / max(result.ticks, 1))
    return best, result


def _recorded_run_against_replay(scenario: Scenario) -> dict[str, float]:
    """Issue 15 goal 2, measured as the issue measured it: the ``mms-twin run`` code path
    (:func:`mms_twin.run.runner.execute`: closed loop, trace, Rerun recording to a file;
    ``wall_time_s``) against bare ``mj_step`` on the same model replaying the same run: at
    each tick the joints are put in the run's state at t_k and stepped one control period under
    its applied motor torques, only ``mj_step`` timed (no friction, disturbance, sensors,
    controller or trace: the physics floor of exactly those contacts; an open-loop replay of
    the torques alone drifts off the run within a second). Best of :data:`REPEATS` each,
    interleaved so both see the same load, in wall time (the issue's figure) and in process
    CPU time (``cpu_time_s``; on a shared machine far less disturbed by other load). The same
    run without its recording (``recording=False``: the loop and the trace) splits the gap into
    the loop's share and the recording's. Returns s per tick: ``run_wall``, ``replay_wall``,
    ``run_cpu``, ``replay_cpu``, ``loop_wall``, ``loop_cpu``.
    """
    import mujoco

    from mms_twin.interface import LOAD_NAME, MOTOR_NAMES
    from mms_twin.io.trace import motor_columns
    from mms_twin.run.runner import execute

    plant = make_plant(scenario)
    model = plant.model
    data = mujoco.MjData(model)
    actuators = np.array([model.actuator(n).id for n in MOTOR_NAMES], dtype=np.intp)
    joints = [model.joint(n) for n in (LOAD_NAME, *MOTOR_NAMES)]
    qpos_adr = np.array([model.jnt_qposadr[j.id] for j in joints], dtype=np.intp)
    dof_adr = np.array([model.jnt_dofadr[j.id] for j in joints], dtype=np.intp)
    substeps = plant.n_substeps
    def recorded(recording: bool = True) -> tuple[float, float, dict[str, np.ndarray]]:
        with tempfile.TemporaryDirectory() as tmp:
            run = execute(scenario, out_dir=Path(tmp), quiet=True, recording=recording)
        return run.summary["wall_time_s"], run.summary["cpu_time_s"], run.trace

    def replay(trace: dict[str, np.ndarray], clock) -> float:
        qpos = np.stack([trace["load_angle"], *(trace[c] for c in motor_columns("motor{i}_angle"))], axis=1)
        qvel = np.stack([trace["load_velocity"], *(trace[c] for c in motor_columns("motor{i}_velocity"))], axis=1)
        torques = np.stack([trace[c] for c in motor_columns("motor{i}_torque")], axis=1)
        mujoco.mj_resetData(model, data)
        elapsed = 0.0
        for k in range(len(torques)):
            data.qpos[qpos_adr] = qpos[k]
            data.qvel[dof_adr] = qvel[k]
            data.ctrl[actuators] = torques[k]
            start = clock()
            mujoco.mj_step(model, data, nstep=substeps)
            elapsed += clock() - start
        return elapsed

    recorded()  # compiled kernels, the rerun import and its first sink: not in the figure
    best = dict.fromkeys(("run_wall", "replay_wall", "run_cpu", "replay_cpu", "loop_wall", "loop_cpu"), np.inf)
    for _ in range(REPEATS):
        wall, cpu, trace = recorded()
        loop_wall, loop_cpu, _ = recorded(recording=False)
        ticks = max(len(trace["time"]), 1)
        figures = {"run_wall": wall, "run_cpu": cpu, "replay_wall": replay(trace, time.perf_counter),
                   "replay_cpu": replay(trace, time.process_time), "loop_wall": loop_wall, "loop_cpu": loop_cpu}
        best = {key: min(best[key], figures[key] / ticks) for key in best}
    return best


def _gym_step_period(scenario: Scenario) -> float | None:
    """Best wall time per ``step`` of the Gymnasium env in residual mode with zero actions (the
    same plant and ``proposed`` as the closed loop, plus the env's bookkeeping); None without
    gymnasium."""
    try:
        from mms_twin.run.gym_env import MMSTwinEnv
    except ImportError:
        return None
    env = MMSTwinEnv(scenario, residual=True, terminate_outside_envelope=False)
    zero = np.zeros(N_MOTORS)
    env.reset(seed=scenario.seed)
    env.step(zero)  # compiled kernels load on first use
    best = np.inf
    for _ in range(REPEATS):
        env.reset(seed=scenario.seed)
        steps, done = 0, False
        start = time.perf_counter()
        while not done:
            _, _, terminated, truncated, _ = env.step(zero)
            done = terminated or truncated
            steps += 1
        best = min(best, (time.perf_counter() - start) / steps)
    return best


def _cpu_model() -> str:
    """The processor's name (Linux: /proc/cpuinfo's ``model name``), else what ``platform`` says."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return " ".join(value.split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown processor"


def machine_line() -> str:
    """Where the figures come from: the processor, its logical cores and the load average when
    the bench started (a busy machine explains slow absolute figures), and the versions of
    what is timed (the ratios move with MuJoCo: docs/plant.md, "MuJoCo versions")."""
    import os
    import platform
    from importlib import metadata

    import mujoco

    def version(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "not installed"

    try:
        load = f", load average {os.getloadavg()[0]:.2f} at start"
    except (AttributeError, OSError):  # not on every platform
        load = ""
    return (f"machine: {_cpu_model()}, {os.cpu_count()} logical cores{load}; mujoco {mujoco.__version__}, "
            f"numba {version('numba')}, rerun-sdk {version('rerun-sdk')}, numpy {np.__version__}, "
            f"Python {platform.python_version()}")


def bench(*, seconds: float = 2.0, controller: str = "proposed") -> str:
    """Measure and format the figures (one run, same process, same load)."""
    from mms_twin.control.bench import compiled_tick_cost, tick_cost
    from mms_twin.io.rerun_sink import RerunSink
    from mms_twin.plant import narrow, pretest, proxy
    from mms_twin.plant.mjcf import baseline_model, build_model
    from mms_twin.plant.model_tools import bare_physics_rate
    from mms_twin.run.startup import startup_rows

    machine = machine_line()  # the load average before the bench's own load
    with resources.as_file(DEFAULT_SCENARIO) as path:  # child processes: before the load below
        startup = startup_rows(path, repeats=REPEATS)
    scenario = _scenario(seconds, controller)
    period = scenario.control_period
    geometry = scenario.plant.geometry
    substeps = int(round(period / geometry.physics_timestep))

    # Today's model against the one before the speed work (issue 15), the same drive, runs
    # interleaved so both see the same machine load; best of REPEATS each. The model before is
    # stepped by MuJoCo alone (none of our collision hooks installed, as it was stepped). Today's
    # is the proxy model (plant/proxy.py); to show what each lever gives, also the tooth model
    # (every tooth a geom, the same bits), and that one without the tooth-pair pre-test
    # (plant/pretest.py, same bits) and without the exact narrow phase (plant/narrow.py).
    current, teeth, before = build_model(geometry), build_model(geometry, proxies=False), baseline_model()

    def without(model: Any, *hooks: Any) -> dict[str, float]:
        for hook in hooks:
            hook.uninstall()
        try:
            return bare_physics_rate(model=model, seconds=seconds, hooks=False)
        finally:
            for hook in hooks:
                hook.install()

    runs = [(bare_physics_rate(model=current, seconds=seconds), without(before, pretest, narrow, proxy),
             bare_physics_rate(model=teeth, seconds=seconds), without(teeth, pretest), without(teeth, narrow))
            for _ in range(REPEATS)]  # fmt: skip
    bare, bare_before, bare_teeth, bare_plain, bare_convex = (
        max((r[i] for r in runs), key=lambda r: r["real_time_factor"]) for i in range(5))  # fmt: skip
    bare_period = substeps / bare["steps_per_second"]
    twin_period = _open_loop_period(scenario)
    closed_period, result = _closed_loop_period(scenario)
    protocol_period, _ = _closed_loop_period(scenario, compiled=False)
    design = design_model(scenario)
    ctrl_tick = tick_cost(controller, n_ticks=2000, repeats=REPEATS, design=design)
    ctrl_compiled = compiled_tick_cost(controller, n_ticks=2000, repeats=REPEATS, design=design)

    trace = result.trace
    with tempfile.TemporaryDirectory() as tmp:
        sink = RerunSink(recording_path=Path(tmp) / "bench.rrd", backlash_half_width=design.backlash_half_width,
                         model=getattr(make_plant(scenario), "model", None))
        start = time.perf_counter()
        sink.send_chunk(trace.as_dict())
        sink.close()
        record_tick = (time.perf_counter() - start) / max(len(trace), 1)

    # The run path over the default run's length (5x the other figures, at most its 10 s): a
    # recording's fixed cost (blueprint, meshes, closing the file: ~25 ms) is spread as in
    # `mms-twin run scenarios/paper_sine.toml`.
    run_seconds = min(5.0 * seconds, _default_duration())
    goal = _recorded_run_against_replay(_scenario(run_seconds, controller))
    run_tick, replay_tick = goal["run_wall"], goal["replay_wall"]
    gym_step = _gym_step_period(_scenario(seconds, "proposed"))
    lumped = _scenario(seconds, controller, kind="lumped")
    lumped_open = _open_loop_period(lumped)
    lumped_closed, _ = _closed_loop_period(lumped)

    rows = [
        ("bare mj_step, model before issue 15", f"{bare_before['steps_per_second']:,.0f} steps/s",
         f"{bare_before['real_time_factor']:.2f}x real time ({bare_before['physics_timestep'] * 1e3:g} ms)"),
        ("bare mj_step (gear proxies)", f"{bare['steps_per_second']:,.0f} steps/s", f"{bare['real_time_factor']:.2f}x real time"),
        ("  the same, every tooth a geom", f"{bare_teeth['steps_per_second']:,.0f} steps/s",
         f"{bare_teeth['real_time_factor']:.2f}x real time"),
        ("    and without the tooth-pair pre-test", f"{bare_plain['steps_per_second']:,.0f} steps/s",
         f"{bare_plain['real_time_factor']:.2f}x real time"),
        ("    and MuJoCo's narrow phase for teeth", f"{bare_convex['steps_per_second']:,.0f} steps/s",
         f"{bare_convex['real_time_factor']:.2f}x real time"),
        ("twin plant, open loop", f"{twin_period * 1e6:.0f} us/period", f"{period / twin_period:.2f}x real time"),
        (f"closed loop twin + {controller}", f"{closed_period * 1e6:.0f} us/tick", f"{period / closed_period:.2f}x real time"),
        ("  the same, every tick on the protocol path", f"{protocol_period * 1e6:.0f} us/tick",
         f"{period / protocol_period:.2f}x real time"),
        (f"mms-twin run path, {run_seconds:g} s (loop+trace+.rrd)", f"{run_tick * 1e6:.0f} us/tick",
         f"{period / run_tick:.2f}x real time"),
        ("  the same run without its recording", f"{goal['loop_wall'] * 1e6:.0f} us/tick",
         f"{period / goal['loop_wall']:.2f}x real time"),
        ("bare mj_step replaying that run", f"{replay_tick * 1e6:.0f} us/period",
         f"{period / replay_tick:.2f}x real time"),
        (f"{controller} tick alone", f"{ctrl_tick * 1e6:.1f} us/tick", f"{ctrl_tick / twin_period:.1%} of a twin period"),
        ("  the same called from compiled code, as the loop runs it",
         "(no compiled tick)" if ctrl_compiled is None else f"{ctrl_compiled * 1e6:.2f} us/tick",
         "" if ctrl_compiled is None else f"{ctrl_compiled / replay_tick:.1%} of that replay's period"),
        ("Rerun recording", f"{record_tick * 1e6:.1f} us/tick", f"{record_tick / twin_period:.1%} of a twin period"),
        ("lumped plant, open loop", f"{lumped_open * 1e6:.1f} us/period", f"{period / lumped_open:.1f}x real time"),
        (f"closed loop lumped + {controller}", f"{lumped_closed * 1e6:.1f} us/tick", f"{period / lumped_closed:.1f}x real time"),
    ]
    rows += startup
    if gym_step is None:
        rows.append(("gym env step, residual proposed", "(gymnasium not installed)", ""))
    else:
        rows.append(("gym env step, residual proposed", f"{gym_step * 1e6:.0f} us/step",
                     f"{period / gym_step:.2f}x real time"))
    width = max(len(r[0]) for r in rows)
    lines = [
        f"mms-twin bench: {seconds:g} s simulated per figure, control period {period * 1e3:g} ms, "
        f"physics timestep {geometry.physics_timestep * 1e3:g} ms ({substeps} substeps); "
        f"best of {REPEATS} runs each",
        f"  {machine}",
    ]
    lines += [f"  {a:<{width}}  {b:>18}  {c}" for a, b, c in rows]
    lines += [
        "ratios (the figures to compare between versions; absolute times vary with machine load):",
        f"  bare physics, now / before issue 15 (simulated s per wall s): "
        f"{bare['real_time_factor'] / bare_before['real_time_factor']:.2f}",
        f"  bare physics, gear proxies / every tooth a geom: {bare['real_time_factor'] / bare_teeth['real_time_factor']:.2f}",
        f"  bare physics, tooth-pair pre-test on / off:    {bare_teeth['real_time_factor'] / bare_plain['real_time_factor']:.2f}",
        f"  bare physics, exact narrow phase / MuJoCo's:   {bare_teeth['real_time_factor'] / bare_convex['real_time_factor']:.2f}",
        f"  closed loop / bare physics per control period: {closed_period / bare_period:.2f}",
        f"  run with recording / bare mj_step of that run (issue 15 goal 2): {run_tick / replay_tick:.2f} wall,"
        f" {goal['run_cpu'] / goal['replay_cpu']:.2f} CPU time",
        f"    of which the loop (that run without its recording / the replay): {goal['loop_wall'] / replay_tick:.2f} wall,"
        f" {goal['loop_cpu'] / goal['replay_cpu']:.2f} CPU time",
    ]
    if ctrl_compiled is not None:
        lines.append(f"    of which the {controller} tick alone (compiled tick / the replay's period): "
                     f"{1 + ctrl_compiled / replay_tick:.2f}")
    lines += [
        f"  closed loop / twin plant alone:                {closed_period / twin_period:.2f}",
        f"  closed loop, compiled blocks / protocol path:  {closed_period / protocol_period:.2f}",
        f"  {controller} tick / twin physics period:        {ctrl_tick / twin_period:.3f}",
    ]
    if gym_step is not None and controller == "proposed":
        lines.append(f"  gym env step / closed loop tick (proposed):    {gym_step / closed_period:.2f}")
    return "\n".join(lines)


# -- many twins at once: mujoco.batch against separate processes (docs/plant.md, "Many twins") --
_BANK_GAINS = (40.0, 4.0)  # N·m/rad, N·m·s/rad, motor side per motor: a stiff PD on the load angle


def _bank_torques(t: float, load_angle: np.ndarray, load_velocity: np.ndarray,
                  phase: np.ndarray, limit: float) -> np.ndarray:
    """One vectorised controller bank: every simulation tracks 0.5·sin(pi t/2 + phase) rad with
    the same PD law, all four motors the same torque, shape (nsim,) in -> (nsim,) N·m out."""
    kp, kd = _BANK_GAINS
    ref = 0.5 * np.sin(0.5 * np.pi * t + phase)
    ref_v = 0.25 * np.pi * np.cos(0.5 * np.pi * t + phase)
    return np.clip(kp * (ref - load_angle) + kd * (ref_v - load_velocity), -limit, limit)


def _process_job(args: tuple[Any, float, float, int, float]) -> tuple[np.ndarray, float]:
    """One simulation in its own process (the pool's worker): the bank on one row, mj_step."""
    import mujoco

    from mms_twin.plant.mjcf import build_model

    geometry, seconds, period, substeps, phase = args
    model = build_model(geometry)  # with the twin's collision hooks; later jobs copy its cache
    data = mujoco.MjData(model)
    load = int(model.jnt_qposadr[model.joint("load").id])
    load_v = int(model.jnt_dofadr[model.joint("load").id])
    ph = np.array([phase])
    start = time.perf_counter()
    for k in range(round(seconds / period)):
        u = _bank_torques(k * period, data.qpos[load:load + 1], data.qvel[load_v:load_v + 1], ph, 5.0)
        data.ctrl[:] = u[0]
        mujoco.mj_step(model, data, nstep=substeps)
    return data.qpos.copy(), time.perf_counter() - start


def batch_throughput(nsim: int, *, seconds: float = 0.5, workers: int = 2) -> dict[str, float]:
    """Simulated seconds per wall second for ``nsim`` twins of the default model under one
    vectorised controller bank: one :class:`mujoco.batch.Batch` on ``workers`` threads against a
    pool of ``workers`` processes running one simulation each (warm pool: start-up excluded),
    both with the twin's collision hooks. Also reports whether every batch row equals its
    single-process run bit for bit."""
    import concurrent.futures
    import multiprocessing

    import mujoco
    import mujoco.batch

    from mms_twin.plant.geometry import GearTrainSpec
    from mms_twin.plant.mjcf import build_model

    # the twin's model (with the teeth's polygons, which models/mms4.xml does not carry) and its
    # collision hooks, which the batch's threads step with too; the workers build their own
    # from the geometry: MjModel does not pickle
    geometry = GearTrainSpec()
    model = build_model(geometry)
    period = 1e-3
    substeps = max(1, round(period / model.opt.timestep))
    phase = np.linspace(0.0, 1.0, nsim)
    batch = mujoco.batch.Batch(model, nsim=nsim, nthread=workers)
    qpos, qvel, ctrl = batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
    load = int(model.jnt_qposadr[model.joint("load").id])
    load_v = int(model.jnt_dofadr[model.joint("load").id])
    start = time.perf_counter()
    for k in range(round(seconds / period)):
        u = _bank_torques(k * period, qpos[:, load], qvel[:, load_v], phase, 5.0)
        ctrl[:] = u[:, None]
        batch.step(nstep=substeps)
    batch_wall = time.perf_counter() - start
    batch_qpos = qpos.copy()

    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        list(pool.map(_process_job, [(geometry, period, period, substeps, 0.0)] * workers))  # warm up
        start = time.perf_counter()
        results = list(pool.map(_process_job, [(geometry, seconds, period, substeps, p) for p in phase]))
        process_wall = time.perf_counter() - start
    identical = all(np.array_equal(q, batch_qpos[i]) for i, (q, _) in enumerate(results))
    return {
        "nsim": nsim,
        "batch_sim_s_per_wall_s": nsim * seconds / batch_wall,
        "process_sim_s_per_wall_s": nsim * seconds / process_wall,
        "bit_identical": identical,
    }
