"""Dependencies point one way (README "Layout"): every module of every room is read with ``ast``
and its imports (module level and inside functions) are checked against its room's rule.

    interface  -> nothing of mms_twin
    data       -> nothing of mms_twin         (package data handles)
    _jit       -> nothing of mms_twin         (numba compiled on first call)
    exit_codes -> nothing of mms_twin         (the CLI's exit codes, raised from run/)
    control    -> interface, control          (never MuJoCo, Rerun, gymnasium)
    plant      -> interface, data, plant      (never control: what both share is the interface)
    io         -> interface, data, control, plant, io
    run        -> everything but cli
    cli        -> anything
    mms_twin/__init__.py imports nothing of the package at import time (names load on first use)
"""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import pytest

import mms_twin

PACKAGE = pathlib.Path(mms_twin.__file__).parent

ROOMS = {
    "interface": ("mms_twin.interface",),
    "data": ("mms_twin.data",),
    "_jit": ("mms_twin._jit",),
    "exit_codes": ("mms_twin.exit_codes",),
    "control": ("mms_twin.interface", "mms_twin._jit", "mms_twin.control"),
    "plant": ("mms_twin.interface", "mms_twin._jit", "mms_twin.data", "mms_twin.plant"),
    "io": ("mms_twin.interface", "mms_twin._jit", "mms_twin.exit_codes", "mms_twin.data", "mms_twin.control", "mms_twin.plant", "mms_twin.io"),
    "run": ("mms_twin.interface", "mms_twin._jit", "mms_twin.exit_codes", "mms_twin.data", "mms_twin.control", "mms_twin.plant", "mms_twin.io",
            "mms_twin.run"),
}
FORBIDDEN_THIRD_PARTY = {
    "interface": ("mujoco", "rerun", "gymnasium", "pydantic", "pyarrow", "numba"),
    "control": ("mujoco", "rerun", "gymnasium", "pyarrow"),
    "plant": ("rerun", "gymnasium", "pyarrow"),
    "io": ("gymnasium",),
}


def _imports(tree: ast.AST) -> list[str]:
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
            if node.module == "mms_twin":  # ``from mms_twin import x`` reaches x's room
                names += [f"mms_twin.{a.name}" for a in node.names if not a.name.startswith("__")]
    return names


def _room_files(room: str) -> list[pathlib.Path]:
    path = PACKAGE / f"{room}.py"
    return [path] if path.is_file() else sorted((PACKAGE / room).glob("*.py"))


def _is_mms(name: str) -> bool:
    return name == "mms_twin" or name.startswith("mms_twin.")


def _allowed(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("room", sorted(ROOMS))
def test_every_room_imports_only_the_rooms_below_it(room):
    files = _room_files(room)
    assert files, f"no modules found for room {room}"
    for path in files:
        for name in _imports(ast.parse(path.read_text(encoding="utf-8"))):
            where = f"{path.relative_to(PACKAGE)} imports {name}"
            if _is_mms(name):
                # the bare package (``from mms_twin import __version__``) is allowed everywhere
                # above the interface; its names are checked through the expanded entries
                assert name == "mms_twin" and room != "interface" or _allowed(name, ROOMS[room]), where
            else:
                assert not name.startswith(FORBIDDEN_THIRD_PARTY.get(room, ())), where


def test_the_rules_would_catch_a_plant_module_importing_control():
    # the check itself can fail: the old plant -> control.base import is refused by the plant rule
    bad = ast.parse("from mms_twin.control.base import Measurement\nfrom mms_twin import MOTOR_NAMES")
    names = _imports(bad)
    assert not all(_allowed(n, ROOMS["plant"]) for n in names if n != "mms_twin")
    assert _allowed("mms_twin.interface", ROOMS["plant"])


def test_only_the_gym_module_imports_gymnasium():
    for path in PACKAGE.rglob("*.py"):
        if path.name == "gym_env.py":
            continue
        for name in _imports(ast.parse(path.read_text(encoding="utf-8"))):
            assert not name.startswith("gymnasium"), f"{path.relative_to(PACKAGE)} imports {name}"


def test_the_package_root_imports_nothing_at_import_time():
    tree = ast.parse((PACKAGE / "__init__.py").read_text(encoding="utf-8"))
    for node in tree.body:  # module-level statements only; TYPE_CHECKING blocks never run
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        for name in _imports(node):
            assert not _is_mms(name), f"mms_twin/__init__.py imports {name} at import time"
    code = "import sys, mms_twin; print(sorted(m for m in ('numpy', 'mujoco', 'pydantic', 'gymnasium') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_one_source_for_the_motor_count():
    from mms_twin import control, interface
    from mms_twin.control import base

    assert base.N_MOTORS is interface.N_MOTORS and mms_twin.N_MOTORS is interface.N_MOTORS
    assert mms_twin.MOTOR_NAMES is interface.MOTOR_NAMES
    assert len(interface.MOTOR_NAMES) == interface.N_MOTORS
    assert base.Measurement is interface.Measurement is mms_twin.Measurement
    assert control is not None
    for path in PACKAGE.rglob("*.py"):
        if path.name == "interface.py":
            continue
        text = path.read_text(encoding="utf-8")
        assert "N_MOTORS = " not in text and "MOTOR_NAMES: tuple" not in text, path.name
