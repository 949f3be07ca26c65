"""The compiled loop (run/fused.py): blocks of ticks in one compiled call give the trace, the
plant and the controller of the protocol path bit for bit — with encoder and disturbance noise,
through a divergence, a Ctrl-C inside a block and the arena guard — and it is taken only where
both sides are compiled and no fault acts."""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest

from mms_twin.data import DEFAULT_SCENARIO
from mms_twin.plant import period
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.sensors import SensorSpec
from mms_twin.plant.twin import TwinPlant
from mms_twin.run import fused as fused_module
from mms_twin.run.build import build_controller, make_plant, seeds
from mms_twin.run.faults import FaultSchedule
from mms_twin.run.loop import Termination, run_loop
from mms_twin.run.runner import sample_signals
from mms_twin.run.scenario import load_scenario

NOISY_SENSORS = SensorSpec(motor_noise_std=2e-5, load_noise_std=3e-6)
# every term of the disturbance on: the filtered noise and the motor sines draw per period
FULL_DISTURBANCE = DisturbanceSpec(load_constant=0.05, load_amplitude=0.3, load_frequency=1.0,
                                   motor_amplitude=0.01, motor_frequency=3.0, noise_std=0.05)


def scenario(seconds: float = 0.8, controller: str = "proposed", **plant):
    with resources.as_file(DEFAULT_SCENARIO) as path:
        base = load_scenario(path)
    return base.model_copy(update={"duration": seconds, "plant": base.plant.model_copy(update=plant)}
                           ).with_controller(controller)


def run(sc, *, compiled: bool, on_chunk=None, chunk_ticks: int = 1000, prepare=None):
    plant_rng, ctrl_rng = seeds(sc)
    plant, controller = make_plant(sc), build_controller(sc, rng=ctrl_rng)
    if prepare is not None:
        prepare(plant)
    calls = []

    def chunk(trace, start, stop):
        calls.append((start, stop))
        if on_chunk is not None:
            on_chunk(plant, start, stop)

    result = run_loop(plant, controller, sample_signals(sc), rng=plant_rng, on_chunk=chunk,
                      chunk_ticks=chunk_ticks, compiled=compiled)
    return result, plant, controller, calls


def everything(result, plant, controller) -> dict[str, np.ndarray]:
    """The trace and every state the next tick would start from."""
    out = {f"trace.{k}": v for k, v in result.trace.as_dict().items()}
    s = plant.state()
    out.update({"plant.motor_angles": s.motor_angles, "plant.mesh_torque": s.mesh_torque,
                "plant.scalars": np.array([s.time, s.load_angle, s.load_velocity, s.penetration]),
                "wesn_load": controller.wesn_load._weights.copy(),
                "wesn_motor": controller.wesn_motor._weights.copy(),
                "filters": controller.filters._bank.copy(),
                "noise_draw": plant._encoders._rng.standard_normal(3),
                "disturbance": np.concatenate([[plant._disturbance.torques(s.time + 1e-3)[0]],
                                               plant._disturbance.torques(s.time + 2e-3)[1]])})
    return out


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key], equal_nan=True), key


def count_steps(monkeypatch) -> list[int]:
    calls = [0]
    step = TwinPlant.step

    def counted(self, *args, **kw):
        calls[0] += 1
        return step(self, *args, **kw)

    monkeypatch.setattr(TwinPlant, "step", counted)
    return calls


@pytest.mark.parametrize("controller, plant", [
    ("proposed", {}),  # the default run: a load sine, noiseless encoders
    ("proposed", {"sensors": NOISY_SENSORS, "disturbance": FULL_DISTURBANCE}),
    ("dsc-chd", {"sensors": SensorSpec(motor_noise_std=2e-5)}),  # no bias law
    ("dsc-chd-cbias", {"sensors": SensorSpec(load_noise_std=3e-6)}),  # the constant bias
])
def test_compiled_blocks_give_the_bits_of_the_protocol_path(controller, plant, monkeypatch) -> None:
    sc = scenario(controller=controller, **plant)
    steps = count_steps(monkeypatch)
    reference = run(sc, compiled=False, chunk_ticks=333)
    assert steps[0] == sc.n_ticks
    steps[0] = 0
    fast = run(sc, compiled=True, chunk_ticks=333)
    assert steps[0] == 1  # tick 0 on the protocol path, every other tick in compiled blocks
    assert fast[0].termination is Termination.COMPLETED and fast[0].ticks == sc.n_ticks
    assert fast[3] == reference[3]  # on_chunk at the same ticks
    assert_same(everything(*reference[:3]), everything(*fast[:3]))
    assert fast[0].trace.as_dict()["mesh1_torque"].any()  # the teeth carried load


def test_a_divergence_inside_a_block_stops_where_and_as_the_protocol_path_does() -> None:
    sc = scenario(penetration_limit=1e-6)  # deeper than this at the first firm mesh
    reference, fast = run(sc, compiled=False)[0], run(sc, compiled=True)[0]
    assert reference.termination is Termination.DIVERGED and "tooth penetration" in reference.message
    assert 1 < reference.ticks < sc.n_ticks
    assert (fast.termination, fast.message, fast.ticks) == (reference.termination, reference.message,
                                                            reference.ticks)  # fmt: skip
    assert_same(fast.trace.as_dict(), reference.trace.as_dict())


def test_ctrl_c_inside_a_block_keeps_every_completed_row(monkeypatch) -> None:
    """SIGINT reaches Python only between compiled calls: the block that ran is in the trace,
    and the plant and the controller are where the protocol path leaves them after those ticks."""
    sc = scenario(sensors=NOISY_SENSORS, disturbance=FULL_DISTURBANCE)
    kernel, blocks = fused_module.run_ticks, [0]

    def interrupted(*args):
        status = kernel(*args)
        blocks[0] += 1
        if blocks[0] == 2:
            raise KeyboardInterrupt
        return status

    monkeypatch.setattr(fused_module, "run_ticks", interrupted)
    fast = run(sc, compiled=True)
    assert fast[0].termination is Termination.INTERRUPTED
    ticks = fast[0].ticks
    assert ticks == 1 + 2 * fused_module.BLOCK_TICKS
    short = sc.model_copy(update={"duration": ticks * sc.control_period})
    reference = run(short, compiled=False)
    assert reference[0].ticks == ticks
    fast_state, reference_state = everything(*fast[:3]), everything(*reference[:3])
    assert_same(fast_state, reference_state)


def test_the_arena_guard_inside_a_block_hands_the_run_to_the_python_path_with_the_same_bits() -> None:
    """The guard crossed at tick 300 (this model's arena use is flat, so a real crossing cannot
    be staged): the block stops after its first tick, the generators are put back for the ticks
    it did not run, and the run goes on on the bindings' mj_step."""
    sc = scenario(sensors=NOISY_SENSORS, disturbance=FULL_DISTURBANCE)

    def cross(plant, start, stop):
        if stop == 300:
            plant._arena_guard = -1.0
            if plant._period_config is not None:
                plant._period_config[period.ARENA_GUARD] = -1

    reference = run(sc, compiled=False, on_chunk=cross, chunk_ticks=100)
    fast = run(sc, compiled=True, on_chunk=cross, chunk_ticks=100)
    for _, plant, _, _ in (reference, fast):
        assert not plant.compiled_period and "left at t = 0.301 s" in plant.compiled_period_reason
    assert fast[3] == reference[3]
    assert_same(everything(*reference[:3]), everything(*fast[:3]))


def test_the_compiled_loop_is_taken_only_for_a_compiled_twin_and_dsc_without_faults() -> None:
    from mms_twin.control.dsc import DynamicSurfaceController
    from mms_twin.io.trace import TraceBuffer, standard_columns, trace_layout

    def reason(sc, *, faults=False, wrap=False, subclass=False):
        plant_rng, ctrl_rng = seeds(sc)
        plant, controller = make_plant(sc), build_controller(sc, rng=ctrl_rng)
        if wrap:
            plant.step = plant.step
        if subclass:
            controller.__class__ = type("Mine", (DynamicSurfaceController,), {})
        columns = standard_columns(controller.signal_names)
        made = fused_module.fused_ticks(plant, controller, TraceBuffer(columns, 4), trace_layout(columns),
                                        sample_signals(sc), faults=faults)  # fmt: skip
        return made if isinstance(made, str) else ""

    sc = scenario(0.01)
    assert reason(sc) == ""
    assert "faults" in reason(sc, faults=True)
    assert "wrapped" in reason(sc, wrap=True)
    assert "controller" in reason(sc, subclass=True)
    for controller in ("dsc-fof", "pid"):  # a first-order filter bank; another controller
        assert "controller" in reason(scenario(0.01, controller))
    assert "twin" in reason(scenario(0.01, kind="lumped"))


def test_a_run_with_faults_keeps_the_protocol_path(monkeypatch) -> None:
    from mms_twin.run.faults import LoadTorqueFault

    sc = scenario(0.2)
    schedule = FaultSchedule((LoadTorqueFault(kind="load_torque", start=0.05, torque=0.5),))
    steps = count_steps(monkeypatch)
    plant_rng, ctrl_rng = seeds(sc)
    result = run_loop(make_plant(sc), build_controller(sc, rng=ctrl_rng), sample_signals(sc),
                      rng=plant_rng, faults=schedule)
    assert result.ticks == sc.n_ticks and steps[0] == sc.n_ticks


def test_the_warm_up_loads_the_kernel_the_run_then_uses_and_moves_nothing() -> None:
    """mms-twin run loads run_ticks before its timed loop (its compile, once per install, is
    ~3 s): the warm-up must be the very specialisation the blocks call, and change no state."""
    sc = scenario(0.05, sensors=NOISY_SENSORS)
    plant_rng, ctrl_rng = seeds(sc)
    plant, controller = make_plant(sc), build_controller(sc, rng=ctrl_rng)
    plant.reset(np.random.default_rng(1))
    arrays = [a.copy() for a in (plant.data.qpos, plant.data.qvel, plant.period_block().work,
                                 *(x for x in controller.compiled_tick if isinstance(x, np.ndarray)))]
    assert fused_module.warm_up(plant, controller)
    after = [plant.data.qpos, plant.data.qvel, plant.period_block().work,
             *(x for x in controller.compiled_tick if isinstance(x, np.ndarray))]
    assert all(np.array_equal(a, b) for a, b in zip(arrays, after, strict=True))
    dispatcher = getattr(fused_module.run_ticks, "_dispatcher", fused_module.run_ticks)
    compiled = len(dispatcher.signatures)
    warmed = run_loop(plant, controller, sample_signals(sc), rng=plant_rng)
    assert len(dispatcher.signatures) == compiled, "the run compiled another specialisation"
    assert_same(warmed.trace.as_dict(), run(sc, compiled=False)[0].trace.as_dict())
    lumped = scenario(0.01, kind="lumped")
    assert not fused_module.warm_up(make_plant(lumped), build_controller(lumped, rng=seeds(lumped)[1]))
