"""Registry: names, parameter types (frozen, documented defaults, extra keys forbidden), factory."""

from __future__ import annotations

import dataclasses

import numpy as np
import pydantic
import pytest

from mms_twin.control.base import Controller, DesignModel, Measurement, Reference
from mms_twin.control.bench import synthetic_inputs, tick_cost
from mms_twin.control.registry import (
    CONTROLLER_NAMES,
    default_params,
    make_controller,
    params_type,
    resolve_params,
)

DESIGN = DesignModel(gear_ratio=5.0, motor_inertia=0.05, load_inertia=1.0, mesh_stiffness=1e6,
                     mesh_damping=50.0, backlash_half_width=1e-3, torque_limit=5.0)


def _nested_types(kind):
    yield kind
    for f in dataclasses.fields(kind):
        if isinstance(f.type, type) and dataclasses.is_dataclass(f.type):
            yield from _nested_types(f.type)
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(default):
            yield from _nested_types(type(default))


def test_names():
    assert CONTROLLER_NAMES == ("pid", "dsc-fof", "dsc-chd", "dsc-chd-cbias", "proposed")


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_params_types_are_frozen_forbid_extra_and_have_defaults(name):
    kind = params_type(name)
    default = kind()
    for sub in _nested_types(kind):
        assert dataclasses.is_dataclass(sub)
        assert sub.__dataclass_params__.frozen
        assert sub.__pydantic_config__ == {"extra": "forbid"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        default.__setattr__(dataclasses.fields(kind)[0].name, 1.0)
    # the scenario's way in: a mapping through pydantic
    assert pydantic.TypeAdapter(kind).validate_python({}) == default
    assert resolve_params(name, default_params(name)) == default


def test_unknown_name_lists_the_valid_ones():
    with pytest.raises(ValueError) as err:
        params_type("lqr")
    assert str(err.value) == (
        "unknown controller 'lqr'; expected one of pid, dsc-fof, dsc-chd, dsc-chd-cbias, proposed "
        "or a plugin as module:attr"
    )
    with pytest.raises(ValueError):
        make_controller("lqr", None, design=DESIGN, control_period=1e-3,
                        rng=np.random.default_rng(0))


def test_unknown_and_invalid_keys_name_the_field():
    with pytest.raises(ValueError) as err:
        resolve_params("proposed", {"chd": {"epsilonx": 1.0}})
    assert str(err.value) == "controllers.proposed.chd.epsilonx: Unexpected keyword argument"
    with pytest.raises(ValueError) as err:
        resolve_params("proposed", {"chd": {"epsilon": 0.0}})
    assert "chd.epsilon must be > 0, got 0.0" in str(err.value)
    with pytest.raises(ValueError):
        resolve_params("pid", params_type("proposed")())


def test_partial_sub_table_keeps_the_other_defaults():
    p = resolve_params("proposed", {"bias": {"funnel": {"decay": 20.0}}, "k1": 30.0})
    assert p.k1 == 30.0 and p.bias.funnel.decay == 20.0
    assert p.bias.funnel.rho0 == params_type("proposed")().bias.funnel.rho0
    assert p.wesn_motor.enabled is False


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_controller_satisfies_the_protocol_and_is_deterministic(name):
    inputs = synthetic_inputs(300, design=DESIGN, control_period=1e-3)

    def run(seed):
        c = make_controller(name, None, design=DESIGN, control_period=1e-3,
                            rng=np.random.default_rng(seed))
        assert isinstance(c, Controller) and c.name == name
        out = [c.step(m, r) for m, r in inputs]
        c.reset()
        again = [c.step(m, r) for m, r in inputs]
        for a, b in zip(out, again):
            np.testing.assert_array_equal(a.motor_torque, b.motor_torque)
        return np.array([o.motor_torque for o in out]), out[-1]

    first, last = run(1)
    second, _ = run(1)
    np.testing.assert_array_equal(first, second)
    assert tuple(last.signals) == make_controller(
        name, None, design=DESIGN, control_period=1e-3, rng=np.random.default_rng(0)
    ).signal_names
    assert np.all(np.isfinite(first))


def test_tick_cost_is_the_fastest_pass_per_tick_after_a_warm_up(monkeypatch):
    """On a fake clock that a stub controller advances per step: warm-up steps are not timed,
    every timed pass starts from a reset and covers n_ticks steps, the fastest pass wins."""
    import mms_twin.control.bench as bench

    clock = {"now": 0.0}
    calls = {"steps": 0, "resets": 0}
    per_pass_cost = iter([3e-6, 1e-6, 2e-6])  # seconds per step in timed passes 1..3

    class Stub:
        cost = 50e-6  # warm-up steps: expensive, must not show in the result

        def step(self, m, r):
            calls["steps"] += 1
            clock["now"] += self.cost

        def reset(self):
            calls["resets"] += 1
            self.cost = next(per_pass_cost)

    monkeypatch.setattr(bench, "make_controller", lambda *a, **k: Stub())
    monkeypatch.setattr(bench.time, "perf_counter", lambda: clock["now"])
    cost = tick_cost("pid", n_ticks=400, design=DESIGN, repeats=3)
    assert cost == pytest.approx(1e-6, rel=1e-9)
    assert calls["resets"] == 3 and calls["steps"] == 200 + 3 * 400
    with pytest.raises(ValueError, match="n_ticks must be >= 1, got 0"):
        tick_cost("pid", n_ticks=0, design=DESIGN)


def test_measurement_types_are_untouched():
    m = Measurement(time=0.0, motor_angles=np.zeros(4), motor_velocities=np.zeros(4),
                    load_angle=0.0, load_velocity=0.0)
    c = make_controller("proposed", None, design=DESIGN, control_period=1e-3,
                        rng=np.random.default_rng(0))
    c.step(m, Reference(0.0, 0.0))
    assert np.all(m.motor_angles == 0.0)


@pytest.mark.parametrize("name", ["proposed", "dsc-chd-cbias"])
def test_compiled_tick_cost_times_the_controllers_own_tick(name):
    """The compiled figure's kernel gives, tick for tick, the commands ``step`` gives on the same
    inputs (so it times the real tick, not a stand-in); controllers without one get None."""
    import mms_twin.control.bench as bench

    inputs = synthetic_inputs(300, design=DESIGN, control_period=1e-3)
    stepped = make_controller(name, None, design=DESIGN, control_period=1e-3, rng=np.random.default_rng(0))
    expected = 0.0
    for m, r in inputs:
        expected += float(stepped.step(m, r).motor_torque[0])
    compiled = make_controller(name, None, design=DESIGN, control_period=1e-3, rng=np.random.default_rng(0))
    readings = np.array([[m.time, *m.motor_angles, *m.motor_velocities, m.load_angle, m.load_velocity]
                         for m, _ in inputs])  # fmt: skip
    references = np.array([[r.angle, r.velocity] for _, r in inputs])
    out = np.empty(8 + len(compiled.signal_names))
    assert bench._compiled_ticks(readings, references, out, *compiled.compiled_tick) == expected
    assert bench.compiled_tick_cost(name, n_ticks=50, repeats=1, design=DESIGN) > 0


@pytest.mark.parametrize("name", ["pid", "dsc-fof"])
def test_compiled_tick_cost_is_none_without_a_compiled_tick(name):
    from mms_twin.control.bench import compiled_tick_cost

    assert compiled_tick_cost(name, n_ticks=10, repeats=1, design=DESIGN) is None
