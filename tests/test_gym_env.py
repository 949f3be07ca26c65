"""The Gymnasium environment ``mms_twin/MMSTwin-v0`` (src/mms_twin/run/gym_env.py): registered by
``import mms_twin``, passes Gymnasium's own checker, observes exactly what the controller sees,
and with ``residual=True`` and zero actions repeats the ``proposed`` run tick for tick."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import gymnasium  # in the test extra: missing, it must fail, not skip

import mms_twin  # noqa: E402
from mms_twin.run.gym_env import OBSERVATION_NAMES, MMSTwinEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _scenario(**overrides):
    data = {
        "name": "gym", "duration": 0.2, "seed": 5, "controller": "proposed",
        "plant": {"kind": "lumped", "sensors": {"motor_noise_std": 2e-4, "load_noise_std": 5e-5}},
        "reference": {"kind": "sine", "amplitude": 0.2, "frequency": 1.0},
        "outputs": {"recording": False},
    }
    return mms_twin.load_scenario(data, **overrides)


@pytest.mark.parametrize("order", ["mms_twin first", "gymnasium first"])
def test_gymnasium_make_finds_the_env_after_import_mms_twin(order):
    imports = "import mms_twin, gymnasium" if order == "mms_twin first" else "import gymnasium, mms_twin"
    code = (f"{imports}\n"
            "env = gymnasium.make('mms_twin/MMSTwin-v0', scenario={'duration': 0.01, 'plant': {'kind': 'lumped'}})\n"
            "obs, info = env.reset(seed=1)\n"
            "print(type(env.unwrapped).__name__, obs.shape)\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "RERUN_ANALYTICS": "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["MMSTwinEnv", f"({len(OBSERVATION_NAMES)},)"]


def test_the_env_passes_gymnasiums_checker():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("mms_twin/MMSTwin-v0", scenario=_scenario(duration=0.05))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advice on unnormalised boxes, not failures
        check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space.high.tolist() == [5.0] * mms_twin.N_MOTORS
    assert env.observation_space.shape == (14,)


def test_residual_with_zero_action_repeats_the_proposed_run_tick_for_tick():
    scenario = _scenario()
    run = mms_twin.simulate(scenario, "proposed")
    trace = {name: run.trace.column(name).to_numpy() for name in run.trace.column_names}
    env = MMSTwinEnv(scenario, residual=True)
    obs, info = env.reset()  # the first reset without a seed uses the scenario's
    assert info["load_angle"] == trace["load_angle"][0]
    steps = 0
    truncated = terminated = False
    while not (terminated or truncated):
        k = steps
        assert obs[OBSERVATION_NAMES.index("reference_angle")] == trace["reference"][k]
        obs, reward, terminated, truncated, info = env.step(np.zeros(mms_twin.N_MOTORS))
        steps += 1
        for i in range(mms_twin.N_MOTORS):
            assert info["motor_torque"][i] == trace[f"motor{i + 1}_torque"][k]
            if k + 1 < len(trace["time"]):
                assert info["z"][i] == trace[f"z{i + 1}"][k + 1]
                assert info["mesh_torque"][i] == trace[f"mesh{i + 1}_torque"][k + 1]
        if k + 1 < len(trace["time"]):
            assert info["load_angle"] == trace["load_angle"][k + 1]
        np.testing.assert_array_equal(info["base_torque"], info["motor_torque"])
    assert truncated and not terminated and steps == scenario.n_ticks
    assert info["termination"] == "completed"
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(mms_twin.N_MOTORS))


def test_the_observation_is_the_controllers_measurement_and_reference():
    seen = []

    class Spy:
        name = "spy"
        signal_names = ()

        def reset(self):
            pass

        def step(self, measurement, reference):
            seen.append((measurement, reference))
            return mms_twin.ControlOutput(np.zeros(4), np.zeros(4), {})

    scenario = _scenario(duration=0.02)
    mms_twin.simulate(scenario, Spy())
    env = MMSTwinEnv(scenario)
    obs, _ = env.reset()
    for m, r in seen:
        expected = np.array([m.time, *m.motor_angles, *m.motor_velocities, m.load_angle,
                             m.load_velocity, r.angle, r.velocity, r.acceleration])
        np.testing.assert_array_equal(obs, expected)
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(np.zeros(4))


def test_reset_with_a_seed_is_deterministic_and_seeds_differ():
    env = MMSTwinEnv(_scenario(duration=0.05), terminate_outside_envelope=False)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(50, 4))

    def episode(seed):
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for a in actions:
            obs, *_ = env.step(a)
            out.append(obs)
        return np.array(out)

    a, b, c = episode(11), episode(11), episode(12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c), "the sensor noise follows the seed"


def test_reward_is_the_documented_function_of_error_and_effort():
    env = MMSTwinEnv(_scenario(duration=0.05), effort_weight=0.3)
    env.reset(seed=1)
    for a in ([0.5, -0.5, 1.0, 0.0], [2.0, 2.0, 2.0, 2.0]):
        _, reward, _, _, info = env.step(np.array(a))
        effort = np.mean((info["motor_torque"] / 5.0) ** 2)
        assert reward == pytest.approx(1 - (info["error"] / info["envelope"]) ** 2 - 0.3 * effort, rel=1e-12)
        assert effort > 0


@pytest.mark.parametrize("action", [[5.1, 0, 0, 0], [0, 0, 0, -6.0], [np.nan, 0, 0, 0], [0, 0, 0]])
def test_an_action_outside_the_box_is_refused(action):
    env = MMSTwinEnv(_scenario(duration=0.05))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="MMSTwin-v0 action"):
        env.step(np.array(action))
    obs, *_ = env.step(np.full(4, 5.0))  # the edge of the box is inside it
    assert np.all(np.isfinite(obs))


def test_leaving_the_envelope_terminates():
    env = MMSTwinEnv(_scenario(duration=0.2, envelope__rho0=1e-3, envelope__rho_inf=1e-3))
    env.reset(seed=0)
    steps, terminated = 0, False
    while not terminated:
        _, reward, terminated, truncated, info = env.step(np.full(4, 5.0))  # full torque one way
        steps += 1
        assert not truncated
    assert info["termination"] == "envelope" and abs(info["error"]) >= info["envelope"]
    assert steps < env.n_ticks
    assert reward <= 0.0, "at or past the envelope the tracking term is used up"


def test_divergence_terminates():
    # the tooth-penetration guard of test_cli: far below any real contact, so it trips at once
    scenario = _scenario(duration=0.3, plant__kind="twin", plant__penetration_limit=1e-9)
    env = MMSTwinEnv(scenario, terminate_outside_envelope=False)
    env.reset(seed=0)
    for _ in range(env.n_ticks):
        obs, reward, terminated, truncated, info = env.step(np.full(4, 2.0))
        if terminated:
            break
    assert terminated and info["termination"] == "diverged" and reward == 0.0
    assert "motor" in info["message"] or "mesh" in info["message"]
