"""The Python API: :func:`load_scenario`, :func:`simulate` and :class:`Result`.

Importable from ``mms_twin`` itself (docs/contracts.md, "Python"). :func:`simulate` is the
closed loop ``mms-twin run`` runs (:func:`mms_twin.run.runner.execute`, the same function), so a
built-in controller gives the same trace bit for bit through either, and a controller of one's
own gets the same metrics, summary, trace, recording and checks::

    import mms_twin
    scenario = mms_twin.load_scenario("scenarios/paper_sine.toml", duration=2.0)
    result = mms_twin.simulate(scenario, "pid")
    result.metrics["rms_error"], result.trace.column("error")
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from mms_twin.control import registry
from mms_twin.control.base import Controller, DesignModel
from mms_twin.io.results import trace_table
from mms_twin.run.overrides import OverrideError, apply_overrides
from mms_twin.run.runner import Execution, execute, run_scenario
from mms_twin.run.scenario import Scenario, ScenarioError, parse_scenario, scenario_data

__all__ = ["CheckFailed", "Result", "load_scenario", "simulate"]


def load_scenario(path_or_dict: str | os.PathLike[str] | Mapping[str, Any] | Scenario,
                  **overrides: Any) -> Scenario:
    """A validated :class:`~mms_twin.run.scenario.Scenario` from a file or a mapping, with
    overrides applied to the raw data *before* validation (so they are checked like the file).

    Parameters
    ----------
    path_or_dict : path, mapping or Scenario
        A scenario ``.toml``, a ``summary.json`` (its resolved scenario), a mapping shaped like
        the TOML (a summary dict with a ``scenario`` key also works; ``name`` defaults to
        ``"scenario"``), or a Scenario to derive from.
    **overrides
        Dotted keys replace one leaf each: ``duration=2.0``,
        ``plant__geometry__circular_backlash=1e-3`` (``__`` stands for ``.``), or
        ``**{"plant.geometry.circular_backlash": 1e-3}``. The mechanism of
        :mod:`mms_twin.run.overrides`.

    Raises
    ------
    ScenarioError
        One line naming the source, the field and what was expected.
    """
    if isinstance(path_or_dict, Scenario):
        data, source = path_or_dict.resolved(), f"<scenario {path_or_dict.name}>"
    elif isinstance(path_or_dict, Mapping):
        data = dict(path_or_dict)
        if isinstance(data.get("scenario"), Mapping) and "metrics" in data:  # a summary
            data = dict(data["scenario"])
        data.setdefault("name", "scenario")
        source = "<dict>"
    elif isinstance(path_or_dict, (str, os.PathLike)):
        data, source = scenario_data(path_or_dict), os.fspath(path_or_dict)
    else:
        raise TypeError(
            f"load_scenario takes a path, a mapping or a Scenario, got {type(path_or_dict).__name__}"
        )
    dotted = {key.replace("__", "."): value for key, value in overrides.items()}
    try:
        data = apply_overrides(data, dotted)
    except OverrideError as err:
        raise ScenarioError(source, err.key, err.expected) from None
    return parse_scenario(data, source=source)


@dataclasses.dataclass(frozen=True, repr=False, eq=False, kw_only=True)
class Result:
    """One run of :func:`simulate`.

    Attributes
    ----------
    summary : dict
        What ``summary.json`` holds (``files`` are None when nothing was written).
    trace : pyarrow.Table
        One row per control tick, the ``trace.parquet`` columns (docs/contracts.md).
    out_dir : Path or None
        Where the files were written, if anywhere.
    """

    summary: dict[str, Any]
    trace: pa.Table
    out_dir: Path | None = None

    @property
    def metrics(self) -> dict[str, Any]:
        """The ``summary.json`` metrics (SI units, torques motor side)."""
        return self.summary["metrics"]

    @property
    def envelope_ok(self) -> bool:
        """|e(t)| < ρ(t) at every tick of a completed run."""
        return bool(self.summary["envelope_ok"])

    @property
    def checks_ok(self) -> bool:
        """The envelope and every ``[check]`` bound held."""
        return bool(self.summary["checks_ok"])

    @property
    def termination(self) -> str:
        """``"completed"``, ``"diverged"`` or ``"interrupted"`` (the summary's value)."""
        return str(self.summary["termination"])

    def __repr__(self) -> str:
        m = self.metrics
        return (f"Result({self.summary['scenario_name']}:{self.summary['controller']}, "
                f"{self.termination}, rms_error={m.get('rms_error')!r}, "
                f"envelope_ok={self.envelope_ok}, rows={self.trace.num_rows})")


class CheckFailed(AssertionError):
    """``simulate(..., check=True)`` on a run that violated its envelope or a ``[check]`` bound
    (the Python form of ``mms-twin run --check`` exiting 1).

    Parameters
    ----------
    result : Result
        The run, kept as ``.result``.
    """

    def __init__(self, result: Result) -> None:
        self.result = result
        failed = [k for k, c in result.summary["bound_checks"].items() if not c["ok"]]
        what = ", ".join((["envelope"] if not result.envelope_ok else []) + failed) or "checks"
        super().__init__(
            f"{result.summary['scenario_name']}:{result.summary['controller']}: {what} violated "
            f"({result.termination}, {result.metrics['envelope_violation_fraction']:.2%} of "
            "samples outside the envelope)"
        )


def _importable_name(factory: Callable[..., Any]) -> str | None:
    """``module:qualname`` if importing it gives ``factory`` back (then it is a plugin name)."""
    module, qualname = getattr(factory, "__module__", None), getattr(factory, "__qualname__", None)
    if not module or module == "__main__" or not qualname or "<" in qualname:
        return None  # a script's or a notebook's own class: not a name another process can load
    try:
        obj: Any = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except Exception:
        return None
    return f"{module}:{qualname}" if obj is factory else None


def _controller_plan(
    scenario: Scenario, controller: object
) -> tuple[Scenario, Callable[[DesignModel, np.random.Generator], Controller] | None, str | None]:
    """(scenario to run, controller builder or None for the scenario's own, summary label)."""
    if controller is None:
        return scenario, None, None
    if isinstance(controller, str):
        try:
            return scenario.with_controller(controller), None, None
        except ValueError as err:
            raise registry.ControllerError(controller, str(err)) from None
    if not isinstance(controller, type) and hasattr(controller, "step"):
        instance = registry.check_controller(getattr(controller, "name", "controller"), controller)
        return scenario, (lambda design, rng: instance), str(instance.name)
    if callable(controller):
        name = _importable_name(controller)
        if name is not None:  # a plugin by name: params from [controllers."module:qualname"]
            return scenario.with_controller(name), None, None
        label = getattr(controller, "__qualname__", type(controller).__name__)
        entry = registry.factory_entry(label, controller)
        period = scenario.control_period

        def build(design: DesignModel, rng: np.random.Generator) -> Controller:
            return registry.build_entry(entry, None, design=design, control_period=period, rng=rng)

        return scenario, build, label
    raise registry.ControllerError(
        repr(controller), "simulate: controller must be a name, an object satisfying "
        f"mms_twin.Controller or a factory, got {type(controller).__name__}",
    )


def simulate(
    scenario: Scenario | str | os.PathLike[str] | Mapping[str, Any],
    controller: object = None,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    record: bool = False,
    check: bool = False,
) -> Result:
    """Run ``scenario`` on its plant in the closed loop of ``mms-twin run``.

    Parameters
    ----------
    scenario : Scenario, path or mapping
        The run (a path or mapping goes through :func:`load_scenario` first).
    controller : None, str, Controller or factory
        None: the scenario's ``controller``. A name: a built-in, an entry point or a plugin
        ``module:attr``, with its ``[controllers.<name>]`` table. An object satisfying
        :class:`mms_twin.Controller`: used as it is (the loop calls its ``reset()``). A factory
        (class or function) called as ``factory(design=..., control_period=..., rng=...,
        params=...)``: when importable by ``module:qualname`` it runs as that plugin name, so
        its ``Params`` come from ``[controllers."module:qualname"]`` and the summary re-runs
        from the CLI; a class of a script or a notebook (``__main__``) or a local one runs
        under its ``__qualname__`` with its ``Params`` defaults.
    out_dir : path, optional
        Write the files ``mms-twin run`` writes there (``summary.json``, ``trace.parquet`` and,
        as ``[outputs]`` says, ``recording.rrd``). None: write nothing.
    record : bool
        Write ``recording.rrd`` even when ``[outputs] recording = false``; needs ``out_dir``.
    check : bool
        Raise :class:`CheckFailed` (holding the result) if the envelope or a ``[check]`` bound
        was violated, as ``mms-twin run --check`` exits 1.

    Returns
    -------
    Result
        A diverged or interrupted run is returned, not raised: ``termination`` says which and
        the trace holds the rows until then.

    Raises
    ------
    ScenarioError, ControllerError
        Invalid scenario or controller (one line, the ``mms-twin`` exit-2 cases).
    ValueError
        ``record=True`` without ``out_dir``.
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    if record and out_dir is None:
        raise ValueError("simulate: record=True needs out_dir (where recording.rrd goes)")
    scenario, build, label = _controller_plan(scenario, controller)
    recording = True if record else None
    run: Execution
    if out_dir is not None:
        outcome = run_scenario(scenario, out_dir=out_dir, quiet=True, build=build,
                               controller_label=label, recording=recording)
        summary, trace, where = outcome.summary, outcome.trace, outcome.out_dir
    else:
        run = execute(scenario, build=build, controller_label=label, quiet=True)
        summary, trace, where = run.summary, run.trace, None
    result = Result(summary=summary, trace=trace_table(trace), out_dir=where)
    if check and not result.checks_ok:
        raise CheckFailed(result)
    return result
