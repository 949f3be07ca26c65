"""Metrics of docs/method.md §7 on synthetic traces with known answers."""

import numpy as np
import pytest

from mms_twin.io.metrics import compute_metrics, reversal_indices
from mms_twin.io.trace import motor_columns, standard_columns

T = 1e-3
ALPHA = 1e-3


def make_trace(n, **overrides):
    """A zero trace with the standard columns, time = k*T, then ``overrides`` on top."""
    trace = {name: np.zeros(n) for name in standard_columns([])}
    trace["time"] = np.arange(n) * T
    trace["envelope"] = np.full(n, 1.0)
    # motors outside the band unless a test puts them in
    for name in motor_columns("z{i}"):
        trace[name] = np.full(n, 2 * ALPHA)
    trace.update(overrides)
    return trace


def metrics(trace, steady_start=0.0):
    return compute_metrics(trace, backlash_half_width=ALPHA, steady_start=steady_start, control_period=T)


def test_sine_error_matches_analytic_rms_iae_and_max():
    amplitude, freq, duration = 2e-3, 2.0, 2.0  # whole periods
    n = int(round(duration / T))
    t = np.arange(n) * T
    m = metrics(make_trace(n, error=amplitude * np.sin(2 * np.pi * freq * t)))
    assert m["rms_error"] == pytest.approx(amplitude / np.sqrt(2), rel=1e-6)
    assert m["iae"] == pytest.approx(2 * amplitude / np.pi * duration, rel=1e-4)
    assert m["max_abs_error"] == pytest.approx(amplitude, rel=1e-4)
    assert np.isnan(m.pop("reversal_peak_error")), "no reversal in this trace: no data"
    assert all(isinstance(v, float) and np.isfinite(v) for k, v in m.items() if not k.startswith("step_"))
    assert all(m[k] is None for k in m if k.startswith("step_")), "a sine has no step: step metrics are null"


def test_steady_window_excludes_the_transient():
    n = 2000
    t = np.arange(n) * T
    error = np.where(t < 0.5, 1.0, 1e-3)
    m = metrics(make_trace(n, error=error), steady_start=0.5)
    assert m["max_abs_error"] == 1.0
    assert m["steady_max_abs_error"] == pytest.approx(1e-3)
    assert m["steady_rms_error"] == pytest.approx(1e-3)


def test_violation_fraction_counts_exactly_the_designed_samples():
    n = 1000
    rng = np.random.default_rng(0)
    envelope = np.full(n, 1e-2)
    error = rng.uniform(-0.9e-2, 0.9e-2, n)
    bad = rng.choice(n, size=37, replace=False)
    error[bad] = np.where(rng.random(37) < 0.5, -1, 1) * rng.uniform(1.0e-2, 3e-2, 37)
    error[bad[0]] = 1e-2  # |e| == rho counts as a violation
    m = metrics(make_trace(n, error=error, envelope=envelope))
    assert m["envelope_violation_fraction"] == 37 / n


def test_reversal_peak_finds_the_injected_peak_and_ignores_others():
    n = 4000
    t = np.arange(n) * T
    velocity = np.cos(np.pi * t)  # reverses at t = 0.5, 1.5, 2.5, 3.5
    error = np.full(n, 1e-4)
    error[int(1.6 / T)] = -7e-3  # 0.1 s after the reversal at 1.5 s: counts
    error[int(1.0 / T)] = 9e-3  # far from any reversal: must not count
    m = metrics(make_trace(n, error=error, reference_velocity=velocity))
    assert m["reversal_count"] == 4.0
    assert m["reversal_peak_error"] == pytest.approx(7e-3)
    assert m["max_abs_error"] == pytest.approx(9e-3)


def test_no_reversal_gives_no_data_not_zero():
    n = 100
    m = metrics(make_trace(n, error=np.ones(n), reference_velocity=np.ones(n)))
    assert np.isnan(m["reversal_peak_error"]) and m["reversal_count"] == 0.0


def test_reversal_indices_skip_holds_and_start_from_rest():
    v = np.array([0, 0, 1, 1, 0, 0, -1, -1, 0, 1])
    np.testing.assert_array_equal(reversal_indices(v), [6, 9])


def test_energies_from_known_torques():
    n = 500
    bias = {name: np.full(n, s * 0.5) for name, s in zip(motor_columns("motor{i}_bias"), (1, 1, -1, -1))}
    torque = {name: np.full(n, 2.0) for name in motor_columns("motor{i}_torque")}
    m = metrics(make_trace(n, **bias, **torque))
    duration = n * T
    assert m["bias_impulse"] == pytest.approx(4 * 0.5 * duration)
    assert m["bias_copper_integral"] == pytest.approx(4 * 0.25 * duration)
    assert m["control_energy"] == pytest.approx(4 * 4.0 * duration)


def test_band_time_fraction_counts_ticks_with_any_motor_in_band():
    n = 1000
    z3 = np.full(n, 5 * ALPHA)
    z3[100:350] = 0.5 * ALPHA
    z1 = np.full(n, -5 * ALPHA)
    z1[300:400] = -0.2 * ALPHA  # overlaps motor3 on 300..349
    m = metrics(make_trace(n, z1=z1, z3=z3))
    assert m["band_time_fraction"] == pytest.approx(300 / n)


def test_nonfinite_tail_is_ignored_not_propagated():
    n = 100
    error = np.full(n, 1e-3)
    error[-1] = np.nan
    m = metrics(make_trace(n, error=error))
    assert m["rms_error"] == pytest.approx(1e-3) and m["nonfinite_ticks"] == 1.0
    assert np.isnan(m.pop("reversal_peak_error")), "no reversal in this trace: no data"
    assert all(np.isfinite(v) for k, v in m.items() if not k.startswith("step_"))


COUNTS = {"reversal_count", "nonfinite_ticks", "duration"}


def test_empty_trace_gives_no_data_never_a_perfect_zero():
    m = metrics(make_trace(0))
    assert all(m[k] == 0.0 for k in COUNTS)
    assert all(np.isnan(v) for k, v in m.items() if k not in COUNTS and not k.startswith("step_")), m
    assert all(m[k] is None for k in m if k.startswith("step_"))


def test_an_empty_steady_window_is_no_data():
    n = 100  # 0.1 s of data, steady window from 1 s: nothing in it
    m = compute_metrics(make_trace(n, error=np.full(n, 1e-3)), backlash_half_width=ALPHA,
                        steady_start=1.0, control_period=T)
    assert m["rms_error"] == pytest.approx(1e-3)
    for key in ("steady_rms_error", "steady_max_abs_error", "steady_iae"):
        assert np.isnan(m[key]), key


def test_bad_control_period_rejected():
    with pytest.raises(ValueError, match="metrics.control_period must be > 0, got 0"):
        compute_metrics(make_trace(3), backlash_half_width=ALPHA, steady_start=0.0, control_period=0)


def test_mesh_open_fraction_and_flank_changes_follow_the_mesh_torque():
    n = 1000
    t = np.arange(n) * 1e-3
    base = {"time": t, "error": np.zeros(n), "envelope": np.ones(n), "reference_velocity": np.ones(n)}
    for i in range(1, 5):
        base[f"motor{i}_torque"] = np.zeros(n)
        base[f"motor{i}_bias"] = np.zeros(n)
        base[f"z{i}"] = np.full(n, 0.01)
        base[f"mesh{i}_torque"] = np.ones(n)
    # motor 2: crosses the gap three times (+ → open → − → open → + → − directly)
    mesh2 = np.ones(n)
    mesh2[100:150] = 0.0
    mesh2[150:400] = -2.0
    mesh2[400:420] = 0.0
    mesh2[700:] = -1.0
    base["mesh2_torque"] = mesh2
    m = compute_metrics(base, backlash_half_width=1e-3, steady_start=0.0, control_period=1e-3)
    assert m["mesh_open_fraction"] == pytest.approx(70 / n)
    assert m["flank_changes"] == pytest.approx(3 / 4)
