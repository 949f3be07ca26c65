"""A soak: one long closed-loop run with the resident memory, the WESN weights and the samples watched.

``python -m mms_twin.run.soak --seconds 600`` runs ``scenarios/paper_sine.toml`` (or
``--scenario``) for 600 s of simulated time with ``proposed`` on the MuJoCo twin and prints what
it measured; exit 1 if a claim fails. The test suite runs a short form (tests/test_integrity.py).
``--recording`` also records to a temporary ``.rrd`` as a real run does: the SDK's file sink then
grows the RSS in proportion to the chunks written (``--seconds 180 --recording``, first quarter to
end: +1.18 MiB on rerun-sdk 0.46.1, +1.67 MiB on 0.47.0, i.e. 0.5–0.75 MiB per simulated minute;
none without the sink; the same growth with synthetic chunks and no simulation), so
the memory claim is about the twin, the controller and the trace, and ``--recording`` shows the
sink's share as a failed "flat".

Claims checked (issue 11):

* **memory stays flat**: the trace buffer is allocated whole at the start
  (:class:`~mms_twin.io.trace.TraceBuffer` fills it with NaN), so after the first chunk the
  resident set size (RSS, ``/proc/self/statm``) must not grow; the growth from the first quarter
  of the run to its end is reported and bounded by ``rss_growth_limit``;
* **the WESN weights stay within their bound**: with the σ-modification update
  Ŵ ← e^{−ΓσT}·Ŵ − ΓT·X·e and |X_i| ≤ 1 (both wavelets are bounded by 1), each weight obeys
  |Ŵ_i| ≤ ΓT·sup|e| / (1 − e^{−ΓσT}), so ‖Ŵ‖ ≤ √N times that, with e the surface error the
  network serves (e2 for the load network, e4 for the motor network, docs/method.md §3–4);
* **no samples are lost**: one trace row per control tick, on the exact grid t_k = k·T, every
  value finite, and the recording file written.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["SoakReport", "soak"]


def _rss_bytes() -> int:
    """Resident set size of this process, bytes (Linux ``/proc``; 0 where unavailable)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


@dataclasses.dataclass(frozen=True)
class SoakReport:
    """What :func:`soak` measured.

    Attributes
    ----------
    sim_seconds : float
        Simulated time run, s.
    ticks, expected_ticks : int
        Trace rows written, and control ticks the scenario asks for.
    grid_ok, finite_ok, recording_ok : bool
        Times on t_k = k·T exactly; every trace value finite; the ``.rrd`` written and non-empty
        (True when not recorded).
    rss_samples : tuple of (float, int)
        (simulated time s, RSS bytes) after each chunk.
    rss_growth : int
        RSS at the end minus RSS after the first quarter of the run, bytes.
    rss_growth_limit : int
        Bytes the growth may reach and still count as flat.
    wesn_norm_max, wesn_norm_bound : dict of str -> float
        Largest logged weight norm of each network and its σ-modification bound.
    recorded : bool
        Whether the run was recorded to an ``.rrd``.
    """

    sim_seconds: float
    ticks: int
    expected_ticks: int
    grid_ok: bool
    finite_ok: bool
    recording_ok: bool
    rss_samples: tuple[tuple[float, int], ...]
    rss_growth: int
    rss_growth_limit: int
    wesn_norm_max: dict[str, float]
    wesn_norm_bound: dict[str, float]
    recorded: bool = False

    @property
    def memory_flat(self) -> bool:
        return self.rss_growth <= self.rss_growth_limit

    @property
    def wesn_ok(self) -> bool:
        return all(self.wesn_norm_max[k] <= self.wesn_norm_bound[k] for k in self.wesn_norm_max)

    @property
    def samples_ok(self) -> bool:
        return self.ticks == self.expected_ticks and self.grid_ok and self.finite_ok and self.recording_ok

    @property
    def ok(self) -> bool:
        return self.memory_flat and self.wesn_ok and self.samples_ok

    def summary(self) -> str:
        mib = 1024.0 * 1024.0
        first = self.rss_samples[0][1] if self.rss_samples else 0
        lines = [
            f"soak: {self.sim_seconds:g} s simulated, {self.ticks} of {self.expected_ticks} ticks",
            f"  memory: RSS {first / mib:.1f} MiB after the first chunk, growth from the first "
            f"quarter to the end {self.rss_growth / mib:+.2f} MiB (limit {self.rss_growth_limit / mib:.0f} MiB): "
            f"{'flat' if self.memory_flat else 'GROWS'}",
        ]
        for key in self.wesn_norm_max:
            lines.append(f"  {key}: max {self.wesn_norm_max[key]:.4g} <= bound {self.wesn_norm_bound[key]:.4g}: "
                         f"{'ok' if self.wesn_norm_max[key] <= self.wesn_norm_bound[key] else 'EXCEEDED'}")
        lines.append(f"  samples: grid {'ok' if self.grid_ok else 'BROKEN'}, finite {'ok' if self.finite_ok else 'NO'}"
                     + (f", recording {'ok' if self.recording_ok else 'MISSING'}" if self.recorded else ""))
        lines.append(f"soak {'ok' if self.ok else 'FAILED'}")
        return "\n".join(lines)


def _wesn_bound(norm: np.ndarray, error: np.ndarray, *, n: int, gain: float, sigma: float,
                period: float) -> tuple[float, float]:
    """(max of the logged norm, its bound √N·ΓT·sup|e|/(1 − e^{−ΓσT}))."""
    finite = np.isfinite(error)
    sup_e = float(np.max(np.abs(error[finite]))) if finite.any() else math.inf
    leak = math.exp(-gain * sigma * period)
    bound = math.sqrt(n) * gain * period * sup_e / (1.0 - leak) if leak < 1.0 else math.inf
    return float(np.nanmax(norm)) if norm.size else 0.0, bound


def soak(*, seconds: float = 600.0, scenario_path: str | os.PathLike[str] | None = None,
         controller: str = "proposed", recording: bool = False,
         rss_growth_limit: int = 1024 * 1024) -> SoakReport:
    """Run the closed loop for ``seconds`` and check memory, WESN weights and samples.

    Parameters
    ----------
    seconds : float
        Simulated time, s (the scenario's duration is replaced).
    scenario_path : path-like, optional
        Scenario file (default ``scenarios/paper_sine.toml`` if present, else the defaults).
    controller : str
        Controller to run (default ``proposed``; the WESN check needs a DSC variant).
    recording : bool
        Also record to a temporary ``.rrd`` through :class:`~mms_twin.io.rerun_sink.RerunSink`
        (default off: see the module notes on the SDK's own growth).
    rss_growth_limit : int
        Bytes of RSS growth after the first quarter still counted as flat (allocator noise;
        default 1 MiB).
    """
    from mms_twin.run.build import build_controller, design_model, make_plant, seeds
    from mms_twin.run.faults import FaultSchedule
    from mms_twin.run.loop import run_loop
    from mms_twin.run.runner import _view_model, sample_signals
    from mms_twin.run.scenario import load_scenario, parse_scenario

    path = Path(scenario_path) if scenario_path is not None else Path("scenarios/paper_sine.toml")
    base = load_scenario(path).resolved() if path.is_file() else parse_scenario({"name": "soak"}).resolved()
    scenario = parse_scenario({**base, "duration": float(seconds), "controller": controller},
                              source=str(path))
    plant_rng, controller_rng = seeds(scenario)
    plant = make_plant(scenario)
    design = design_model(scenario)
    ctrl = build_controller(scenario, rng=controller_rng)
    signals = sample_signals(scenario)
    samples: list[tuple[float, int]] = []

    with tempfile.TemporaryDirectory(prefix="mms-twin-soak-") as tmp:
        sink = None
        rrd = Path(tmp) / "recording.rrd"
        if recording:
            from mms_twin.io.rerun_sink import RerunSink

            sink = RerunSink(recording_path=rrd, backlash_half_width=design.backlash_half_width,
                             model=_view_model(plant, scenario), display_rate=scenario.outputs.display_rate)

        def on_chunk(trace, start: int, stop: int) -> None:
            if sink is not None:
                sink.send_chunk(trace.as_dict(start, stop))
            samples.append((stop * scenario.control_period, _rss_bytes()))

        result = run_loop(plant, ctrl, signals, rng=plant_rng, faults=FaultSchedule(scenario.faults),
                          on_chunk=on_chunk, chunk_ticks=2000)
        recording_ok = True
        if sink is not None:
            sink.close()
            recording_ok = rrd.is_file() and rrd.stat().st_size > 0
    trace = result.trace.as_dict()
    expected = scenario.n_ticks
    time = trace["time"]
    grid_ok = time.size == expected and bool(np.all(time == np.arange(expected) * scenario.control_period))
    finite_ok = all(bool(np.all(np.isfinite(col))) for col in trace.values())

    quarter = next((rss for t, rss in samples if t >= 0.25 * seconds), samples[0][1] if samples else 0)
    growth = (samples[-1][1] - quarter) if samples else 0
    norm_max, norm_bound = {}, {}
    params = scenario.controller_params()
    for net, err in (("wesn_load", "e2"), ("wesn_motor", "e4")):
        column = f"ctrl.{net}_weight_norm"
        p = getattr(params, net, None)
        if column in trace and p is not None and p.enabled:
            norm_max[column], norm_bound[column] = _wesn_bound(
                trace[column], trace[f"ctrl.{err}"], n=p.n_reservoir, gain=p.learning_rate,
                sigma=p.sigma, period=scenario.control_period,
            )
    return SoakReport(
        sim_seconds=result.ticks * scenario.control_period, ticks=result.ticks, expected_ticks=expected,
        grid_ok=grid_ok, finite_ok=finite_ok, recording_ok=recording_ok, rss_samples=tuple(samples),
        rss_growth=int(growth), rss_growth_limit=int(rss_growth_limit),
        wesn_norm_max=norm_max, wesn_norm_bound=norm_bound, recorded=recording,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mms_twin.run.soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="simulated seconds (default 600)")
    parser.add_argument("--scenario", default=None, help="scenario file (default scenarios/paper_sine.toml)")
    parser.add_argument("--controller", default="proposed")
    parser.add_argument("--recording", action="store_true",
                        help="also record to a temporary .rrd (the Rerun SDK's file sink grows the RSS)")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error(f"--seconds must be > 0, got {args.seconds}")
    from mms_twin.run.scenario import ScenarioError

    try:
        report = soak(seconds=args.seconds, scenario_path=args.scenario, controller=args.controller,
                      recording=args.recording)
    except ScenarioError as err:
        print(f"soak: error: {err}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
