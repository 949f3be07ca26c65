"""WESN (docs/method.md §3): echo-state reservoir, wavelets, σ-modified online law and its sign."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mms_twin.control.wesn import WaveletEchoStateNetwork, WESNParams, mexican_hat, morlet

T = 1.0e-3


def _stribeck(v):
    return (0.3 + 0.2 * np.exp(-((v / 0.1) ** 2))) * np.tanh(v / 0.01) + 0.1 * v


def _net(seed=1, **kw):
    return WaveletEchoStateNetwork(
        WESNParams(**kw), n_inputs=2, period=T, rng=np.random.default_rng(seed)
    )


def test_wavelets():
    assert mexican_hat(0.0) == 1.0 and morlet(0.0) == 1.0
    np.testing.assert_allclose(mexican_hat([-1.0, 1.0]), 0.0, atol=1e-15)
    np.testing.assert_allclose(morlet(1.0, 2.0), math.cos(2.0) * math.exp(-0.5))


@pytest.mark.parametrize("radius", [0.3, 0.5, 0.9])
def test_spectral_radius_is_below_one_for_every_seed(radius):
    for seed in range(40):
        net = _net(seed, spectral_radius=radius)
        measured = np.max(np.abs(np.linalg.eigvals(net.reservoir_weights)))
        assert measured < 1.0
        assert measured == pytest.approx(radius)


def test_spectral_radius_of_one_is_rejected():
    with pytest.raises(ValueError) as err:
        WESNParams(spectral_radius=1.0)
    assert str(err.value) == (
        "wesn.spectral_radius must be in (0, 1) (echo-state property), got 1.0"
    )


def test_same_seed_same_reservoir_other_seed_other():
    a, b, c = _net(7), _net(7), _net(8)
    np.testing.assert_array_equal(a.reservoir_weights, b.reservoir_weights)
    np.testing.assert_array_equal(a.input_weights, b.input_weights)
    assert not np.array_equal(a.reservoir_weights, c.reservoir_weights)


@pytest.mark.parametrize("activation", ["mexican_hat", "morlet"])
def test_reservoir_states_started_apart_converge(activation):
    a, b = _net(3, activation=activation), _net(3, activation=activation)
    b._state[:] = np.random.default_rng(0).uniform(-1, 1, b._state.shape)
    z = np.zeros(2)
    gap0 = np.linalg.norm(a.state - b.state)
    for k in range(200):
        z[0] = math.sin(0.01 * k)
        z[1] = math.cos(0.013 * k)
        a.features(z)
        b.features(z)
    assert np.linalg.norm(a.state - b.state) < 1e-6 * gap0


def _regression(net, cycles, sign=1.0):
    """Online fit of a Stribeck curve along a sine velocity: e = F̂ − F (law's error)."""
    t = np.arange(0.0, 4.0, T)
    v = 0.8 * np.cos(2 * np.pi * t / 4.0)  # starts fast: large friction before any learning
    target = _stribeck(v)
    z = np.zeros(2)
    errors = np.zeros((cycles, t.size))
    norms = np.zeros(cycles)
    e = 0.0
    for c in range(cycles):
        for k in range(t.size):
            z[0] = v[k] / 0.3
            z[1] = math.sin(2 * np.pi * t[k] / 4.0)
            f = net.step(np.clip(z, -1, 1), sign * e)
            e = f - target[k]
            errors[c, k] = e
        norms[c] = net.weight_norm
        if not np.isfinite(norms[c]) or norms[c] > 1e6:
            break
    return errors, norms


@pytest.mark.parametrize("activation", ["mexican_hat", "morlet"])
def test_stribeck_approximation_error_falls_and_weights_stay_bounded(activation):
    net = _net(1, activation=activation, learning_rate=20.0, sigma=0.1)
    errors, norms = _regression(net, cycles=8)
    # The same stretch of trajectory, before any learning and eight cycles later.
    first = np.sqrt(np.mean(errors[0, :50] ** 2))
    later = np.sqrt(np.mean(errors[-1, :50] ** 2))
    assert later < 0.2 * first
    last = np.sqrt(np.mean(errors[-1] ** 2))
    assert last < 0.15 * np.sqrt(np.mean(_stribeck(0.8 * np.cos(np.linspace(0, 2 * np.pi, 999))) ** 2))
    assert np.all(np.isfinite(norms))
    assert norms[-1] <= 1.05 * np.max(norms[: len(norms) // 2])  # not growing


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_wrong_sign_of_the_law_diverges():
    # The sign convention of docs/method.md §3: with −e instead of e the weights run away.
    net = _net(1, learning_rate=20.0, sigma=0.1)
    errors, norms = _regression(net, cycles=2, sign=-1.0)
    assert not np.isfinite(norms[-1]) or norms.max() > 1e3 or np.abs(errors).max() > 10.0


def _velocity_servo(net):
    """J·v̇ = u − F(v), u = J·(v̇_d − k·e) + F̂: the WESN serves the loop with e = v − v_d."""
    j, k, dt = 1.0, 20.0, T
    t = np.arange(0.0, 16.0, dt)
    vd = 0.8 * np.sin(np.pi / 2 * t)
    ad = 0.8 * np.pi / 2 * np.cos(np.pi / 2 * t)
    v, z, errs = 0.0, np.zeros(2), np.zeros(t.size)
    for i in range(t.size):
        e = v - vd[i]
        z[0] = min(max(v / 0.3, -1.0), 1.0)
        z[1] = min(max(vd[i] / 0.3, -1.0), 1.0)
        f = net.step(z, e)
        u = j * (ad[i] - k * e) + f
        for _ in range(10):
            v += dt / 10 * (u - _stribeck(v)) / j
        errs[i] = e
    return np.sqrt(np.mean(errs[t > 12.0] ** 2))


def test_in_a_velocity_loop_the_wesn_cancels_most_of_the_friction():
    with_net = _velocity_servo(_net(1))
    without = _velocity_servo(_net(1, enabled=False))
    assert with_net < 0.3 * without


def test_reset_keeps_reservoir_and_restarts_identically():
    net = _net(2)
    w = net.reservoir_weights.copy()
    z = np.array([0.2, -0.1])
    first = [net.step(z, 0.01 * k) for k in range(50)]
    net.reset()
    second = [net.step(z, 0.01 * k) for k in range(50)]
    assert first == second
    np.testing.assert_array_equal(w, net.reservoir_weights)


def test_disabled_network_outputs_zero():
    net = _net(enabled=False)
    assert net.step(np.array([0.5, 0.5]), 1.0) == 0.0 and net.weight_norm == 0.0


def _reference_step(net, x, w_hat, z, error):
    """The module's equations in plain Python, each neuron's sum taken on its own, j ascending."""
    p = net.params
    w_in, w_res, c = net.input_weights, net.reservoir_weights, net.centers
    x_new = []
    for i in range(p.n_reservoir):
        s = -c[i]
        for j in range(len(z)):
            s += w_in[i, j] * z[j]
        for j in range(p.n_reservoir):
            s += w_res[i, j] * x[j]
        g = math.exp(-0.5 * s * s)
        x_new.append((1.0 - s * s) * g if p.activation == "mexican_hat" else math.cos(p.morlet_frequency * s) * g)
    gain_dt, leak = p.learning_rate * net.period, math.exp(-p.learning_rate * p.sigma * net.period)
    out = 0.0
    for i in range(p.n_reservoir):
        w_hat[i] = w_hat[i] * leak - gain_dt * x_new[i] * error
        out += w_hat[i] * x_new[i]
    return out, x_new


@pytest.mark.parametrize("activation, n", [("mexican_hat", 20), ("morlet", 7), ("mexican_hat", 1)])
def test_step_rounds_as_the_neuron_sums_taken_one_by_one(activation, n):
    # The kernel advances all N sums side by side over transposed weights (for speed); that is
    # only allowed because each neuron's sum is still added up in the documented order, so
    # the result is the same to the bit as the plain per-neuron loop.
    net = _net(5, activation=activation, n_reservoir=n)
    x, w_hat = [0.0] * n, [0.0] * n
    rng = np.random.default_rng(3)
    for _ in range(200):
        z = rng.uniform(-1.0, 1.0, 2)
        error = float(rng.normal(scale=0.05))
        expected, x = _reference_step(net, x, w_hat, z, error)
        assert net.step(z, error) == expected
        assert net.state.tolist() == x
        assert net.weights.tolist() == w_hat


def test_weights_are_read_only_views_of_what_the_kernel_reads():
    net = _net(2)
    with pytest.raises(ValueError, match="read-only"):
        net.reservoir_weights[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        net.input_weights[0, 0] = 1.0
    assert net.reservoir_weights.shape == (20, 20) and net.input_weights.shape == (20, 2)
