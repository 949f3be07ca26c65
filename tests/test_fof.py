"""First-order filter (DSC baseline): exact response, same interface as the CHD."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from mms_twin.control.chd import CHDParams, ContinuousHybridDifferentiator
from mms_twin.control.fof import FirstOrderFilter, FOFParams

T = 1.0e-3


def test_ramp_lag_and_slope_match_the_first_order_solution():
    tau = 5e-3
    f = FirstOrderFilter(FOFParams(tau=tau), period=T)
    t = np.arange(0.0, 0.2, T)
    out = np.array([f.update_channel(0, 2.0 * x) for x in t])
    # steady state of τ·ẋ + x = 2t: x = 2(t − τ), ẋ = 2
    assert abs(out[-1, 1] - 2.0) < 1e-9
    assert abs(out[-1, 0] - 2.0 * (t[-1] - tau)) < 1e-9


def test_sine_derivative_has_first_order_gain_and_phase():
    tau, w = 0.02, 5.0
    f = FirstOrderFilter(FOFParams(tau=tau), period=T)
    t = np.arange(0.0, 4.0, T)
    rate = np.array([f.update_channel(0, math.sin(w * x))[1] for x in t])
    gain = 1.0 / math.hypot(1.0, w * tau)
    expected = w * gain * np.cos(w * t - math.atan(w * tau))
    late = t > 1.0
    assert np.max(np.abs(rate[late] - expected[late])) < 2e-3 * w


def test_interface_matches_the_chd():
    for method in ("reset", "update", "update_channel"):
        a = inspect.signature(getattr(FirstOrderFilter, method))
        b = inspect.signature(getattr(ContinuousHybridDifferentiator, method))
        assert list(a.parameters) == list(b.parameters)
    chd = ContinuousHybridDifferentiator(CHDParams(), period=T, n_channels=2)
    fof = FirstOrderFilter(FOFParams(), period=T, n_channels=2)
    for block in (chd, fof):
        x, dx = block.update([1.0, 2.0])
        assert x.shape == dx.shape == (2,)
        np.testing.assert_array_equal(x, [1.0, 2.0])  # starts on its input
        np.testing.assert_array_equal(block.value, x)


def test_reset_restarts_on_the_input():
    f = FirstOrderFilter(FOFParams(), period=T)
    f.update_channel(0, 0.0)
    f.update_channel(0, 1.0)
    f.reset()
    assert f.update_channel(0, 3.0) == (3.0, 0.0)


def test_invalid_tau_is_rejected():
    with pytest.raises(ValueError) as err:
        FOFParams(tau=0.0)
    assert str(err.value) == "fof.tau must be > 0, got 0.0"
