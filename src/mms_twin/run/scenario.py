"""Scenario files: TOML → one frozen, validated :class:`Scenario`, the whole truth of a run.

The schema composes the specs each room defines (gear geometry, friction, disturbances, sensors,
reference, faults, controller parameters), so every default and every validation rule lives next
to the code it configures. Unknown keys are errors everywhere. Errors come out as one
:class:`ScenarioError` line naming the file, the field and what was expected, e.g.::

    scenarios/x.toml: controllers.proposed.chd.epsilon: must be > 0, got 0.0

A ``summary.json`` written by ``mms-twin run`` holds the resolved scenario under ``"scenario"``;
:func:`load_scenario` accepts such a file too, so any result can be re-run.

Validation covers the whole input space (issue 11): every number must be finite; types are
strict (``frequency = "0.125"`` is a string and refused, ``load_teeth = 100.0`` is not an
integer); the sizes that drive memory and time are bounded (:data:`MAX_TICKS` control ticks,
:data:`MAX_SUBSTEPS` physics steps per tick, and the geometry's own limits on teeth and profile
points); ``name`` is a plain folder name. So every scenario that validates can run, and its
resolved form round-trips through ``summary.json`` (strict JSON) unchanged.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import re
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import numpy.typing as npt
import pydantic
from pydantic import BaseModel, ConfigDict, Field

from mms_twin.control import registry
from mms_twin.control.ppf import rho_samples
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.sensors import SensorSpec
from mms_twin.run.faults import FaultSpec
from mms_twin.run.reference import ReferenceSpec

_MODEL = ConfigDict(extra="forbid", frozen=True)

MAX_TICKS = 1_000_000
"""Most control ticks of one run (duration / control_period): the trace holds one row of ~70
float64 columns per tick, so this bounds it near 0.6 GB (1000 s at the default 1 ms)."""
MAX_SUBSTEPS = 100
"""Most physics steps per control tick (control_period / physics_timestep)."""
NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,99}$"
"""A scenario name: it names the output folder, so no path separators, no leading dot."""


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
        return rho_samples(time, self.rho0, self.rho_inf, self.decay)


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
        "twin of this geometry (for the default one, the package's mms_twin/data/mms4.identified.json)"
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
    quicklook: bool = Field(True, description="write quicklook.png (error, z_i/alpha, motor torques; needs trace)")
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
    name: str = Field(pattern=NAME_PATTERN, description="scenario name; names the output folder "
                      "runs/NAME-CONTROLLER, so letters, digits and _ . + = - only, not starting with "
                      "'.'")
    description: str = Field("", description="one line saying what the scenario shows")
    duration: float = Field(10.0, gt=0, description="simulated time, s; at least two and at most "
                            "1,000,000 control periods (1000 s at the default 1 ms)")
    control_period: float = Field(1.0e-3, gt=0, description="s; a whole multiple, 1 to 100, of "
                                  "plant.geometry.physics_timestep")
    seed: int = Field(0, ge=0, description="master seed: sensor noise, disturbance phases and "
                      "reservoirs all derive from it")
    controller: str = Field("proposed", description="controller that runs: pid, dsc-fof, dsc-chd, "
                            "dsc-chd-cbias, proposed, an installed entry point of the group "
                            "mms_twin.controllers, or a plugin factory as module:attr")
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
        try:
            registry.resolve(name)
        except registry.ControllerError as err:
            raise ValueError(_controller_reason(name, str(err))) from None
        return name

    @pydantic.field_validator("controllers")
    @classmethod
    def _valid_controller_tables(cls, tables: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        for name, table in tables.items():
            try:
                registry.resolve(name)
            except registry.ControllerError as err:
                raise ValueError(f"{name}: {_controller_reason(name, str(err))}") from None
            kind = registry.params_type(name)
            if kind is not None:
                # strict: a string where a number is expected is refused, as everywhere else
                try:
                    registry.params_adapter(kind).validate_json(json.dumps(table), strict=True)
                except pydantic.ValidationError as err:
                    first = err.errors()[0]
                    field, msg = _locate([name, *first["loc"]],
                                         _friendly(first, (f"controllers.{name}", *first["loc"])))
                    raise ValueError(f"{field}: {msg}") from None
            try:  # unknown keys of plain dataclasses, a Params-less factory given a table
                registry.resolve_params(name, table)
            except registry.ControllerError as err:
                first = err.errors[0] if err.errors else {"loc": (), "msg": str(err), "type": "value_error"}
                loc = ".".join(str(p) for p in (name, *first["loc"]))
                raise ValueError(f"{loc}: {_friendly(first)}") from None
        return tables

    @pydantic.model_validator(mode="after")
    def _timing(self) -> Scenario:
        # "key: rule" messages: _format_error puts the key where pydantic gives none
        dt = self.plant.geometry.physics_timestep
        ratio = self.control_period / dt
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"control_period: must be a whole multiple of plant.geometry.physics_timestep="
                f"{dt} s, got {self.control_period}"
            )
        if round(ratio) > MAX_SUBSTEPS:
            raise ValueError(
                f"control_period: must be at most {MAX_SUBSTEPS} physics steps of "
                f"plant.geometry.physics_timestep={dt} s, got {self.control_period} ({round(ratio)} steps)"
            )
        ticks = self.duration / self.control_period
        if ticks < 2:
            raise ValueError(f"duration: must cover at least two control periods, got {self.duration}")
        if self.controller not in self.controllers:  # its table was checked with the others
            try:  # a plugin's Params may have fields without defaults
                registry.resolve_params(self.controller, {})
            except registry.ControllerError as err:
                raise ValueError(str(err)) from None
        self._check_learning_rates()
        if ticks > MAX_TICKS:
            raise ValueError(
                f"duration: must be at most {MAX_TICKS:,} control periods "
                f"({MAX_TICKS * self.control_period:g} s at control_period={self.control_period} s), "
                f"got {self.duration}"
            )
        return self

    def _check_learning_rates(self) -> None:
        """The discrete σ-law of every WESN (enabled or not) of the running controller needs
        Γ·σ·T < 1 (docs/method.md §3), a rule between its table and ``control_period``."""
        from mms_twin.control.wesn import WESNParams

        def walk(obj: Any, path: str) -> Iterator[tuple[str, WESNParams]]:
            if isinstance(obj, WESNParams):
                yield path, obj
            elif dataclasses.is_dataclass(obj):
                for f in dataclasses.fields(obj):
                    yield from walk(getattr(obj, f.name), f"{path}.{f.name}")

        for path, wesn in walk(self.controller_params(), f"controllers.{self.controller}"):
            product = wesn.learning_rate * wesn.sigma * self.control_period
            if not product < 1:  # checked by the network even when disabled
                raise ValueError(
                    f"{path}.learning_rate: must keep learning_rate*sigma*control_period < 1 (the "
                    f"discrete σ-law), got {wesn.learning_rate} (product {product:g})"
                )

    # --- derived -----------------------------------------------------------------------------

    @property
    def n_ticks(self) -> int:
        """Number of control ticks in the run."""
        return int(math.floor(self.duration / self.control_period + 1e-9))

    def controller_params(self, name: str | None = None) -> object:
        """The validated ``Params`` dataclass of controller ``name`` (default: the scenario's);
        None for a plugin factory without ``Params``."""
        name = name or self.controller
        return registry.resolve_params(name, self.controllers.get(name, {}))

    def with_controller(self, name: str, *, source: str = "--controller") -> Scenario:
        """The same scenario run by another controller (its table in ``controllers`` applies),
        validated again: the rules that tie a controller's parameters to the control period
        apply to it too.

        Raises
        ------
        ScenarioError
            Naming ``source`` (default ``--controller``).
        """
        self._known_controller(name)
        return parse_scenario({**self.model_dump(mode="json"), "controller": name}, source=source)

    def resolved(self) -> dict[str, Any]:
        """Every value the run uses, defaults filled in (JSON-ready); written to summary.json."""
        data = self.model_dump(mode="json")
        params = {name: self.controller_params(name) for name in sorted(set(self.controllers) | {self.controller})}
        data["controllers"] = {
            name: {} if p is None else json.loads(json.dumps(dataclasses.asdict(p)))
            for name, p in params.items()
        }
        return data


def _controller_reason(name: str, message: str) -> str:
    """The registry's one-line reason without its leading ``controller 'name': ``."""
    return message.removeprefix(f"controller {name!r}: ")


def _clean(msg: str) -> str:
    return msg.removeprefix("Value error, ").removeprefix("Assertion failed, ")


_TYPE_WORDS = {
    "float_type": "a number", "float_parsing": "a number", "int_type": "an integer",
    "int_parsing": "an integer", "int_from_float": "an integer", "bool_type": "true or false",
    "bool_parsing": "true or false", "string_type": "a string", "tuple_type": "an array",
    "list_type": "an array", "dict_type": "a table", "model_type": "a table",
    "dataclass_type": "a table", "model_attributes_type": "a table",
    "dataclass_exact_type": "a table",
}
_BOUND_WORDS = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}


def _shown(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, (list, tuple)):
        return f"an array of {len(value)}"
    return repr(value)


def _friendly(error: Mapping[str, Any], loc: tuple[Any, ...] = ()) -> str:
    """pydantic's error for one field, in the words of a scenario file (no pydantic wording)."""
    kind, ctx = error["type"], error.get("ctx") or {}
    value = error.get("input")
    if kind in {"extra_forbidden", "unexpected_keyword_argument"}:
        hint = _did_you_mean([str(p) for p in (loc or error["loc"])])
        return f"unknown key{hint} (every key: mms-twin validate --reference)"
    if kind in {"missing", "missing_keyword_argument", "missing_argument"}:
        if error["loc"] and isinstance(error["loc"][-1], int):
            return f"too few values (item [{error['loc'][-1]}] is missing)"
        return "required key is missing"
    if kind == "union_tag_invalid":
        tags = ", ".join(t.strip(" '") for t in str(ctx.get("expected_tags", "")).split(","))
        return f"unknown kind {ctx.get('tag')!r}; expected one of {tags}"
    if kind == "union_tag_not_found":
        return "needs a kind (every kind: mms-twin validate --reference)"
    if kind in _TYPE_WORDS:
        return f"expected {_TYPE_WORDS[kind]}, got {_shown(value)}"
    if kind in _BOUND_WORDS:
        bound = next(iter(ctx.values())) if ctx else "?"
        bound = f"{bound:g}" if isinstance(bound, (int, float)) else bound
        return f"must be {_BOUND_WORDS[kind]} {bound}, got {_shown(value)}"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected', '?').replace(' or ', ', ')}, got {_shown(value)}"
    if kind == "string_pattern_mismatch":
        return (f"must be a plain name (letters, digits and _ . + = -, not starting with '.'), "
                f"got {_shown(value)}")
    if kind in {"too_short", "too_long"}:
        return f"expected {ctx.get('min_length', ctx.get('max_length', '?'))} values, got {_shown(value)}"
    if kind == "finite_number":
        return f"must be a finite number, got {_shown(value)}"
    return _clean(error["msg"])


@functools.lru_cache(maxsize=1)
def _known_keys() -> tuple[str, ...]:
    """Every dotted key of the schema (the rows of ``mms-twin validate --reference``)."""
    from mms_twin.run.schema_doc import all_keys

    return tuple(all_keys())


def _did_you_mean(loc: list[str]) -> str:
    """``; did you mean plant.geometry.load_inertia?`` for an unknown key, or ``''``."""
    parts = [p for p in loc if p not in _UNION_TAGS and not p.isdigit()]
    if not parts:
        return ""
    wrong = ".".join(parts)
    leaf = parts[-1]
    keys = [k.replace("faults[].", "faults.") for k in _known_keys()]
    # the same name elsewhere (a key put in the wrong table), nearest table first
    same_leaf = [k for k in keys if k.split(".")[-1] == leaf and k != wrong]
    if same_leaf:
        same_leaf.sort(key=lambda k: -len(_common_prefix(k.split("."), parts)))
        return f"; did you mean {same_leaf[0]}?"
    # a near spelling among the keys of the same table
    prefix = ".".join(parts[:-1])
    siblings = [k.split(".")[-1] for k in keys if k.rsplit(".", 1)[0] == prefix] if prefix else \
        [k for k in keys if "." not in k] + sorted({k.split(".")[0] for k in keys})
    close = difflib.get_close_matches(leaf, siblings, n=1, cutoff=0.7)
    return f"; did you mean {f'{prefix}.' if prefix else ''}{close[0]}?" if close else ""


def _common_prefix(a: list[str], b: list[str]) -> list[str]:
    out = []
    for x, y in zip(a, b):
        if x != y:
            break
        out.append(x)
    return out


_UNION_TAGS = {"sine", "multisine", "scurve", "ramp_hold", "load_torque", "motor_loss", "motor_gain", "encoder_freeze"}
_OWN_PATH = re.compile(r"^([A-Za-z_][\w]*(?:\[\])?(?:\.[A-Za-z_]\w*)*) (must\b.*|is\b.*)$", re.S)


def _dotted(loc: list[Any]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) or str(part).isdigit() else (f".{part}" if out else str(part))
    return out


def _locate(loc: list[Any], msg: str) -> tuple[str, str]:
    """(field, message) with the field named once: a spec's own message ("chd.epsilon must be >
    0") carries the key below the location pydantic gives (the spec's table), so the two are
    joined rather than repeated ("controllers.proposed.chd.epsilon: must be > 0")."""
    loc = [p for p in loc if str(p) not in _UNION_TAGS]
    if msg.startswith("too few values (item [") and loc and isinstance(loc[-1], int):
        loc = loc[:-1]
    field = _dotted(loc)
    names = [str(p) for p in loc if not (isinstance(p, int) or str(p).isdigit())]
    m = _OWN_PATH.match(msg)
    if m and names:
        own = m.group(1).replace("[]", "").split(".")
        # the spec's own name for itself ("wesn", "dsc") stands for the table pydantic located
        if own[0] == names[-1] or len(own) > 1:
            rest = ".".join(own[1:])
            return (f"{field}.{rest}" if rest else field), m.group(2)
    if names and msg.startswith(f"{names[-1]} "):
        return field, msg[len(names[-1]) + 1:]
    return field, msg


_KEYED = re.compile(r"^([A-Za-z_][\w.]*): (.*)$", re.S)


def _format_error(err: pydantic.ValidationError) -> tuple[str, str]:
    first = err.errors()[0]
    loc = list(first["loc"])
    msg = _friendly(first, tuple(loc))
    keyed = _KEYED.match(msg)
    if not loc and keyed:  # a whole-scenario rule names its key itself ("duration: must ...")
        return keyed.group(1), keyed.group(2)
    if loc == ["controllers"] and ": " in msg:
        inner, msg = msg.split(": ", 1)  # nested controller table errors carry their own path
        return f"controllers.{inner}", msg
    return _locate(loc, msg)


def _non_finite(data: Any, path: list[Any]) -> Iterator[tuple[list[Any], Any]]:
    """(path, value) of every number that is not finite and every value JSON cannot hold."""
    if isinstance(data, Mapping):
        for key, value in data.items():
            yield from _non_finite(value, [*path, key])
    elif isinstance(data, (list, tuple)):
        for i, value in enumerate(data):
            yield from _non_finite(value, [*path, i])
    elif isinstance(data, float):
        if not math.isfinite(data):
            yield path, data
    elif not (data is None or isinstance(data, (str, int))):
        yield path, data


def parse_scenario(data: Mapping[str, Any], *, source: str = "<scenario>") -> Scenario:
    """Validate a mapping (parsed TOML or a summary's ``scenario``) into a :class:`Scenario`.

    Strict: numbers must be finite, strings are never read as numbers, values TOML has but JSON
    has not (dates) are refused, so what validates round-trips through ``summary.json``.

    Raises
    ------
    ScenarioError
        One line naming ``source``, the field and what was expected.
    """
    if not isinstance(data, Mapping):
        raise ScenarioError(source, "", f"expected a table of scenario keys, got {_shown(data)}")
    try:
        bad = list(_non_finite(data, []))
    except RecursionError:
        raise ScenarioError(source, "", "tables nested too deeply") from None
    for path, value in bad:
        field = _dotted(path)
        if isinstance(value, float):
            raise ScenarioError(source, field, f"must be a finite number, got {value}")
        raise ScenarioError(source, field, f"unsupported value {value!r} ({type(value).__name__}); "
                            "expected a number, string, boolean, array or table")
    try:
        return Scenario.model_validate_json(json.dumps(dict(data)), strict=True)
    except pydantic.ValidationError as err:
        field, msg = _format_error(err)
        raise ScenarioError(source, field, msg) from None


def scenario_data(path: str | Path) -> dict[str, Any]:
    """The raw (unvalidated) scenario mapping in ``path``: a scenario TOML, a ``summary.json``
    (its ``"scenario"``) or the JSON ``mms-twin validate --resolved`` prints.

    Raises
    ------
    ScenarioError
        For a missing file, a folder, a file that is not UTF-8 text, invalid TOML/JSON, or a JSON
        file that is neither form; one line naming the file and the field.
    """
    path = Path(path)
    source = str(path)
    if path.is_dir():
        raise ScenarioError(source, "", "is a folder, expected a scenario .toml or a summary.json")
    if path.exists() and not path.is_file():
        raise ScenarioError(source, "", "not a regular file (expected a scenario .toml or a summary.json)")
    if not path.is_file():
        raise ScenarioError(source, "", "no such file (expected a scenario .toml or a summary.json)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(source, "", "not a text file (UTF-8); expected a scenario .toml or a summary.json") from None
    except OSError as err:
        raise ScenarioError(source, "", f"cannot read it ({err.strerror})") from None
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as err:
            raise ScenarioError(source, "", f"not valid JSON ({err})") from None
        if not isinstance(data, dict):
            raise ScenarioError(source, "", "expected a JSON object (a summary.json or a resolved scenario)")
        if "scenario" in data:  # a summary.json
            data = data["scenario"]
            if not isinstance(data, dict):
                raise ScenarioError(source, "scenario", f"expected a table (the resolved scenario), got {_shown(data)}")
            return dict(data)
        if "metrics" in data:
            raise ScenarioError(source, "scenario", "a summary.json must hold the resolved scenario")
        return data  # `mms-twin validate --resolved` output: the scenario itself
    try:
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as err:
        raise ScenarioError(source, "", f"not valid TOML ({err})") from None
    data.setdefault("name", default_name(path))
    return data


def load_scenario(path: str | Path, *, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Read a scenario TOML file (or a ``summary.json`` holding a resolved scenario, or the
    output of ``mms-twin validate --resolved``).

    Parameters
    ----------
    overrides : mapping of dotted key -> value, optional
        Applied to the raw data before validation (:func:`mms_twin.run.overrides.apply_overrides`),
        so an overridden value is checked like the same value in the file. An error in an
        overridden key names ``--set`` as its source.

    Raises
    ------
    ScenarioError
        As :func:`scenario_data`, or for an invalid scenario; one line naming the file and field.
    """
    from mms_twin.run.overrides import OverrideError, apply_overrides

    source = str(path)
    data = scenario_data(path)
    if not overrides:
        return parse_scenario(data, source=source)
    try:
        data = apply_overrides(data, overrides)
    except OverrideError as err:
        raise ScenarioError("--set", err.key, err.expected) from None
    try:
        return parse_scenario(data, source=source)
    except ScenarioError as err:
        touched = [k for k in overrides if err.field == k or err.field.startswith(f"{k}.")
                   or k.startswith(f"{err.field}.")]
        if touched:
            raise ScenarioError(f"{source} with --set {touched[0]}", err.field, err.expected) from None
        raise


def default_name(path: str | Path) -> str:
    """The name of a scenario file without ``name``: its stem, made a plain folder name
    (``my run.toml`` -> ``my_run``)."""
    stem = re.sub(r"[^A-Za-z0-9_.+=-]", "_", Path(path).stem).lstrip(".")[:100]
    return stem or "scenario"
