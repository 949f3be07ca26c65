"""Identification on the twin: numbers measured by running it, consistent with each other."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from mms_twin.plant import identify as ident
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.identify import (
    DEFAULT_IDENTIFIED_PATH,
    IdentificationReport,
    identify,
    load_identified,
    write_identified,
)


@pytest.fixture(scope="module")
def report() -> IdentificationReport:
    return identify(GearTrainSpec())


def test_ratio_and_free_play_match_the_geometry(report: IdentificationReport) -> None:
    g = GearTrainSpec()
    assert report.lumped.gear_ratio == pytest.approx(g.gear_ratio, rel=5e-3)
    for play in report.free_play:
        assert play == pytest.approx(g.backlash_angle, rel=0.2)
    # Assembled mid-gap: each measured gap is centred on z = 0.
    assert np.max(np.abs(report.free_play_centre)) < 1e-3 * g.backlash_half_width
    assert report.lumped.backlash_half_width == pytest.approx(np.mean(report.free_play) / 2)


def test_free_play_follows_the_declared_backlash() -> None:
    wide = GearTrainSpec(circular_backlash=1.0e-3)
    rig = ident._Rig(wide)
    play = ident._touch_angle(rig, 2, +1.0) + ident._touch_angle(rig, 2, -1.0)
    assert play == pytest.approx(wide.backlash_angle, rel=0.02)


def test_inertias_and_damping_are_the_model_s(report: IdentificationReport) -> None:
    g = GearTrainSpec()
    lp = report.lumped
    assert lp.motor_inertia == pytest.approx(g.gear_ratio**2 * g.motor_inertia, rel=1e-3)
    assert lp.load_inertia == pytest.approx(g.load_inertia, rel=1e-9)
    assert report.bearing_motor_damping == pytest.approx(lp.gear_ratio**2 * g.motor_damping, rel=1e-2)
    assert lp.motor_damping == pytest.approx(
        report.bearing_motor_damping + report.mesh_loss_damping / 4, rel=1e-12
    )
    # The coast-down of the whole train (meshes nearly unloaded) sees the bearings' sum.
    bearings = lp.load_damping + 4 * report.bearing_motor_damping
    assert report.coastdown_damping == pytest.approx(bearings, rel=0.2)


def test_loaded_meshes_lose_momentum_the_bearings_do_not(report: IdentificationReport) -> None:
    """Driven, the twin loses several times the coast-down's excess over the bearings, at
    every constant speed, and its viscous equivalent is of the order of L/w there."""
    lp = report.lumped
    bearings = lp.load_damping + 4 * report.bearing_motor_damping
    coast_excess = report.coastdown_damping - bearings
    assert report.mesh_loss_damping > 3 * max(coast_excess, 0.0)
    per_speed = np.array(report.steady_loss_torque) / np.array(report.steady_loss_speed)
    assert np.all(per_speed > 0)
    assert per_speed.min() / 3 < report.mesh_loss_damping < 3 * per_speed.max()


def test_mesh_loss_is_per_loaded_mesh(report: IdentificationReport) -> None:
    """One mesh alone, at the same mesh torque and speed, loses a quarter of what four lose:
    the loss belongs to each mesh, hence to the per-pinion term b_i (module notes)."""
    g = GearTrainSpec()
    touch = [ident._touch_angle(ident._Rig(g), 0, +1.0)]
    speed = report.steady_loss_speed[0]
    one = ident._steady_loss(
        g, ratio=report.lumped.gear_ratio, touch=touch, speed=speed, seconds=ident.STEADY_SECONDS,
        torque=report.steady_loss_mesh_torque / report.lumped.gear_ratio, single_mesh=True,
    )  # fmt: skip
    assert one == pytest.approx(report.steady_loss_torque[0] / 4, rel=0.15)


def test_mesh_loss_balance_removes_the_bearings_exactly(report: IdentificationReport) -> None:
    """Ten times the motor bearing damping (4·n²·Δd = 0.09 N·m·s/rad, ten times b_x) moves b_x
    by a few per cent (measured ~6 %, the train running a little differently), not by the
    added damping: the momentum balance books the bearings exactly, so what is left is the
    meshes' own loss."""
    g = GearTrainSpec()
    heavy = GearTrainSpec(motor_damping=10 * g.motor_damping)
    again = ident._reversing_loss_damping(heavy, ratio=report.lumped.gear_ratio, amplitude=2.5)
    added = 4 * g.gear_ratio**2 * (heavy.motor_damping - g.motor_damping)
    assert added > 5 * report.mesh_loss_damping
    assert again == pytest.approx(report.mesh_loss_damping, rel=0.15)


def test_stiffness_predicts_the_static_deflection_at_another_torque(report) -> None:
    """k from the fit at 20/50/80 % of the limit predicts the deflection at 40 % within 10 %."""
    g = GearTrainSpec()
    k = report.lumped.mesh_stiffness
    assert k > 0 and report.lumped.mesh_damping > 0
    assert abs(report.stiffness_offset) < 0.01 * g.backlash_half_width
    rig = ident._Rig(g, single_mesh=True)
    touch = ident._touch_angle(ident._Rig(g), 0, +1.0)
    torque, deflection = ident._static_point(rig, touch, 2.0)
    assert torque == pytest.approx(g.gear_ratio * 2.0 * g.load_inertia
                                   / (g.load_inertia + g.load_referred_motor_inertia), rel=0.02)  # fmt: skip
    assert deflection == pytest.approx(torque / k + report.stiffness_offset, rel=0.1)
    # The mesh is far stiffer than the backlash is wide: full drive deflects < 5 % of alpha.
    assert 4 * 5.0 * g.gear_ratio / (4 * k) < 0.05 * g.backlash_half_width


def test_damping_fit_describes_the_transient(report: IdentificationReport) -> None:
    assert report.damping_fit_rms < 0.25 * report.damping_fit_peak


def test_report_round_trips_through_json(tmp_path, report) -> None:
    path = write_identified(report, tmp_path / "id.json")
    again = load_identified(path)
    assert again == report
    assert again.geometry_spec() == GearTrainSpec()
    data = json.loads(path.read_text())
    data["surprise"] = 1
    with pytest.raises(ValueError, match=r"unknown keys \['surprise'\]"):
        IdentificationReport.from_dict(data)
    with pytest.raises(FileNotFoundError, match="mms-twin model identify"):
        load_identified(tmp_path / "missing.json")


# The committed file is current to 1e-6 under the MuJoCo it was identified with (the lock's).
# Another MuJoCo release may move the contact solve a little (4.1.0 -> 4.2.0: mesh stiffness
# and damping 0.13-0.16 %, the rest < 0.03 %); the design model must stay within 1 % of the
# twin it describes, or the file must be identified again on that release.
OTHER_MUJOCO_REL = 1e-2


def test_committed_identification_is_current(report: IdentificationReport) -> None:
    import mujoco

    committed = load_identified(DEFAULT_IDENTIFIED_PATH)
    assert committed.geometry_spec() == GearTrainSpec()
    same = committed.mujoco_version == mujoco.__version__
    rel = 1e-6 if same else OTHER_MUJOCO_REL
    fresh = dataclasses.asdict(report.lumped)
    for name, value in dataclasses.asdict(committed.lumped).items():
        assert value == pytest.approx(fresh[name], rel=rel), (
            f"src/mms_twin/data/mms4.identified.json is stale in {name}"
            + ("" if same else f" (identified with MuJoCo {committed.mujoco_version}, running {mujoco.__version__})")
            + ": run `mms-twin model identify --write`"
        )


def test_bad_torque_limit_refused() -> None:
    with pytest.raises(ValueError, match=r"identify\.torque_limit must be > 0, got 0"):
        identify(GearTrainSpec(), torque_limit=0)
