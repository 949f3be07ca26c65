"""A Gymnasium environment on the twin: ``gymnasium.make("mms_twin/MMSTwin-v0", scenario=...)``.

Needs the optional extra ``gym`` (``pip install -e ".[gym]"``); ``import mms_twin`` registers the
id with Gymnasium as soon as Gymnasium is imported (either order), without importing it itself.

One step is one control tick of the loop of :mod:`mms_twin.run.loop`, in the same order: the
agent reads what the rig's controller reads at t_k, its torques are held on [t_k, t_k+1), faults
act on what is sensed and actuated, and the plant advances one control period.

Observation (``Box``, float64, shape (14,), names in :data:`OBSERVATION_NAMES`)
    Exactly the controller's inputs: the :class:`~mms_twin.interface.Measurement` (time s; motor
    encoder angles rad and velocities rad/s, motor side, ``motor1..motor4``; load encoder angle
    rad and velocity rad/s) and the :class:`~mms_twin.interface.Reference` (y_d rad, ẏ_d rad/s,
    ÿ_d rad/s²). Bounds: time in [0, duration + T]; the reference terms in [min, max] of the
    scenario's reference over the run (exact, it is sampled in advance); angles and velocities
    unbounded (±inf: the shafts turn freely; the episode ends when the load error leaves the
    envelope, which bounds the load angle to the reference ± ρ0).
Action (``Box``, float64, shape (4,), in [−τ_max, τ_max] N·m, ``plant.torque_limit``)
    The four motor torques, motor side. With ``residual=True`` the action is added to the
    torques ``proposed`` (with the scenario's ``[controllers.proposed]`` table) computes from the
    same observation, and the plant limits the sum to ±τ_max. An action outside the box (or not
    finite, or of another shape) is a ``ValueError``: nothing is clipped silently.
Reward
    r_k = 1 − (e_{k+1}/ρ_env(t_{k+1}))² − w_u · mean_i (τ_i/τ_max)², with e the true load error
    θ_m − y_d after the step (rad), ρ_env the scenario's envelope (docs/method.md §7), τ the
    torques the plant applied during the step and w_u = ``effort_weight`` (default 0.1). Inside
    the envelope the first two terms lie in (0, 1], so ending early never pays; a diverged step
    gets 0.
Termination and truncation
    ``terminated`` when the plant diverges or |e| ≥ ρ_env (``terminate_outside_envelope``);
    ``truncated`` after the scenario's ``duration`` (``n_ticks`` steps).
Info
    ``time``, the true ``load_angle`` and ``error`` (rad), ``envelope`` (rad), ``z`` (the four
    backlash positions z_i, rad load side) and ``mesh_torque`` (N·m load side) — what a real rig
    cannot see, for privileged training — ``motor_torque`` (applied, N·m motor side),
    ``base_torque`` (``proposed``'s part, residual mode only) and ``termination``
    (``"completed"``, ``"diverged"``, ``"envelope"``) at the end.
Seeding
    ``reset(seed=s)`` draws sensor noise, disturbance phases and (residual) the reservoirs from
    s exactly as a run with ``seed = s`` does, so ``residual=True`` with zero actions repeats
    ``mms_twin.simulate(scenario, "proposed")`` tick for tick. The first ``reset()`` without a
    seed uses the scenario's seed; later ones draw a new seed from the env's generator.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from mms_twin.control.base import Controller
from mms_twin.control.registry import make_controller
from mms_twin.interface import MOTOR_NAMES, N_MOTORS, Measurement, Reference
from mms_twin.plant.base import PlantDivergedError
from mms_twin.run.build import design_model, make_plant
from mms_twin.run.faults import FaultSchedule
from mms_twin.run.runner import sample_signals
from mms_twin.run.scenario import Scenario

ENV_ID = "mms_twin/MMSTwin-v0"
"""The Gymnasium id (registered by ``import mms_twin`` once Gymnasium is imported)."""

OBSERVATION_NAMES: tuple[str, ...] = (
    "time",
    *(f"{m}_angle" for m in MOTOR_NAMES),
    *(f"{m}_velocity" for m in MOTOR_NAMES),
    "load_angle",
    "load_velocity",
    "reference_angle",
    "reference_velocity",
    "reference_acceleration",
)
"""Observation vector entries, in order (units in the module notes)."""


FloatArray = npt.NDArray[np.float64]


def _scenario(value: Scenario | str | os.PathLike[str] | Mapping[str, Any] | None) -> Scenario:
    from mms_twin.run.api import load_scenario

    if value is None:
        from importlib import resources

        from mms_twin.data import DEFAULT_SCENARIO

        with resources.as_file(DEFAULT_SCENARIO) as path:  # package data: works from a wheel too
            return load_scenario(path)
    return value if isinstance(value, Scenario) else load_scenario(value)


def observation(measurement: Measurement, reference: Reference) -> FloatArray:
    """The observation vector of :data:`OBSERVATION_NAMES` from what the controller sees.

    Parameters
    ----------
    measurement : Measurement
        The encoders at t_k (after sensor faults).
    reference : Reference
        y_d, ẏ_d, ÿ_d at t_k.
    """
    out = np.empty(len(OBSERVATION_NAMES))
    out[0] = measurement.time
    out[1:1 + N_MOTORS] = measurement.motor_angles
    out[1 + N_MOTORS:1 + 2 * N_MOTORS] = measurement.motor_velocities
    out[1 + 2 * N_MOTORS:] = (measurement.load_angle, measurement.load_velocity,
                              reference.angle, reference.velocity, reference.acceleration)
    return out


class MMSTwinEnv(gymnasium.Env):
    """The twin (or the lumped plant, as the scenario says) as a Gymnasium environment.

    Parameters
    ----------
    scenario : Scenario, path or mapping, optional
        The run (``mms_twin.load_scenario`` input); default ``scenarios/paper_sine.toml``.
    residual : bool
        Add the action to ``proposed``'s torques (residual learning).
    effort_weight : float
        w_u of the reward, >= 0.
    terminate_outside_envelope : bool
        End the episode when |e| ≥ ρ_env (default True).
    render_mode : None
        No rendering (record a run with ``mms_twin.simulate`` to view it in Rerun).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: Scenario | str | os.PathLike[str] | Mapping[str, Any] | None = None,
        *,
        residual: bool = False,
        effort_weight: float = 0.1,
        terminate_outside_envelope: bool = True,
        render_mode: None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"MMSTwin-v0 renders nothing, got render_mode={render_mode!r}")
        if not effort_weight >= 0:
            raise ValueError(f"effort_weight must be >= 0, got {effort_weight}")
        self.scenario = _scenario(scenario)
        self.residual = bool(residual)
        self.effort_weight = float(effort_weight)
        self.terminate_outside_envelope = bool(terminate_outside_envelope)
        self.render_mode = render_mode
        sc = self.scenario
        self.plant = make_plant(sc)
        self.design = design_model(sc)
        self.signals = sample_signals(sc)
        self.n_ticks = sc.n_ticks
        period = sc.control_period
        self._envelope = sc.envelope.sample(np.arange(self.n_ticks + 1) * period)
        self.torque_limit = float(sc.plant.torque_limit)

        low = np.full(len(OBSERVATION_NAMES), -np.inf)
        high = np.full(len(OBSERVATION_NAMES), np.inf)
        low[0], high[0] = 0.0, sc.duration + period
        for i, column in enumerate(("reference_angle", "reference_velocity", "reference_acceleration")):
            values = getattr(self.signals, column)
            low[-3 + i], high[-3 + i] = float(values.min()), float(values.max())
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float64)
        self.action_space = spaces.Box(low=-self.torque_limit, high=self.torque_limit,
                                       shape=(N_MOTORS,), dtype=np.float64)
        self._first_reset = True
        self._k = 0
        self._done = True
        self._controller: Controller | None = None
        self._faults = FaultSchedule(sc.faults)
        self._sensed: Measurement | None = None

    # --- Gymnasium API ---------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode at t = 0 (see the module notes on seeding).

        Parameters
        ----------
        seed : int, optional
            Episode seed (as a scenario's ``seed``).
        options : dict, optional
            Unused.
        """
        super().reset(seed=seed)
        if seed is not None:
            episode_seed = int(seed)
        elif self._first_reset:
            episode_seed = self.scenario.seed
        else:
            episode_seed = int(self.np_random.integers(2**31))
        self._first_reset = False
        self.episode_seed = episode_seed
        plant_seq, ctrl_seq = np.random.SeedSequence(episode_seed).spawn(2)
        if self.residual:
            self._controller = make_controller(
                "proposed", self.scenario.controller_params("proposed"), design=self.design,
                control_period=self.scenario.control_period, rng=np.random.default_rng(ctrl_seq),
            )
            self._controller.reset()
        self._faults = FaultSchedule(self.scenario.faults)
        measurement = self.plant.reset(np.random.default_rng(plant_seq))
        self._k = 0
        self._done = False
        obs = self._observe(measurement)
        state = self.plant.state()
        info = self._info(state, np.zeros(N_MOTORS), None)
        return obs, info

    def step(self, action: npt.ArrayLike):
        """One control tick under ``action`` (module notes).

        Parameters
        ----------
        action : array_like, shape (4,)
            Motor torques, N·m motor side, within ``action_space``.

        Raises
        ------
        ValueError
            An action outside the box, not finite or of the wrong shape.
        RuntimeError
            ``step`` before ``reset`` or after the episode ended.
        """
        if self._done or self._sensed is None:
            raise RuntimeError("MMSTwin-v0: call reset() before step() (and after an episode ends)")
        torque = self._check_action(action)
        k = self._k
        t = float(self.signals.time[k])
        base = None
        if self.residual:
            assert self._controller is not None
            base = self._controller.step(self._sensed, self._reference(k)).motor_torque
            torque = base + torque
        faults = self._faults
        torque = faults.actuate(t, torque) if faults else torque
        extra = faults.load_torque(t) if faults else 0.0
        try:
            measurement = self.plant.step(torque, extra_load_torque=extra)
        except PlantDivergedError as err:
            self._done = True
            info = {"time": t, "termination": "diverged",
                    "message": f"simulation diverged at t = {err.time:.4f} s in {err.where}: {err}"}
            return self._last_obs, 0.0, True, False, info
        self._k = k + 1
        state = self.plant.state()
        applied = state.motor_torque
        rho = float(self._envelope[self._k])
        error = state.load_angle - self._reference_angle(self._k)
        effort = float(np.mean((applied / self.torque_limit) ** 2))
        reward = 1.0 - (error / rho) ** 2 - self.effort_weight * effort
        terminated = self.terminate_outside_envelope and abs(error) >= rho
        truncated = not terminated and self._k >= self.n_ticks
        obs = self._observe(measurement) if self._k < self.n_ticks else self._final_obs(measurement)
        info = self._info(state, applied, base, error=error, rho=rho)
        if terminated or truncated:
            self._done = True
            info["termination"] = "envelope" if terminated else "completed"
        return obs, float(reward), bool(terminated), bool(truncated), info

    # --- helpers ----------------------------------------------------------------------------

    def _check_action(self, action: npt.ArrayLike) -> FloatArray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (N_MOTORS,):
            raise ValueError(f"MMSTwin-v0 action must have shape ({N_MOTORS},), got {a.shape}")
        if not np.all(np.isfinite(a)) or np.any(np.abs(a) > self.torque_limit):
            raise ValueError(
                f"MMSTwin-v0 action {a.tolist()} is outside the action space: each motor torque "
                f"must be finite and within ±{self.torque_limit:g} N·m (plant.torque_limit)"
            )
        return a.copy()

    def _reference(self, k: int) -> Reference:
        s = self.signals
        return Reference(float(s.reference_angle[k]), float(s.reference_velocity[k]),
                         float(s.reference_acceleration[k]))

    def _reference_angle(self, k: int) -> float:
        if k < self.n_ticks:
            return float(self.signals.reference_angle[k])
        t = np.array([k * self.scenario.control_period])
        return float(self.scenario.reference.sample(t)[0][0])

    def _observe(self, measurement: Measurement) -> FloatArray:
        faults = self._faults
        self._sensed = faults.sense(measurement) if faults else measurement
        self._last_obs = observation(self._sensed, self._reference(self._k))
        return self._last_obs

    def _final_obs(self, measurement: Measurement) -> FloatArray:
        # after the last tick the reference grid has ended: hold its last sample (within bounds)
        self._sensed = measurement
        self._last_obs = observation(measurement, self._reference(self.n_ticks - 1))
        return self._last_obs

    def _info(self, state, applied: FloatArray, base: FloatArray | None, *,
              error: float | None = None, rho: float | None = None) -> dict[str, Any]:
        k = self._k
        info: dict[str, Any] = {
            "time": state.time,
            "load_angle": state.load_angle,
            "error": state.load_angle - self._reference_angle(k) if error is None else error,
            "envelope": float(self._envelope[k]) if rho is None else rho,
            "z": np.array(state.backlash, dtype=np.float64),
            "mesh_torque": np.array(state.mesh_torque, dtype=np.float64),
            "motor_torque": np.array(applied, dtype=np.float64),
        }
        if base is not None:
            info["base_torque"] = np.array(base, dtype=np.float64)
        return info


def register() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent; ``import mms_twin`` does it lazily)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="mms_twin.run.gym_env:MMSTwinEnv")


register()

__all__ = ["ENV_ID", "OBSERVATION_NAMES", "MMSTwinEnv", "observation", "register"]
