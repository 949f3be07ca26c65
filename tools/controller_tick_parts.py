"""What the ``proposed`` tick's compiled parts cost, called from compiled code.

    python tools/controller_tick_parts.py [--ticks 100000]

Prints, best of 5 passes each (docs/plant.md, "The closed loop against bare physics"):

* the whole tick (``control/bench.py`` ``compiled_tick_cost``, as ``mms-twin bench``);
* one CHD channel over one period (``chd_advance``, default gains; a tick runs three, one after
  the other), and the same with ``1/sqrt`` and ``1/cbrt`` in place of ``pow`` for the default
  p = 0.5 (other bits: what a cheaper power would give);
* one step of a 20-neuron WESN (``_wesn_tick``);
* how often the CHD's secant iteration reaches an exact fixed point before its last pass
  (which would let a pass be skipped with the same bits), over the three CHD inputs of the
  default 10 s ``proposed`` run.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from numba import njit

from mms_twin.control.bench import compiled_tick_cost
from mms_twin.control.chd import _GAIN_CAP, _SECANT_PASSES, CHDParams, chd_advance
from mms_twin.control.wesn import _wesn_tick
from mms_twin.run import bench
from mms_twin.run.build import design_model
from mms_twin.run.runner import execute


@njit
def _chd_pow_free(x1, x2, v_prev, v, period, n_sub, eps, a1, a2, b1, b2):  # type: ignore[no-untyped-def]
    """``chd_advance`` for p = 0.5, q = 2/3 with 1/sqrt and 1/cbrt for the powers."""
    h = period / n_sub
    inv_eps2 = 1.0 / (eps * eps)
    for j in range(n_sub):
        vj = v_prev + (v - v_prev) * (j + 1) / n_sub
        d = x1 - vj
        y = x2
        for _ in range(_SECANT_PASSES):
            ad = abs(d + h * y)
            aw = abs(eps * y)
            g1 = min(a2 / math.sqrt(ad), _GAIN_CAP) if ad > 0.0 else _GAIN_CAP
            g2 = min(b2 / np.cbrt(aw), _GAIN_CAP) if aw > 0.0 else _GAIN_CAP
            big_a = (a1 + g1) * inv_eps2
            big_b = (b1 + g2) / eps
            y = (x2 - h * big_a * d) / (1.0 + h * big_b + h * h * big_a)
        x2 = y
        x1 = x1 + h * x2
    return x1, x2


@njit
def _chd_loop(inputs, period, n_sub, eps, a1, a2, b1, b2, p, q, variant):  # type: ignore[no-untyped-def]
    x1, x2, total = inputs[0], 0.0, 0.0
    for k in range(1, inputs.shape[0]):
        if variant:
            x1, x2 = _chd_pow_free(x1, x2, inputs[k - 1], inputs[k], period, n_sub, eps, a1, a2, b1, b2)
        else:
            x1, x2 = chd_advance(x1, x2, inputs[k - 1], inputs[k], period, n_sub, eps, a1, a2, b1, b2, p, q)
        total += x1
    return total


@njit
def _wesn_loop(zs, x, x_new, w_in_t, w_res_t, centers, w_hat):  # type: ignore[no-untyped-def]
    total = 0.0
    for k in range(zs.shape[0]):
        out, _ = _wesn_tick(x, x_new, w_in_t, w_res_t, centers, zs[k], w_hat, 1e-4 * zs[k, 0], 0.5, 0.995, 0,
                            1.75, True)  # fmt: skip
        total += out
    return total


@njit
def _fixed_points(inputs, period, n_sub, eps, a1, a2, b1, b2, p, q, counts):  # type: ignore[no-untyped-def]
    """chd_advance's own arithmetic over ``inputs``, counting passes whose y came out unchanged
    (counts[0]) of all passes but the last of each substep (counts[1]); counts[2] is the number
    of periods whose end state differs from ``chd_advance``'s (0: the count is about the real
    iteration)."""
    h = period / n_sub
    inv_eps2 = 1.0 / (eps * eps)
    x1, x2 = inputs[0], 0.0
    for k in range(1, inputs.shape[0]):
        v_prev, v = inputs[k - 1], inputs[k]
        ref1, ref2 = chd_advance(x1, x2, v_prev, v, period, n_sub, eps, a1, a2, b1, b2, p, q)
        for j in range(n_sub):
            vj = v_prev + (v - v_prev) * (j + 1) / n_sub
            d = x1 - vj
            y = x2
            for i in range(_SECANT_PASSES):
                ad = abs(d + h * y)
                aw = abs(eps * y)
                g1 = min(a2 * ad ** (p - 1.0), _GAIN_CAP) if ad > 0.0 else _GAIN_CAP
                g2 = min(b2 * aw ** (q - 1.0), _GAIN_CAP) if aw > 0.0 else _GAIN_CAP
                big_a = (a1 + g1) * inv_eps2
                big_b = (b1 + g2) / eps
                new = (x2 - h * big_a * d) / (1.0 + h * big_b + h * h * big_a)
                if i < _SECANT_PASSES - 1:
                    counts[1] += 1
                    if new == y:
                        counts[0] += 1
                y = new
            x2 = y
            x1 = x1 + h * x2
        if x1 != ref1 or x2 != ref2:
            counts[2] += 1


def _best(fn, *args, passes: int = 5) -> float:
    fn(*args)  # compile, warm
    best = math.inf
    for _ in range(passes):
        start = time.perf_counter()
        fn(*args)
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=100_000)
    args = parser.parse_args()
    n = args.ticks
    scenario = bench._scenario(10.0, "proposed")
    design = design_model(scenario)
    tick = compiled_tick_cost("proposed", n_ticks=5000, repeats=5, design=design)
    print(f"proposed tick, from compiled code:      {tick * 1e9:6.0f} ns")
    c = CHDParams()
    gains = (1e-3, c.n_substeps, c.epsilon, c.a1, c.a2, c.b1, c.b2)
    inputs = 1e-3 * np.sin(np.arange(n) * 1e-3)
    for label, variant in (("one CHD channel, one period (pow)", False), ("  the same with 1/sqrt, 1/cbrt", True)):
        t = _best(_chd_loop, inputs, *gains, c.p, c.q, variant) / (n - 1)
        print(f"{label + ':':<40}{t * 1e9:6.0f} ns")
    rng = np.random.default_rng(0)
    size = 20
    w_in_t, w_res_t = rng.uniform(-1, 1, (2, size)), rng.uniform(-1, 1, (size, size)) * 0.1
    t = _best(_wesn_loop, rng.uniform(-1, 1, (n, 2)), np.zeros(size), np.zeros(size), w_in_t, w_res_t,
              rng.uniform(-1, 1, size), np.zeros(size)) / n  # fmt: skip
    print(f"{'one WESN step, N = 20:':<40}{t * 1e9:6.0f} ns")
    run = execute(scenario, recording=False, quiet=True)
    trace = run.trace
    counts = np.zeros(3, dtype=np.int64)
    for channel in (trace["ctrl.alpha1"], trace["ctrl.alpha2"] - trace["meas.load_angle"], trace["ctrl.alpha3"]):
        _fixed_points(np.ascontiguousarray(channel), 1e-3, c.n_substeps, c.epsilon, c.a1, c.a2, c.b1, c.b2, c.p,
                      c.q, counts)  # fmt: skip
    print(f"secant passes that left y unchanged before the last: {counts[0]} of {counts[1]}"
          f" (periods differing from chd_advance: {counts[2]})")


if __name__ == "__main__":
    main()
