"""The scenario file reference, generated from the schema itself (``docs/scenarios.md``).

Every key a scenario may hold is listed with its default and the sentence its own docstring
gives (numpydoc ``Attributes``/``Parameters`` of the spec dataclasses, ``Field`` descriptions of
the schema models), so the reference cannot drift from the code: ``mms-twin validate
--reference`` prints it and a test keeps the committed file identical.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import typing
from collections.abc import Iterator
from typing import Any

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

_ENTRY = re.compile(r"^(\s*)([A-Za-z_][\w]*(?:\s*,\s*[A-Za-z_]\w*)*)\s*:\s*(.*)$")


def _attribute_docs(cls: type) -> dict[str, str]:
    """Text of each entry of the numpydoc Attributes/Parameters sections of ``cls`` and its
    bases (a subclass's own entry wins)."""
    out: dict[str, str] = {}
    for klass in cls.__mro__:
        if klass is object or klass is BaseModel:
            continue
        for name, text in _own_attribute_docs(klass).items():
            out.setdefault(name, text)
    return out


def _own_attribute_docs(cls: type) -> dict[str, str]:
    doc = cls.__dict__.get("__doc__") or ""
    doc = inspect.cleandoc(doc)
    lines = doc.splitlines()
    out: dict[str, str] = {}
    in_section = False
    current: list[str] = []
    names: list[str] = []

    def flush() -> None:
        text = " ".join(s.strip() for s in current).strip()
        for n in names:
            out.setdefault(n, text)

    for i, line in enumerate(lines):
        if line.strip() in {"Attributes", "Parameters"} and i + 1 < len(lines) and set(lines[i + 1].strip()) == {"-"}:
            in_section = True
            continue
        if not in_section or set(line.strip()) == {"-"}:
            continue
        if line and not line.startswith(" ") and i + 1 < len(lines) and set(lines[i + 1].strip() or "x") == {"-"}:
            in_section = False  # next section header
            continue
        m = _ENTRY.match(line)
        if m and not m.group(1):
            flush()
            names = [n.strip() for n in m.group(2).split(",")]
            current = []
        elif line.startswith(" "):
            current.append(line)
    flush()
    return out


def _is_spec(tp: Any) -> bool:
    return isinstance(tp, type) and (issubclass(tp, BaseModel) or dataclasses.is_dataclass(tp))


def _fields(cls: type) -> Iterator[tuple[str, Any, Any, str]]:
    """(name, annotation, default, description) of a schema model or spec dataclass."""
    if issubclass(cls, BaseModel):
        docs = _attribute_docs(cls)
        for name, f in cls.model_fields.items():
            if f.default is not PydanticUndefined:
                default = f.default
            elif f.default_factory is not None:
                default = f.default_factory()
            else:
                default = PydanticUndefined
            yield name, f.annotation, default, f.description or docs.get(name, "")
    else:
        docs = _attribute_docs(cls)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = PydanticUndefined
            yield f.name, hints[f.name], default, docs.get(f.name, "")


_ROLE = re.compile(r":(?:class|func|meth|data|attr|mod|math|obj):`~?([^`]+)`")


def _markdown(text: str) -> str:
    """Docstring text as Markdown: Sphinx roles and ``literals`` become `code` spans."""
    text = _ROLE.sub(lambda m: f"`{m.group(1).split('.')[-1]}`", text)
    return text.replace("``", "`")


def _allowed(annotation: Any) -> tuple[Any, ...]:
    """The values a ``Literal`` (or an optional ``Literal``) annotation allows, else ()."""
    if typing.get_origin(annotation) is typing.Literal:
        return typing.get_args(annotation)
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if len(args) == 1 and typing.get_origin(args[0]) is typing.Literal:
        return typing.get_args(args[0])
    return ()


def _format_default(value: Any) -> str:
    if value is PydanticUndefined:
        return "required"
    if value is None:
        return "—"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return "[" + ", ".join(_format_default(v) for v in value) + "]"
    return repr(value)


def rows(cls: type, prefix: str = "") -> Iterator[tuple[str, str, str]]:
    """(dotted key, default, description) for every leaf key below ``cls``."""
    for name, ann, default, text in _fields(cls):
        key = f"{prefix}{name}"
        if _is_spec(ann):
            yield from rows(ann, key + ".")
            continue
        text = _markdown(text).strip()
        allowed = _allowed(ann)
        if allowed:
            values = ", ".join(f'`"{a}"`' for a in allowed)
            text = (text.rstrip(".") + ". " if text else "") + (f"One of {values}." if len(allowed) > 1 else f"The only value: {values}.")
        shown = "the file's stem" if key == "name" else _format_default(default)
        yield key, shown, text.replace("|", "\\|")


def all_keys() -> Iterator[str]:
    """Every dotted key a scenario may hold (``faults[].start``, ``controllers.pid.kp``), for
    the "did you mean" of an unknown key."""
    from mms_twin.control.registry import CONTROLLER_NAMES, params_type
    from mms_twin.run.faults import FaultSpec
    from mms_twin.run.reference import ReferenceSpec
    from mms_twin.run.scenario import Scenario

    for key, _, _ in rows(Scenario):
        if key.split(".")[0] not in {"reference", "faults", "controllers"}:
            yield key
    for cls in typing.get_args(ReferenceSpec):
        yield from (k for k, _, _ in rows(cls, "reference."))
    for cls in typing.get_args(FaultSpec):
        yield from (k for k, _, _ in rows(cls, "faults[]."))
    for name in CONTROLLER_NAMES:
        yield from (k for k, _, _ in rows(params_type(name), f"controllers.{name}."))


def _table(entries: Iterator[tuple[str, str, str]]) -> list[str]:
    out = ["| key | default | meaning |", "|---|---|---|"]
    out += [f"| `{k}` | `{d}` | {t} |" for k, d, t in entries]
    return out


def scenario_reference() -> str:
    """The Markdown reference of every scenario key (``docs/scenarios.md``)."""
    from mms_twin.control.registry import CONTROLLER_NAMES, params_type
    from mms_twin.run.faults import FaultSpec
    from mms_twin.run.reference import ReferenceSpec
    from mms_twin.run.scenario import Scenario

    lines = [
        "# Scenario files: every key",
        "",
        "Generated from the schema by `mms-twin validate --reference > docs/scenarios.md`; a test",
        "keeps this file identical to what the code says. Units are SI (rad, rad/s, N·m, s, m);",
        "motor-side quantities are at the motor shaft, load-side at the load. Unknown keys are",
        "errors. `mms-twin validate FILE --resolved` prints every value a file resolves to.",
        "",
        "## Top level, `[plant]`, `[design]`, `[envelope]`, `[outputs]`, `[check]`",
        "",
    ]
    skip = {"reference", "faults", "controllers"}
    top = [r for r in rows(Scenario) if r[0].split(".")[0] not in skip]
    lines += _table(iter(top))
    lines += ["", "## `[reference]`: one of these kinds", ""]
    for cls in typing.get_args(ReferenceSpec):
        lines += [f"### `kind = \"{cls.kind if isinstance(cls.kind, str) else cls.__dataclass_fields__['kind'].default}\"`", ""]
        lines += [_markdown((inspect.getdoc(cls) or "").split("\n\n")[0].replace("\n", " ")), ""]
        lines += _table(r for r in rows(cls, "reference.") if r[0] != "reference.kind")
        lines.append("")
    lines += ["## `[[faults]]`: a list of events, each one of these kinds", ""]
    for cls in typing.get_args(FaultSpec):
        kind = typing.get_args(typing.get_type_hints(cls)["kind"])[0]
        lines += [f"### `kind = \"{kind}\"`", "", _markdown((inspect.getdoc(cls) or "").split("\n\n")[0].replace("\n", " ")), ""]
        lines += _table(r for r in rows(cls, "faults[].") if r[0] != "faults[].kind")
        lines.append("")
    lines += [
        "## `[controllers.NAME]`: parameters of each controller",
        "",
        "The scenario's `controller` runs with its table; the other tables are used by",
        "`--controller NAME` and `mms-twin compare`. Equations: `docs/method.md`.",
        "",
    ]
    for name in CONTROLLER_NAMES:
        lines += [f"### `[controllers.{name}]`", ""]
        lines += _table(rows(params_type(name), f"controllers.{name}."))
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"
