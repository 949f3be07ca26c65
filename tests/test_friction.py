"""Friction laws: odd, dissipative, the Stribeck shape, LuGre's steady state, explicit stability."""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest

from mms_twin.plant.friction import Friction, FrictionSpec, explicit_timestep_limit

STRIBECK = FrictionSpec(
    model="stribeck",
    coulomb=1.0,
    static=1.5,
    stribeck_velocity=0.1,
    viscous=0.5,
    smoothing_velocity=1e-3,
)
LUGRE = FrictionSpec(
    model="lugre",
    coulomb=1.0,
    static=1.5,
    stribeck_velocity=0.1,
    viscous=0.5,
    sigma0=1e4,
    sigma1=10.0,
)


def _curve(spec: FrictionSpec, v: np.ndarray) -> np.ndarray:
    return Friction(spec, v.size).torque(v, 1e-3)


def test_stribeck_is_odd_and_dissipative():
    v = np.concatenate([np.geomspace(1e-6, 10.0, 200), [0.0]])
    t_pos = _curve(STRIBECK, v)
    t_neg = _curve(STRIBECK, -v)
    np.testing.assert_array_equal(t_neg, -t_pos)
    assert np.all(t_pos * v >= 0.0)
    assert np.all(t_pos[v > 0] > 0.0)


def test_lugre_is_odd_and_dissipative_over_a_cycle():
    # Mirrored velocity histories give mirrored torques; over whole cycles it takes energy out.
    dt = 1e-4
    t = np.arange(0.0, 2.0, dt)
    v = 0.3 * np.sin(2 * math.pi * 2.0 * t)
    f = Friction(LUGRE, 2)
    torque = np.array([f.torque(np.array([vk, -vk]), dt) for vk in v])
    np.testing.assert_allclose(torque[:, 1], -torque[:, 0], rtol=0, atol=1e-12)
    work = np.sum(torque[:, 0] * v) * dt
    assert work > 0.5 * np.sum(np.abs(torque[:, 0] * v)) * dt


def test_stribeck_curve_peaks_near_zero_dips_then_rises_with_viscous_slope():
    s = STRIBECK
    v = np.linspace(1e-5, 2.0, 200001)
    torque = _curve(s, v)
    i_peak = int(np.argmax(torque[v < s.stribeck_velocity]))
    assert v[i_peak] < 0.2 * s.stribeck_velocity
    assert torque[i_peak] > s.coulomb + 0.9 * (s.static - s.coulomb)
    after = (v > v[i_peak]) & (v < 1.0)
    i_dip = int(np.argmin(np.where(after, torque, np.inf)))
    assert s.stribeck_velocity < v[i_dip] < 10 * s.stribeck_velocity
    assert s.coulomb < torque[i_dip] < torque[i_peak]
    slope = (torque[-1] - torque[-10001]) / (v[-1] - v[-10001])
    assert slope == pytest.approx(s.viscous, rel=1e-6)


def test_coulomb_viscous_is_static_equal_coulomb():
    s = FrictionSpec(model="stribeck", coulomb=0.2, static=0.2, viscous=0.1, smoothing_velocity=1e-4)
    v = np.array([0.01, 0.1, 1.0])
    np.testing.assert_allclose(_curve(s, v), 0.2 + 0.1 * v, rtol=1e-9)


@pytest.mark.parametrize("velocity", [-2.0, -0.05, 0.02, 0.1, 1.0])
def test_lugre_reaches_the_stribeck_steady_state(velocity):
    f = Friction(LUGRE, 1)
    for _ in range(2000):
        torque = f.torque(np.array([velocity]), 1e-3)
    stribeck = Friction(
        FrictionSpec(
            model="stribeck",
            coulomb=LUGRE.coulomb,
            static=LUGRE.static,
            stribeck_velocity=LUGRE.stribeck_velocity,
            viscous=LUGRE.viscous,
            smoothing_velocity=1e-9,
        ),
        1,
    ).torque(np.array([velocity]), 1e-3)
    assert torque[0] == pytest.approx(stribeck[0], rel=1e-9)


def test_lugre_bristle_update_is_stable_at_any_step():
    # The exact update never overshoots the steady deflection, however large sigma0·|v|·dt/g.
    f = Friction(LUGRE, 1)
    for dt in (1e-6, 1e-3, 1.0, 100.0):
        f.reset()
        f.torque(np.array([5.0]), dt)
        z = f.bristle_deflection[0]
        assert 0.0 < z <= LUGRE.coulomb / LUGRE.sigma0 * (1 + 1e-12) + (
            LUGRE.static - LUGRE.coulomb
        ) / LUGRE.sigma0


def test_lugre_holds_presliding_torque_at_rest_and_reset_releases_it():
    f = Friction(LUGRE, 1)
    f.torque(np.array([1e-3]), 1e-2)  # 10 µrad of presliding: a spring, well below breakaway
    held = f.torque(np.array([0.0]), 1e-3)[0]
    assert held == pytest.approx(LUGRE.sigma0 * f.bristle_deflection[0])
    assert 0.0 < held < LUGRE.static
    f.reset()
    assert f.torque(np.array([0.0]), 1e-3)[0] == 0.0


def _spin_down(spec: FrictionSpec, inertia: float, dt: float, v0: float, n: int) -> np.ndarray:
    f = Friction(spec, 1)
    v = np.array([v0])
    history = []
    for _ in range(n):
        v = v - dt * f.torque(v, dt) / inertia
        history.append(v[0])
    return np.array(history)


def test_explicit_stability_limit_separates_decay_from_chatter():
    inertia = 0.01
    limit = explicit_timestep_limit(STRIBECK, inertia)
    v0 = 0.1 * STRIBECK.smoothing_velocity  # inside the tanh's linear region
    stable = _spin_down(STRIBECK, inertia, 0.5 * limit, v0, 200)
    assert np.all(np.diff(np.abs(stable)) <= 0.0) and abs(stable[-1]) < 1e-3 * v0
    unstable = _spin_down(STRIBECK, inertia, 3.0 * limit, v0, 200)  # stability number 3 > 2
    assert np.max(np.abs(unstable[-50:])) > v0


def test_friction_refuses_a_timestep_beyond_its_stability_limit():
    inertia = 0.01
    limit = explicit_timestep_limit(STRIBECK, inertia)
    f = Friction(STRIBECK, 4, inertia=inertia)
    f.torque(np.zeros(4), 0.9 * limit)
    with pytest.raises(ValueError, match=r"friction timestep must be <= .* s for explicit stability"):
        f.torque(np.zeros(4), 2.0 * limit)


def test_none_gives_no_torque():
    np.testing.assert_array_equal(_curve(FrictionSpec(), np.array([-1.0, 0.0, 3.0])), 0.0)


def test_spec_validation_names_field_rule_and_value():
    with pytest.raises(ValueError, match=r"^friction\.static must be >= friction\.coulomb \(0\.2\), got 0\.1$"):
        FrictionSpec(coulomb=0.2, static=0.1)
    with pytest.raises(ValueError, match=r"^friction\.smoothing_velocity must be > 0, got 0\.0$"):
        FrictionSpec(smoothing_velocity=0.0)
    with pytest.raises(ValueError, match=r"^friction\.coulomb must be >= 0, got -1\.0$"):
        FrictionSpec(coulomb=-1.0)
    with pytest.raises(ValueError, match=r"^friction\.model must be one of"):
        FrictionSpec(model="dahl")  # type: ignore[arg-type]


def test_spec_rejects_unknown_keys_in_a_schema():
    adapter = pydantic.TypeAdapter(FrictionSpec)
    assert adapter.validate_python({"model": "lugre", "coulomb": 1, "static": 2}).model == "lugre"
    with pytest.raises(pydantic.ValidationError, match="viscus"):
        adapter.validate_python({"viscus": 0.1})
