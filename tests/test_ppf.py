"""PPF and the non-singular error transformation (docs/method.md §5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mms_twin.control.ppf import (
    PPFParams,
    inverse_transform,
    rho,
    rho_rate,
    rho_samples,
    transform,
    transform_derivative,
    transform_scalar,
    transform_slope_scalar,
)


def test_rho_decays_from_rho0_to_rho_inf_monotonically():
    t = np.linspace(0.0, 8.0, 801)
    r = np.array([rho(x, 0.05, 2e-3, 2.0) for x in t])
    assert r[0] == pytest.approx(0.05)
    assert r[-1] == pytest.approx(2e-3, rel=1e-3)
    assert np.all(np.diff(r) < 0)
    h = 1e-6
    for x in (0.0 + h, 0.3, 2.0):
        numeric = (rho(x + h, 0.05, 2e-3, 2.0) - rho(x - h, 0.05, 2e-3, 2.0)) / (2 * h)
        assert rho_rate(x, 0.05, 2e-3, 2.0) == pytest.approx(numeric, rel=1e-5)


def test_rho_over_an_array_is_the_scalar_rho_at_each_time():
    t = np.array([-1.0, 0.0, 1e-3, 0.37, 2.0, 8.0])
    samples = rho_samples(t, 0.05, 2e-3, 2.0)
    np.testing.assert_allclose(samples, [rho(x, 0.05, 2e-3, 2.0) for x in t], rtol=1e-15, atol=0.0)
    assert samples[0] == samples[1] == pytest.approx(0.05)  # before the start: rho0


@pytest.mark.parametrize(("lo", "hi"), [(1.0, 1.0), (0.5, 2.0)])
def test_transform_is_finite_increasing_inside_and_round_trips(lo, hi):
    eta = np.linspace(-lo, hi, 2001)[1:-1]
    xi = transform(eta, lo, hi)
    assert np.all(np.isfinite(xi))
    assert np.all(np.diff(xi) > 0)
    np.testing.assert_allclose(inverse_transform(xi, lo, hi), eta, atol=1e-12)
    # analytic derivative matches finite differences
    mid = eta[100:-100:50]
    h = 1e-7
    numeric = (transform(mid + h, lo, hi) - transform(mid - h, lo, hi)) / (2 * h)
    np.testing.assert_allclose(transform_derivative(mid, lo, hi), numeric, rtol=1e-5)
    assert transform(0.0, lo, hi) == pytest.approx(0.5 * math.log(lo / hi))


def test_transform_is_infinite_at_and_outside_the_funnel():
    xi = transform([-1.0, -3.0, 1.0, 3.0], 1.0, 1.0)
    np.testing.assert_array_equal(xi, [-np.inf, -np.inf, np.inf, np.inf])


def test_inverse_maps_every_real_into_the_funnel():
    xi = np.array([-1e3, -5.0, 0.0, 5.0, 1e3])
    eta = inverse_transform(xi, 0.5, 2.0)
    assert np.all(eta >= -0.5) and np.all(eta <= 2.0)
    assert np.all(np.diff(eta) >= 0)


def test_scalar_transform_and_slope_are_the_array_ones_and_unbounded_at_the_funnel():
    # The bias law uses the scalar forms: they must equal the vectorised definitions inside,
    # and give ∓inf (not a clipped value) at and beyond the bounds.
    lo, hi = 0.7, 1.3
    eta = np.linspace(-lo + 1e-6, hi - 1e-6, 101)
    xi = [transform_scalar(float(x), lo, hi) for x in eta]
    slope = [transform_slope_scalar(float(x), lo, hi) for x in eta]
    np.testing.assert_allclose(xi, transform(eta, lo, hi), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(slope, transform_derivative(eta, lo, hi), rtol=1e-14)
    assert transform_scalar(-lo, lo, hi) == -math.inf and transform_scalar(5.0, lo, hi) == math.inf
    assert transform_slope_scalar(hi, lo, hi) == math.inf


def test_invalid_funnel_is_rejected():
    with pytest.raises(ValueError) as err:
        PPFParams(rho0=1e-3, rho_inf=2e-3)
    assert str(err.value) == "ppf.rho0 must be >= ppf.rho_inf (0.002), got 0.001"
    with pytest.raises(ValueError) as err:
        PPFParams(delta_lower=0.0)
    assert str(err.value) == "ppf.delta_lower must be > 0, got 0.0"
