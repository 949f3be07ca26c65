"""Property test of the whole input space (issue 11): ``validate`` accepts exactly what ``run`` runs.

Hypothesis starts from a valid resolved scenario (a 20-tick run, so each example is cheap) and
changes one thing: a leaf anywhere in the schema set to a drawn value (numbers of every size and
sign, NaN, ±inf, strings, booleans, arrays, tables), an unknown key added to a table, the
reference swapped for another kind with drawn parameters, or a fault added. Each example goes
through the real command line (``mms-twin validate`` then ``mms-twin run``) and must either

* be refused by both with exit 2 and the same single line ``FILE: FIELD: reason`` naming a field
  related to what changed, never a traceback; or
* be accepted by ``validate`` and then run (exit 0 or 3: a run may diverge, but it runs), with
  its resolved scenario surviving a strict-JSON round trip.

The design model's identification on a changed geometry is replaced by the default one's (a run
needs *a* nominal model; identifying each drawn geometry would cost seconds per example).
Example counts are kept so the file runs in well under a minute.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import tempfile
from pathlib import Path
from typing import Any

import pytest

import hypothesis  # in the test extra: missing, it must fail, not skip
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from mms_twin.cli import main  # noqa: E402
from mms_twin.run.scenario import MAX_TICKS, parse_scenario  # noqa: E402

BASE = parse_scenario({
    "name": "prop", "duration": 0.02, "seed": 1,
    "plant": {"kind": "lumped"}, "outputs": {"recording": False},
}).resolved()

CROSS_FIELD = {"duration", "control_period"}  # rules that relate several keys name one of these


def _leaves(data: Any, path: tuple = ()) -> list[tuple[tuple, Any]]:
    if isinstance(data, dict):
        return [leaf for k, v in data.items() for leaf in _leaves(v, (*path, k))]
    return [(path, data)]


LEAVES = _leaves(BASE)
TABLES = sorted({path[:-1] for path, _ in LEAVES if len(path) > 1} | {()})

_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, -1.0, 1e-300, 1e300, 1e7, 1e5, 0.5, 2.0, 1e-9]),
    st.integers(min_value=-(10**12), max_value=10**12),
)
_any_value = st.one_of(
    _numbers, st.booleans(), st.text(max_size=8), st.none(),
    st.lists(_numbers, max_size=6), st.dictionaries(st.text(max_size=4), _numbers, max_size=2),
)


def _value_for(default: Any) -> st.SearchStrategy:
    """Mostly values of the default's own type (near the boundary of what is valid), some of any."""
    if isinstance(default, bool):
        own = st.booleans()
    elif isinstance(default, (int, float)):
        own = _numbers
    elif isinstance(default, list):
        own = st.lists(_numbers, max_size=6)
    elif isinstance(default, str):
        own = st.one_of(st.text(max_size=12), st.sampled_from(
            ["pid", "proposed", "twin", "lumped", "sine", "mexican_hat", "morlet", "auto", "measured",
             "../x", "/abs", ".hidden", "ok_name"]))
    else:
        own = _any_value
    return st.one_of(own, own, own, _any_value)


@st.composite
def scenarios(draw) -> tuple[dict[str, Any], tuple]:
    """(scenario data, the path of what changed)."""
    data = json.loads(json.dumps(BASE))
    how = draw(st.sampled_from(["leaf", "leaf", "leaf", "leaf", "unknown_key", "reference", "fault"]))
    if how == "leaf":
        path, default = draw(st.sampled_from(LEAVES))
        node = data
        for part in path[:-1]:
            node = node[part]
        node[path[-1]] = draw(_value_for(default))
        return data, path
    if how == "unknown_key":
        table = draw(st.sampled_from(TABLES))
        node = data
        for part in table:
            node = node[part]
        key = draw(st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=10))
        if key in node:
            key += "_x"
        node[key] = draw(_numbers)
        return data, (*table, key)
    if how == "reference":
        kind = draw(st.sampled_from(["sine", "multisine", "scurve", "ramp_hold", "square"]))
        keys = {"sine": ["amplitude", "frequency", "phase", "offset"],
                "multisine": ["amplitudes", "frequencies", "phases", "offset"],
                "scurve": ["positions", "move_starts", "move_time"],
                "ramp_hold": ["times", "angles", "blend"], "square": ["amplitude"]}[kind]
        ref: dict[str, Any] = {"kind": kind}
        for key in draw(st.lists(st.sampled_from(keys), unique=True, max_size=len(keys))):
            arrays = {"amplitudes", "frequencies", "phases", "positions", "move_starts", "times", "angles"}
            ref[key] = draw(st.lists(_numbers, max_size=5) if key in arrays else _numbers)
        data["reference"] = ref
        return data, ("reference",)
    kind = draw(st.sampled_from(["load_torque", "motor_loss", "motor_gain", "encoder_freeze"]))
    fault: dict[str, Any] = {"kind": kind, "start": draw(_numbers)}
    if draw(st.booleans()):
        fault["end"] = draw(_numbers)
    extra = {"load_torque": {"torque": _numbers}, "motor_loss": {"motor": st.sampled_from(["motor1", "motor5"])},
             "motor_gain": {"motor": st.sampled_from(["motor2", "x"]), "gain": _numbers},
             "encoder_freeze": {"sensor": st.sampled_from(["load", "motor4", "motor0"])}}[kind]
    for key, strategy in extra.items():
        fault[key] = draw(strategy)
    data["faults"] = [fault]
    return data, ("faults",)


def _cli(*argv: Any) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


_LINE = re.compile(r"^mms-twin: error: (?P<source>\S+?): (?P<field>[A-Za-z_][\w.\[\]-]*): (?P<reason>.+)$")


def _head(key: str) -> str:
    return re.split(r"[.\[]", key, maxsplit=1)[0]


@pytest.fixture(scope="module", autouse=True)
def _default_design_model():
    """The default geometry's identified model for every drawn geometry (see the module doc)."""
    from mms_twin.run import build

    mp = pytest.MonkeyPatch()
    default = build.identified_params(build.GearTrainSpec())
    mp.setattr(build, "identified_params", lambda geometry: default)
    yield
    mp.undo()


@settings(max_examples=70, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large])
@given(scenarios())
@pytest.mark.slow
def test_validate_accepts_exactly_what_run_runs(example):
    data, changed = example
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "summary.json"
        path.write_text(json.dumps({"scenario": data}))  # NaN/Infinity written as JSON extensions
        code, _, stderr = _cli("validate", path)
        assert "Traceback" not in stderr
        if code != 0:
            assert code == 2, stderr
            lines = stderr.strip().splitlines()
            assert len(lines) == 1, stderr
            m = _LINE.match(lines[0])
            assert m and m.group("source") == str(path), lines[0]
            field = m.group("field")
            for leak in ("Input should", "Input tag", "validation error", "pydantic", "after validation"):
                assert leak not in lines[0], lines[0]
            assert _head(field) == str(changed[0]) or _head(field) in CROSS_FIELD, (changed, lines[0])
            run_code, _, run_stderr = _cli("run", path, "--out", Path(tmp) / "out", "--quiet")
            assert (run_code, run_stderr) == (2, stderr), "run refuses it with the same line"
            return
        scenario = parse_scenario(json.loads(path.read_text())["scenario"])
        assert 2 <= scenario.n_ticks <= MAX_TICKS
        again = parse_scenario(json.loads(json.dumps(scenario.resolved(), allow_nan=False)))
        assert again.resolved() == scenario.resolved(), "what validates round-trips through summary.json"
        if scenario.n_ticks > 2000:
            return  # bounded, but too long to run here
        run_code, _, run_stderr = _cli("run", path, "--out", Path(tmp) / "out", "--quiet")
        assert "Traceback" not in run_stderr
        assert run_code in (0, 3), (changed, run_code, run_stderr)
        summary = json.loads((Path(tmp) / "out" / "summary.json").read_text())
        assert summary["termination"] in ("completed", "diverged")
