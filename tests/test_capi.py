"""The twin's compiled control period (plant/period.py) and MuJoCo's C API from numba
(plant/_capi.py): the compiled path is the one taken here, gives the bits of the Python path,
and a layout that disagrees with the bindings sends the twin back to the Python path."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from mms_twin.plant import _capi
from mms_twin.plant.disturbance import DisturbanceSpec
from mms_twin.plant.friction import FrictionSpec
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.sensors import SensorSpec
from mms_twin.plant.twin import TwinPlant

PERIOD = 1e-3
ROOT = Path(__file__).resolve().parents[1]
LUGRE_MOTOR = FrictionSpec(model="lugre", coulomb=0.02, static=0.03, stribeck_velocity=0.5,
                           viscous=1e-3, sigma0=50.0, sigma1=0.05)  # fmt: skip
STRIBECK_LOAD = FrictionSpec(model="stribeck", coulomb=0.3, static=0.4, smoothing_velocity=0.01)


def make(plant_type: type[TwinPlant] = TwinPlant, **kw) -> TwinPlant:
    args = dict(
        control_period=PERIOD,
        friction_motor=LUGRE_MOTOR,
        friction_load=STRIBECK_LOAD,
        disturbance=DisturbanceSpec(load_constant=0.05, load_amplitude=0.2, noise_std=0.05),
        sensors=SensorSpec(motor_noise_std=1e-5, load_noise_std=1e-6),
        torque_limit=5.0,
    )
    args.update(kw)
    return plant_type(GearTrainSpec(), **args)


def drive(k: int) -> np.ndarray:
    """Square waves at 2.5 N·m, 1–20 Hz per motor (reversals and flank changes), then above the
    5 N·m limit from 0.3 s (clipped commands)."""
    t = k * PERIOD
    amp = 2.5 if k < 300 else 6.0
    freqs = np.array([1.0, 3.3, 8.7, 20.0])
    return amp * np.sign(np.sin(2 * np.pi * freqs * t + np.arange(4) * 0.7) + 1e-12)


def run(plant: TwinPlant, ticks: int) -> list[list[np.ndarray]]:
    """Every number the plant gives per period (state, measurement) as float arrays."""
    rows = []
    measurement = plant.reset(np.random.default_rng(7))
    for k in range(ticks):
        s = plant.state()
        rows.append([np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (
            s.time, s.load_angle, s.load_velocity, s.motor_angles, s.motor_velocities,
            s.motor_torque, s.backlash, s.mesh_torque, s.penetration, measurement.motor_angles,
            measurement.motor_velocities, measurement.load_angle, measurement.load_velocity,
            plant.data.qfrc_applied.copy(), np.array([plant.data.ncon], dtype=np.float64),
        )])  # fmt: skip
        measurement = plant.step(drive(k), extra_load_torque=0.1 * np.sin(k * 0.01))
    return rows


def test_the_compiled_period_is_the_path_taken_on_this_mujoco() -> None:
    p = make()
    assert p.compiled_period, p.compiled_period_reason
    assert p.compiled_period_reason == ""
    assert isinstance(_capi.capi(), _capi.CApi)
    assert not make(compiled_period=False).compiled_period


@pytest.mark.parametrize("jacobian", ["dense", "sparse"])
def test_compiled_period_gives_the_bits_of_the_python_path(jacobian: str) -> None:
    """Over 0.6 s with contacts, reversals and clipped commands, LuGre and Stribeck friction,
    disturbance noise and encoder noise, every number of every period is the same float."""
    plants = [make(), make(compiled_period=False)]
    for p in plants:
        p.model.opt.jacobian = getattr(mujoco.mjtJacobian, f"mjJAC_{jacobian.upper()}")
    compiled, python = (run(p, 600) for p in plants)
    assert plants[0].compiled_period and not plants[1].compiled_period
    for k, (a, b) in enumerate(zip(compiled, python, strict=True)):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert np.array_equal(x, y), f"period {k}, quantity {i}: {x} != {y}"
    ncon = np.array([r[-1][0] for r in compiled])
    mesh = np.array([r[7] for r in compiled])
    assert ncon.max() > 0 and np.array([r[8][0] for r in compiled]).max() > 0  # teeth touched
    # Each mesh carried torque both ways (a reversal across the gap), and was free in between.
    assert np.all(mesh.max(axis=0) > 0.1) and np.all(mesh.min(axis=0) < -0.1)
    assert np.any(ncon == 0) or np.any(np.all(mesh == 0.0, axis=1))


@pytest.mark.parametrize("field", ["ncon", "maxuse_arena", "qvel", "contact_size", "contact_dist", "efc_force"])
def test_a_wrong_layout_is_rejected_and_the_twin_falls_back(field: str, monkeypatch) -> None:
    api = _capi.capi()
    assert isinstance(api, _capi.CApi)
    shift = 8 if field != "ncon" else 4
    wrong = dataclasses.replace(
        api, layout=dataclasses.replace(api.layout, **{field: getattr(api.layout, field) + shift})
    )
    m = mujoco.MjModel.from_xml_string(_capi._VERIFY_XML)
    d = mujoco.MjData(m)
    assert _capi.verify(api, m, d) is None
    reason = _capi.verify(wrong, m, d)
    assert reason and "\n" not in reason, reason

    monkeypatch.setattr(_capi, "capi", lambda: wrong)
    fallback = make()
    assert not fallback.compiled_period
    named = {"contact_size": "sizeof(mjContact)", "contact_dist": "mjContact.dist"}.get(field, f"mjData.{field}")
    assert named in reason and fallback.compiled_period_reason.split(":")[0] == reason.split(":")[0]
    monkeypatch.undo()
    reference = make()
    assert reference.compiled_period
    for x, y in zip(run(fallback, 150), run(reference, 150), strict=True):
        assert all(np.array_equal(a, b) for a, b in zip(x, y, strict=True))


def test_no_library_and_adaptive_substeps_keep_the_python_path(monkeypatch) -> None:
    assert "adaptive" in make(adaptive_substeps=True).compiled_period_reason
    monkeypatch.setattr(_capi, "capi", lambda: "MuJoCo's C API is not usable from compiled code: test")
    p = make()
    assert not p.compiled_period and p.compiled_period_reason.endswith(": test")
    p.reset(np.random.default_rng(0))
    p.step(np.ones(4))


def test_a_twin_is_not_copied_with_the_addresses_of_another_mjdata() -> None:
    import copy

    p = make()
    for copier in (copy.copy, copy.deepcopy):
        with pytest.raises(TypeError, match="cannot be copied"):
            copier(p)


def test_struct_layout_follows_the_c_rules() -> None:
    """mjContact's size and mjData's pointer fields at the offsets the bindings use."""
    m = mujoco.MjModel.from_xml_string(_capi._VERIFY_XML)
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d)
    contact = _capi.struct_layout("mjContact")
    assert d.ncon > 0 and contact["__size__"] == d.contact.dist.strides[0]
    assert contact["__size__"] % contact["__align__"] == 0
    data = _capi.struct_layout("mjData")
    import ctypes

    for name in ("qpos", "qvel", "qacc", "xpos", "efc_force"):
        assert ctypes.c_void_p.from_address(d._address + data[name]).value == getattr(d, name).ctypes.data
    assert ctypes.c_int.from_address(d._address + data["ncon"]).value == d.ncon
    with pytest.raises(_capi.LayoutError):
        _capi.struct_layout("noSuchStruct")


_CACHE_CHILD = """
import json, sys
import numpy as np
from mms_twin.plant import period
sys.path.insert(0, sys.argv[1])
from test_capi import make, drive
p = make()
assert p.compiled_period, p.compiled_period_reason
p.reset(np.random.default_rng(1))
for k in range(100):
    p.step(drive(k))
from mms_twin.plant import _capi
k = getattr(period.run_period, "_dispatcher", None) or period.run_period
print(json.dumps({"qpos": p.data.qpos.tolist(), "hits": sum(k.stats.cache_hits.values()),
                  "misses": sum(k.stats.cache_misses.values()), "mj_step": _capi.capi().mj_step}))
"""


@pytest.mark.slow
def test_the_cached_period_kernel_works_in_another_process(tmp_path) -> None:
    """The first process compiles the period kernel into an empty cache; the second loads it
    (a hit, no miss) with MuJoCo mapped at another address, and steps to the same bits: no
    address of the first process is in the cached code."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT / "src")}
    out = []
    for _ in range(2):
        proc = subprocess.run([sys.executable, "-c", _CACHE_CHILD, str(ROOT / "tests")], env=env,
                              capture_output=True, text=True, timeout=600)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        out.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    cold, warm = out
    assert cold["misses"] > 0 and warm["hits"] > 0 and warm["misses"] == 0, out
    assert cold["qpos"] == warm["qpos"]
    aslr = Path("/proc/sys/kernel/randomize_va_space")
    if aslr.exists() and aslr.read_text().strip() != "0":  # the library moved between processes
        assert cold["mj_step"] != warm["mj_step"]


def _divergences(compiled: bool) -> list[tuple[str, float, str]]:
    from mms_twin.plant.base import PlantDivergedError

    errors = []
    deep = make(compiled_period=compiled, penetration_limit=1e-7)
    assert deep.compiled_period is compiled
    deep.reset(np.random.default_rng(0))
    with pytest.raises(PlantDivergedError) as err:
        for _ in range(200):
            deep.step(np.array([5.0, 0.0, 0.0, 0.0]))
    errors.append((str(err.value), err.value.time, err.value.where))
    bad = make(compiled_period=compiled)
    bad.reset(np.random.default_rng(0))
    bad.step(np.zeros(4))
    with pytest.raises(PlantDivergedError) as err:
        bad.step(np.array([0.0, np.inf, np.nan, 0.0]))  # inf clips to the limit: motor3 is bad
    errors.append((str(err.value), err.value.time, err.value.where))
    warned = make(compiled_period=compiled)
    warned.reset(np.random.default_rng(0))
    warned.data.qvel[0] = np.inf
    with pytest.raises(PlantDivergedError) as err:
        warned.step(np.zeros(4))
    errors.append((str(err.value), err.value.time, err.value.where))
    return errors


def test_divergence_is_reported_alike_on_both_paths(monkeypatch, tmp_path) -> None:
    """Penetration, a non-finite command and a MuJoCo warning raise the same messages, times and
    places from the compiled period as from the Python one."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT to the working directory
    compiled, python = _divergences(True), _divergences(False)
    assert compiled == python
    assert "tooth penetration" in compiled[0][0] and compiled[0][2] == "motor1 mesh"
    assert compiled[1][2] == "motor3 command"
    assert "mjWARN_BADQVEL" in compiled[2][0]


def test_set_state_then_steps_give_the_same_bits_on_both_paths() -> None:
    plants = [make(), make(compiled_period=False)]
    for p in plants:
        load = 0.01
        p.set_state(load_angle=load, motor_angles=np.full(4, p.gear_ratio * load), load_velocity=0.5,
                    motor_velocities=np.full(4, 0.5 * p.gear_ratio), rng=np.random.default_rng(4))
    out: list[list[np.ndarray]] = [[], []]
    for k in range(200):
        for p, o in zip(plants, out, strict=True):
            m = p.step(drive(k))
            s = p.state()
            o.append(np.concatenate([m.motor_angles, m.motor_velocities, [m.load_angle, m.load_velocity],
                                     s.motor_angles, s.motor_velocities, s.mesh_torque, [s.penetration]]))
    assert np.array_equal(np.array(out[0]), np.array(out[1]))
    assert np.array(out[0])[:, -1].max() > 0  # the teeth met


def test_the_period_kernels_cache_stamp_covers_the_intrinsics_and_callees() -> None:
    """Editing plant/_capi.py (the intrinsics), friction.py or sensors.py recompiles the
    period kernel: their files are in its cache's freshness stamp (mms_twin._jit)."""
    from mms_twin import _jit
    from mms_twin.plant import friction, period, sensors

    make()  # compiles or loads run_period
    dispatcher = period.run_period
    dispatcher = getattr(dispatcher, "_dispatcher", None) or dispatcher
    files = _jit._SOURCE_FILES[id(dispatcher)]
    for module in (_capi, friction, sensors, period):
        assert os.path.abspath(module.__file__) in files
    stamp = dispatcher._cache._cache_file._source_stamp
    assert os.path.abspath(_capi.__file__) in {entry[0] for entry in stamp[1]}


def test_a_run_whose_arena_fills_goes_on_in_python_with_the_same_bits() -> None:
    """A fatal MuJoCo error reaches Python only through the bindings: once the arena's use passes
    the guard, the twin leaves the compiled period mid-run, and every number stays the same."""
    from mms_twin.plant.twin import ARENA_GUARD

    reference = make()
    expected = run(reference, 600)
    assert reference.compiled_period  # this run stays far below the guard
    assert reference.data.maxuse_arena < ARENA_GUARD * reference.model.narena

    class FillingArena(TwinPlant):
        """The guard crossed at period 300 (the arena's use of this model is flat, so a real
        crossing cannot be staged)."""

        def step(self, motor_torque, **kw):
            if round(self.time / PERIOD) == 300:
                self._arena_guard = -1.0
            return super().step(motor_torque, **kw)

    guarded = make(FillingArena)
    rows = run(guarded, 600)
    assert not guarded.compiled_period and "left at t = 0.301 s" in guarded.compiled_period_reason
    for k, (a, b) in enumerate(zip(expected, rows, strict=True)):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert np.array_equal(x, y), f"period {k}, quantity {i}: {x} != {y}"
