"""Bias torque (docs/method.md §5): zero sum, zero when off, hysteresis, preload sign, adaptation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mms_twin.control.bias_torque import (
    PAIR_SIGNS,
    AdaptiveBiasParams,
    AdaptiveBiasTorque,
    ConstantBiasParams,
    ConstantBiasTorque,
)

T = 1.0e-3
ALPHA = 1.0e-3


def _law(**kw):
    return AdaptiveBiasTorque(
        AdaptiveBiasParams(**kw), backlash_half_width=ALPHA, mesh_stiffness=1e6, period=T
    )


def test_bias_sums_to_zero_and_keeps_each_motors_flank():
    rng = np.random.default_rng(0)
    law = _law()
    for k in range(3000):
        z = rng.uniform(-3 * ALPHA, 3 * ALPHA, 4)
        demand = 0.5 * math.sin(0.003 * k)
        w = law.update(k * T, z, demand)
        assert abs(w.sum()) < 1e-12
        assert np.all(np.asarray(PAIR_SIGNS) * w >= 0.0)  # preload sign kept


def test_bias_is_exactly_zero_when_off():
    law = _law()
    z = np.full(4, ALPHA * 1.001)
    for k in range(500):
        w = law.update(k * T, z, 5.0)  # large demand: never on
        assert law.beta == 0.0 and np.all(w == 0.0)


def test_activation_has_hysteresis_and_does_not_chatter():
    # Slow reversing demand with ripple below the hysteresis width: one on and one off per
    # zero crossing of the demand.
    rng = np.random.default_rng(1)
    law = _law()
    t = np.arange(0.0, 8.0, T)
    demand = 2.0 * np.cos(np.pi / 2 * t) + rng.uniform(-0.1, 0.1, t.size)
    z = np.full(4, ALPHA)
    active = np.zeros(t.size, bool)
    for k, tk in enumerate(t):
        z[:] = ALPHA if demand[k] > 0 else -ALPHA
        law.update(tk, z, float(demand[k]))
        active[k] = law.active
    switches = np.count_nonzero(np.diff(active.astype(int)))
    crossings = np.count_nonzero(np.diff(np.sign(np.cos(np.pi / 2 * t))))
    assert switches == 2 * crossings
    # on only while the demand is small
    assert np.all(np.abs(demand[active]) < 0.6 + 0.1 + 1e-9)


def test_beta_ramps_and_funnel_restarts_at_switch_on():
    law = _law(ramp_time=5e-3, min_dwell=0.0)
    z = np.array([ALPHA, ALPHA, -ALPHA, -ALPHA])
    law.update(0.0, z, 0.0)
    assert law.active and 0 < law.beta < 1
    assert law.funnel_radius == law.rho0
    for k in range(1, 100):
        law.update(k * T, z, 0.0)
    assert law.beta == 1.0 and law.funnel_radius < 0.1 * law.rho0
    for k in range(100, 200):
        law.update(k * T, z, 5.0)  # off
    assert law.beta == 0.0
    law.update(200 * T, z, 0.0)  # on again: the funnel starts over
    assert law.funnel_radius == law.rho0


def test_preload_grows_while_a_motor_is_out_of_its_flank_and_stays_projected():
    law = _law(adaptation_rate=5.0, leakage=0.1, max_preload=1.0)
    start = law.preload
    z = np.array([ALPHA, ALPHA, ALPHA, ALPHA])  # motors 3-4 on the wrong flank
    for k in range(2000):
        law.update(k * T, z, 0.0)
        assert 0.0 <= law.preload <= 1.0
    assert law.preload > start
    # seated on both flanks with nothing to correct: it leaks back toward zero
    law2 = _law(adaptation_rate=5.0, leakage=1.0)
    z_ok = np.array([ALPHA, ALPHA, -ALPHA, -ALPHA])
    for k in range(3000):
        law2.update(k * T, z_ok, 0.0)
    assert law2.preload < 0.5 * start


def test_lost_contact_turns_the_bias_on_but_a_crossing_after_switch_off_does_not():
    law = _law(torque_on=0.1, torque_off=1.0, min_dwell=0.0)
    seated = np.full(4, 1.2 * ALPHA)
    law.update(0.0, seated, 0.5)  # demand between the thresholds, all seated: stays off
    law.update(T, seated, 0.5)
    assert not law.active
    law.update(2 * T, np.array([1.2 * ALPHA, 0.0, 1.2 * ALPHA, 1.2 * ALPHA]), 0.5)
    assert law.active  # motor 2 left the driving flank
    law.update(3 * T, seated, 2.0)  # demand high: off
    assert not law.active
    crossing = np.array([1.2 * ALPHA, 1.2 * ALPHA, 0.0, -0.5 * ALPHA])  # 3-4 still coming over
    law.update(4 * T, crossing, 0.5)
    assert not law.active


def _switches_and_beta(law, demand, z):
    """Feed a demand sequence (one value per tick); return the activity and β per tick."""
    active = np.zeros(len(demand), bool)
    beta = np.zeros(len(demand))
    for k, d in enumerate(demand):
        law.update(k * T, z, float(d))
        active[k], beta[k] = law.active, law.beta
    return active, beta


def test_nominal_gap_is_left_as_tuned():
    # The defaults are tuned at alpha ~ 1 mrad: there the gap scaling must change nothing,
    # tick for tick, against a law whose crossing speed never binds.
    rng = np.random.default_rng(3)
    law = _law()
    unbound = _law(crossing_speed=1e9)
    assert law.gap_factor == 1.0
    for k in range(4000):
        z = rng.uniform(-2 * ALPHA, 2 * ALPHA, 4)
        demand = 1.5 * math.sin(0.004 * k) + rng.uniform(-0.2, 0.2)
        w = law.update(k * T, z, demand)
        np.testing.assert_array_equal(w, unbound.update(k * T, z, demand))
        assert law.beta == unbound.beta


def test_wide_gap_ramp_crosses_the_free_play_at_the_crossing_speed():
    p = AdaptiveBiasParams()
    z = np.zeros(4)
    ticks = {}
    for alpha in (ALPHA, 4 * ALPHA):
        law = AdaptiveBiasTorque(p, backlash_half_width=alpha, mesh_stiffness=1e6, period=T)
        _, beta = _switches_and_beta(law, np.zeros(200), z)
        ticks[alpha] = int(np.argmax(beta >= 1.0)) + 1  # ticks from switch-on to beta = 1
    assert ticks[ALPHA] * T == pytest.approx(p.ramp_time, abs=T)
    crossing_speed = 2 * 4 * ALPHA / (ticks[4 * ALPHA] * T)  # released pair: 2*alpha per ramp
    assert crossing_speed == pytest.approx(p.crossing_speed, rel=0.05)


def test_wide_gap_holds_the_bias_longer_and_switches_off_later():
    p = AdaptiveBiasParams()
    z = np.zeros(4)
    nominal = _law()
    wide = AdaptiveBiasTorque(p, backlash_half_width=4 * ALPHA, mesh_stiffness=1e6, period=T)
    g = wide.gap_factor
    assert g > 2
    # on at t = 0, then a demand of 1.5 T_off: the nominal law lets go after its dwell, the
    # wide one stays on (its T_off is sqrt(g) ~ 1.9 times higher)
    demand = np.r_[np.zeros(1), np.full(500, 1.5 * p.torque_off)]
    act_nom, _ = _switches_and_beta(nominal, demand, z)
    act_wide, _ = _switches_and_beta(wide, demand, z)
    assert act_nom[0] and not act_nom[-1]
    assert np.argmin(act_nom) * T == pytest.approx(p.min_dwell, abs=T)
    assert act_wide.all()
    # a demand above sqrt(g) T_off does switch it off, but not within g times the dwell
    wide.reset()
    demand = np.r_[np.zeros(1), np.full(500, 2.5 * p.torque_off)]
    act_wide, _ = _switches_and_beta(wide, demand, z)
    assert not act_wide[-1]
    assert np.argmin(act_wide) * T == pytest.approx(g * p.min_dwell, abs=T)


def test_constant_bias_is_opposed_constant_and_always_on():
    law = ConstantBiasTorque(ConstantBiasParams(torque=0.4))
    w = law.update(0.0, np.zeros(4), 3.0)
    np.testing.assert_array_equal(w, [0.4, 0.4, -0.4, -0.4])
    assert law.beta == 1.0 and w.sum() == 0.0


def test_invalid_thresholds_are_rejected():
    import pytest

    with pytest.raises(ValueError) as err:
        AdaptiveBiasParams(torque_on=0.5, torque_off=0.5)
    assert str(err.value) == "bias.torque_off must be > bias.torque_on (0.5), got 0.5"
    with pytest.raises(ValueError) as err:
        AdaptiveBiasParams(crossing_speed=0.0)
    assert str(err.value) == "bias.crossing_speed must be > 0, got 0.0"
