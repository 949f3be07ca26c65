"""Cost of one controller tick on synthetic measurements, for ``mms-twin bench``.

Not a test: wall-clock numbers depend on the machine; tests never assert them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from mms_twin._jit import njit
from mms_twin.control.base import N_MOTORS, DesignModel, Measurement, Reference
from mms_twin.control.dsc import DynamicSurfaceController, _dsc_tick
from mms_twin.control.registry import make_controller

def synthetic_inputs(
    n_ticks: int, *, design: DesignModel, control_period: float
) -> list[tuple[Measurement, Reference]]:
    """Measurements of a load tracking 0.5·sin(πt/2) with motors alternating flanks.

    Angles are quantised like 2^17 (motor) and 2^20 (load) count encoders so the filters see
    realistic steps; nothing is physically consistent beyond that.

    Parameters
    ----------
    n_ticks : int
        Number of ticks, >= 1.
    design : DesignModel
        Gear ratio and backlash used to place the motors.
    control_period : float
        s.
    """
    q_motor = 2 * math.pi / 2**17
    q_load = 2 * math.pi / 2**20
    n = design.gear_ratio
    alpha = design.backlash_half_width
    out = []
    w = math.pi / 2
    for k in range(n_ticks):
        t = k * control_period
        y = 0.5 * math.sin(w * t)
        dy = 0.5 * w * math.cos(w * t)
        load = round((y - 1e-4 * math.sin(3 * t)) / q_load) * q_load
        flank = alpha if math.cos(w * t) >= 0 else -alpha
        motors = np.round((load + flank + 1e-5 * np.arange(N_MOTORS)) * n / q_motor) * q_motor
        out.append(
            (
                Measurement(
                    time=t,
                    motor_angles=motors,
                    motor_velocities=np.full(N_MOTORS, dy * n),
                    load_angle=load,
                    load_velocity=dy,
                ),
                Reference(angle=y, velocity=dy, acceleration=-0.5 * w * w * math.sin(w * t)),
            )
        )
    return out


def tick_cost(
    name: str,
    n_ticks: int = 5000,
    *,
    params: object | Mapping[str, object] | None = None,
    design: DesignModel,
    control_period: float = 1.0e-3,
    seed: int = 0,
    repeats: int = 3,
) -> float:
    """Wall time of one ``step`` of controller ``name``, s per tick (best of ``repeats``).

    Builds the controller, runs one warm-up pass (numba compilation, caches), then ``repeats``
    times resets it and times ``n_ticks`` steps over pre-built synthetic inputs
    (:func:`synthetic_inputs`); returns the fastest mean (as ``timeit`` does: the other runs
    measure the machine's other load, not the controller).

    Parameters
    ----------
    name : str
        Controller name (registry).
    n_ticks : int
        Timed ticks, >= 1.
    params : dataclass, mapping or None
        Controller parameters (None: defaults).
    design : DesignModel
        Nominal plant (``mms-twin bench`` passes the scenario's, identified on the twin).
    control_period : float
        s.
    seed : int
        Seed of the controller's generator.
    repeats : int
        Timed passes, >= 1.
    """
    if not n_ticks >= 1:
        raise ValueError(f"n_ticks must be >= 1, got {n_ticks}")
    controller = make_controller(
        name, params, design=design, control_period=control_period, rng=np.random.default_rng(seed)
    )
    inputs = synthetic_inputs(n_ticks, design=design, control_period=control_period)
    for m, r in inputs[: min(200, n_ticks)]:
        controller.step(m, r)
    step = controller.step
    best = math.inf
    for _ in range(max(1, repeats)):
        controller.reset()
        start = time.perf_counter()
        for m, r in inputs:
            step(m, r)
        best = min(best, (time.perf_counter() - start) / n_ticks)
    return best


@njit(cache=True)
def _compiled_ticks(readings, references, out, *tick):  # type: ignore[no-untyped-def]
    """``_dsc_tick`` on every row of ``readings`` (time, 4 motor angles, 4 motor velocities,
    load angle, load velocity) and ``references`` (angle, velocity), as the compiled loop
    (run/fused.py) calls it; returns the sum of the commands so the work cannot be dropped."""
    total = 0.0
    for k in range(readings.shape[0]):
        m = readings[k]
        _dsc_tick(m[1:5], m[5:9], m[9], m[10], m[0], references[k, 0], references[k, 1], *tick, out)
        total += out[0]
    return total


def compiled_tick_cost(
    name: str,
    n_ticks: int = 5000,
    *,
    params: object | Mapping[str, object] | None = None,
    design: DesignModel,
    control_period: float = 1.0e-3,
    seed: int = 0,
    repeats: int = 3,
) -> float | None:
    """Wall time of one tick of controller ``name`` called from compiled code, s per tick, as
    the closed loop's compiled blocks call it (no Python, no output objects); None when the
    controller has no compiled tick (``pid``, ``dsc-fof``, your own).

    The same inputs, warm-up and best-of-``repeats`` as :func:`tick_cost`, whose figure adds
    the Python call and the :class:`~mms_twin.control.base.ControlOutput` it returns; this one
    is the controller's share of a tick of ``mms-twin run``. Every timed pass starts from a
    freshly built controller (the compiled tick's state lives in its arrays).

    Parameters
    ----------
    name : str
        Controller name (registry).
    n_ticks : int
        Timed ticks, >= 1.
    params : dataclass, mapping or None
        Controller parameters (None: defaults).
    design : DesignModel
        Nominal plant.
    control_period : float
        s.
    seed : int
        Seed of the controller's generator.
    repeats : int
        Timed passes, >= 1.
    """
    if not n_ticks >= 1:
        raise ValueError(f"n_ticks must be >= 1, got {n_ticks}")

    def fresh() -> DynamicSurfaceController | None:
        c = make_controller(name, params, design=design, control_period=control_period,
                            rng=np.random.default_rng(seed))  # fmt: skip
        return c if isinstance(c, DynamicSurfaceController) and c.compiled_tick is not None else None

    if fresh() is None:
        return None
    inputs = synthetic_inputs(n_ticks, design=design, control_period=control_period)
    readings: npt.NDArray[np.float64] = np.array(
        [[m.time, *m.motor_angles, *m.motor_velocities, m.load_angle, m.load_velocity] for m, _ in inputs])
    references = np.array([[r.angle, r.velocity] for _, r in inputs])
    out = np.empty(2 * N_MOTORS + len(fresh().signal_names))
    _compiled_ticks(readings[:10], references[:10], out, *fresh().compiled_tick)  # load the kernel
    best = math.inf
    for _ in range(max(1, repeats)):
        tick = fresh().compiled_tick  # every pass from the same start, as tick_cost resets
        start = time.perf_counter()
        _compiled_ticks(readings, references, out, *tick)
        best = min(best, (time.perf_counter() - start) / n_ticks)
    return best


__all__ = ["compiled_tick_cost", "synthetic_inputs", "tick_cost"]
