"""Scenario files: TOML → one frozen, validated :class:`Scenario`, the whole truth of a run.

The schema composes the specs each room defines (gear geometry, friction, disturbances, sensors,
reference, faults, controller parameters), so every default and every validation rule lives next
to the code it configures. Unknown keys are errors everywhere. Errors come out as one
:class:`ScenarioError` line naming the file, the field and what was expected, e.g.::

    scenarios/x.toml: controllers.proposed.chd.epsilon: must be > 0, got 0.0

A ``summary.json`` written by ``mms-twin run`` holds the resolved scenario under ``"scenario"``;
:func:`load_scenario` accepts such a file too, so any result can be re-run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import numpy.typing as npt
import pydantic
from pydantic import BaseModel, ConfigDict, Field

from mms_twin.control.registry import CONTROLLER_NAMES, params_type
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.sensors import SensorSpec
from mms_twin.run.faults import FaultSpec
from mms_twin.run.reference import ReferenceSpec

_MODEL = ConfigDict(extra="forbid", frozen=True)


@functools.cache
def _params_adapter(name: str) -> pydantic.TypeAdapter[Any]:
    """The validator of controller ``name``'s parameter table, built once per process (building
    one costs ~10 ms, a noticeable share of a short run in a sweep)."""
    return pydantic.TypeAdapter(params_type(name))


class ScenarioError(ValueError):
    """Invalid scenario input; ``str(err)`` is the one line shown to the user."""

    def __init__(self, source: str, field: str, expected: str) -> None:
        self.source, self.field, self.expected = source, field, expected
        super().__init__(f"{source}: {field}: {expected}" if field else f"{source}: {expected}")


@dataclasses.dataclass(frozen=True)
class EnvelopeSpec:
    """Prescribed envelope of the load error, ρ_env(t) = (ρ0 − ρ∞)·e^{−l·t} + ρ∞ (rad, rad, 1/s).

    CI passes a run only if |e(t)| < ρ_env(t) at every sample (docs/method.md §7).

    Attributes
    ----------
    rho0 : float
        ρ0, envelope at t = 0, rad.
    rho_inf : float
        ρ∞, steady envelope, rad.
    decay : float
        l, decay rate, 1/s.
    """

    __pydantic_config__ = ConfigDict(extra="forbid")
    rho0: float = 0.05
    rho_inf: float = 2.0e-3
    decay: float = 2.0

    def __post_init__(self) -> None:
        if not self.rho0 >= self.rho_inf > 0:
            raise ValueError(
                f"envelope must have rho0 >= rho_inf > 0, got rho0={self.rho0}, rho_inf={self.rho_inf}"
            )
        if not self.decay > 0:
            raise ValueError(f"envelope.decay must be > 0, got {self.decay}")

    def sample(self, time: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """ρ_env at ``time`` (s), rad; the PPF of docs/method.md §5 used as the CI envelope (§7)."""
        return (self.rho0 - self.rho_inf) * np.exp(-self.decay * time) + self.rho_inf


class PlantConfig(BaseModel):
    """``[plant]``: which plant steps the run, and everything physical about it."""

    model_config = _MODEL
    kind: Literal["twin", "lumped"] = Field(
        "twin", description='"twin": MuJoCo with tooth contact; "lumped": the dead-zone model of '
        "docs/method.md §1 with parameters identified on the twin"
    )
    torque_limit: float = Field(5.0, gt=0, description="motor torque limit, N·m, motor side")
    penetration_limit: float | None = Field(
        None, gt=0, description="tooth penetration that counts as divergence, m (twin only; "
        "default: the twin's own limit)"
    )
    geometry: GearTrainSpec = GearTrainSpec()
    friction_motor: FrictionSpec = FrictionSpec()
    friction_load: FrictionSpec = FrictionSpec()
    disturbance: DisturbanceSpec = DisturbanceSpec()
    sensors: SensorSpec = SensorSpec()


class DesignConfig(BaseModel):
    """``[design]``: the controller's nominal model. Identified on the twin built from the same
    geometry; the scales let a study detune the model (1.0 = as identified)."""

    model_config = _MODEL
    source: Literal["identified"] = Field(
        "identified", description="where the nominal model comes from: identification on the "
        "twin of this geometry (models/mms4.identified.json for the default one)"
    )
    load_inertia_scale: float = Field(1.0, gt=0, description="factor on the identified J_m the controller assumes")
    motor_inertia_scale: float = Field(1.0, gt=0, description="factor on the identified J_i")
    mesh_stiffness_scale: float = Field(1.0, gt=0, description="factor on the identified k")
    backlash_scale: float = Field(1.0, ge=0, description="factor on the identified alpha")


class OutputsConfig(BaseModel):
    """``[outputs]``: what a run writes besides ``summary.json``."""

    model_config = _MODEL
    trace: bool = Field(True, description="write trace.parquet (one row per control tick)")
    recording: bool = Field(True, description="write recording.rrd for the Rerun viewer")
    display_rate: float = Field(30.0, gt=0, description="3D view frame rate, Hz")


class CheckConfig(BaseModel):
    """``[check]``: CI marking and the bounds ``--check`` and the CI test enforce."""

    model_config = _MODEL
    ci: bool = Field(False, description="run to the end in CI, which asserts the envelope and bounds")
    steady_start: float = Field(1.0, ge=0, description="start of the steady window, s")
    max_rms_error: float | None = Field(None, gt=0, description="bound on metrics.rms_error, rad")
    max_abs_error: float | None = Field(None, gt=0, description="bound on metrics.max_abs_error, rad")
    max_reversal_peak_error: float | None = Field(
        None, gt=0, description="bound on metrics.reversal_peak_error, rad"
    )


class Scenario(BaseModel):
    """A whole run: plant, sensors, disturbances, reference, controller, envelope, faults."""

    model_config = _MODEL
    name: str = Field(description="scenario name (default: the file's stem); names the output folder")
    description: str = Field("", description="one line saying what the scenario shows")
    duration: float = Field(10.0, gt=0, description="simulated time, s")
    control_period: float = Field(1.0e-3, gt=0, description="s")
    seed: int = Field(0, ge=0, description="master seed: sensor noise, disturbance phases and "
                      "reservoirs all derive from it")
    controller: str = Field("proposed", description="controller that runs: pid, dsc-fof, dsc-chd, "
                            "dsc-chd-cbias or proposed")
    plant: PlantConfig = PlantConfig()
    design: DesignConfig = DesignConfig()
    reference: Annotated[ReferenceSpec, Field(discriminator="kind")] = Field(
        default_factory=lambda: ReferenceSpec.__args__[0]()  # type: ignore[attr-defined]
    )
    envelope: EnvelopeSpec = EnvelopeSpec()
    faults: tuple[Annotated[FaultSpec, Field(discriminator="kind")], ...] = ()
    controllers: dict[str, dict[str, Any]] = Field(default_factory=dict)
    outputs: OutputsConfig = OutputsConfig()
    check: CheckConfig = CheckConfig()

    @pydantic.field_validator("controller")
    @classmethod
    def _known_controller(cls, name: str) -> str:
        if name not in CONTROLLER_NAMES:
            raise ValueError(f"must be one of {', '.join(CONTROLLER_NAMES)}, got {name!r}")
        return name

    @pydantic.field_validator("controllers")
    @classmethod
    def _valid_controller_tables(cls, tables: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        for name, table in tables.items():
            if name not in CONTROLLER_NAMES:
                raise ValueError(
                    f"unknown controller table {name!r}; expected one of {', '.join(CONTROLLER_NAMES)}"
                )
            try:
                _params_adapter(name).validate_python(table)
            except pydantic.ValidationError as err:
                first = err.errors()[0]
                loc = ".".join(str(p) for p in (name, *first["loc"]))
                raise ValueError(f"{loc}: {_friendly(first)}") from None
        return tables

    @pydantic.model_validator(mode="after")
    def _timing(self) -> Scenario:
        dt = self.plant.geometry.physics_timestep
        ratio = self.control_period / dt
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"control_period={self.control_period} s must be a whole multiple of "
                f"plant.geometry.physics_timestep={dt} s"
            )
        ticks = self.duration / self.control_period
        if ticks < 2:
            raise ValueError(f"duration={self.duration} s must cover at least two control periods")
        return self

    # --- derived -----------------------------------------------------------------------------

    @property
    def n_ticks(self) -> int:
        """Number of control ticks in the run."""
        return int(math.floor(self.duration / self.control_period + 1e-9))

    def controller_params(self, name: str | None = None) -> object:
        """The validated parameter dataclass of controller ``name`` (default: the scenario's)."""
        name = name or self.controller
        return _params_adapter(name).validate_python(self.controllers.get(name, {}))

    def with_controller(self, name: str) -> Scenario:
        """The same scenario run by another controller (its table in ``controllers`` applies)."""
        return self.model_copy(update={"controller": self._known_controller(name)})

    def resolved(self) -> dict[str, Any]:
        """Every value the run uses, defaults filled in (JSON-ready); written to summary.json."""
        data = self.model_dump(mode="json")
        data["controllers"] = {
            name: json.loads(json.dumps(dataclasses.asdict(self.controller_params(name))))
            for name in sorted(set(self.controllers) | {self.controller})
        }
        return data


def _clean(msg: str) -> str:
    return msg.removeprefix("Value error, ")


def _friendly(error: Mapping[str, Any]) -> str:
    """pydantic's message for one error, in the words of a scenario file."""
    msg = _clean(error["msg"])
    if error["type"] in {"extra_forbidden", "unexpected_keyword_argument"}:
        return "unknown key (check its spelling against docs/scenarios.md)"
    if error["type"] == "missing":
        return "required key is missing"
    if error["type"] == "union_tag_invalid":
        return f"unknown kind; {msg}"
    return msg


_UNION_TAGS = {"sine", "multisine", "scurve", "ramp_hold", "load_torque", "motor_loss", "motor_gain", "encoder_freeze"}


def _format_error(err: pydantic.ValidationError) -> tuple[str, str]:
    first = err.errors()[0]
    # pydantic puts the union tag into the location (reference.sine.amplitude): drop it
    loc = [str(p) for p in first["loc"] if str(p) not in _UNION_TAGS]
    msg = _friendly(first)
    field = ".".join(loc)
    if ": " in msg and msg.split(": ", 1)[0].count(".") >= 1 and field == "controllers":
        field, msg = msg.split(": ", 1)  # nested controller table errors carry their own path
        field = f"controllers.{field}"
    return field, msg


def parse_scenario(data: Mapping[str, Any], *, source: str = "<scenario>") -> Scenario:
    """Validate a mapping (parsed TOML or a summary's ``scenario``) into a :class:`Scenario`."""
    try:
        return Scenario.model_validate(dict(data))
    except pydantic.ValidationError as err:
        field, msg = _format_error(err)
        raise ScenarioError(source, field, msg) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario TOML file (or a ``summary.json`` holding a resolved scenario)."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise ScenarioError(source, "", "no such file (expected a scenario .toml or a summary.json)")
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ScenarioError(source, "", f"not valid JSON ({err})") from None
        if "scenario" not in data:
            raise ScenarioError(source, "scenario", "a summary.json must hold the resolved scenario")
        data = data["scenario"]
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ScenarioError(source, "", f"not valid TOML ({err})") from None
        data.setdefault("name", path.stem)
    return parse_scenario(data, source=source)
