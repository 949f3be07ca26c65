"""GearTrainSpec: derived quantities follow from the tooth geometry, bad rigs are refused."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mms_twin.plant.geometry import GearTrainSpec


def test_default_rig_derived_quantities() -> None:
    g = GearTrainSpec()
    assert g.gear_ratio == g.load_teeth / g.pinion_teeth
    assert g.load_pitch_radius == pytest.approx(g.module * g.load_teeth / 2)
    assert g.backlash_angle == pytest.approx(g.circular_backlash / g.load_pitch_radius)
    assert g.backlash_half_width == pytest.approx(g.backlash_angle / 2)
    assert g.load_referred_motor_inertia == pytest.approx(g.gear_ratio**2 * g.motor_inertia)
    assert g.contact_ratio() > 1.2


def test_pitch_thicknesses_leave_the_declared_backlash() -> None:
    # Space + tooth = pitch on each gear; backlash = pitch - (s_load + s_pinion) (both pitch
    # circles share the circular pitch pi*m at the standard centre distance).
    g = GearTrainSpec(circular_backlash=0.8e-3)
    pitch = math.pi * g.module
    assert pitch - g.pitch_thickness("load") - g.pitch_thickness("pinion") == pytest.approx(0.8e-3)
    # The angular half-thickness at the pitch radius is s / (2R).
    r = g.pitch_radius("pinion")
    assert g.half_thickness_angle("pinion", r) == pytest.approx(g.pitch_thickness("pinion") / (2 * r))


def test_tooth_profile_is_convex_and_symmetric() -> None:
    g = GearTrainSpec()
    for side in ("load", "pinion"):
        p = g.tooth_profile(side)
        np.testing.assert_allclose(p[::-1, 1], -p[:, 1], atol=1e-15)
        edges = np.roll(p, -1, axis=0) - p
        cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
        assert np.all(cross >= -1e-15), f"{side} tooth outline is not convex"
        r = np.hypot(p[:, 0], p[:, 1])
        assert r.max() == pytest.approx(g.tip_radius(side))
        assert r.min() == pytest.approx(g.root_radius(side))


def test_finer_profile_follows_the_involute_closer() -> None:
    g = GearTrainSpec()
    assert g.flank_sag("pinion", 24) < g.flank_sag("pinion", 12) / 3 < g.flank_sag("pinion", 6) / 3


def test_load_has_a_space_where_each_pinion_has_a_tooth() -> None:
    g = GearTrainSpec()
    pitch = 2 * math.pi / g.load_teeth
    for i in range(4):
        az = g.pinion_azimuth(i)
        # Nearest load teeth sit half a pitch either side of the pinion's azimuth.
        offsets = np.angle(np.exp(1j * (g.tooth_angles("load") - az)))
        assert np.min(np.abs(offsets)) == pytest.approx(pitch / 2)
        # A pinion tooth points at the load centre.
        pin = np.angle(np.exp(1j * (g.tooth_angles("pinion", i) - (az + math.pi))))
        assert np.min(np.abs(pin)) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"circular_backlash": 0.008}, r"geometry\.circular_backlash must be < the tooth thickness pi\*module/2 = 0\.00785398 m, got 0\.008"),
        ({"circular_backlash": 0.005}, r"geometry\.circular_backlash must leave a pinion tip land >= 0\.2\*module"),
        ({"pinion_teeth": 14}, r"geometry\.pinion_teeth must be >= 18 \(no undercut at pressure_angle 20\.0 deg\), got 14"),
        ({"load_teeth": 98}, r"geometry\.load_teeth must be a multiple of 4, got 98"),
        ({"physics_timestep": 2e-3}, r"geometry\.physics_timestep must be small enough that the tooth contact \(timeconst 2\*timestep\) penetrates < 0\.02\*module"),
        ({"contact_timeconst_factor": 1.5}, r"geometry\.contact_timeconst_factor must be >= 2"),
        ({"motor_inertia": 0.0}, r"geometry\.motor_inertia must be > 0, got 0\.0"),
        ({"load_inertia": -1.0}, r"geometry\.load_inertia must be > 0, got -1\.0"),
        ({"module": 0.0}, r"geometry\.module must be > 0, got 0\.0"),
        ({"load_damping": -0.1}, r"geometry\.load_damping must be >= 0, got -0\.1"),
        ({"contact_solimp": (0.9, 0.95, 0.001)}, r"geometry\.contact_solimp must be 5 numbers"),
    ],
)
def test_bad_geometry_is_refused_naming_the_parameter(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        GearTrainSpec(**changes)


def test_spec_is_frozen_and_rejects_unknown_fields() -> None:
    g = GearTrainSpec()
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.module = 0.01  # type: ignore[misc]
    with pytest.raises(TypeError):
        GearTrainSpec(modulus=0.005)  # type: ignore[call-arg]


def test_collision_tooth_is_the_tooth_above_the_active_profile() -> None:
    g = GearTrainSpec()
    for side in ("load", "pinion"):
        p = g.collision_profile(side)
        r = np.hypot(p[:, 0], p[:, 1])
        start = g.collision_start_radius(side)
        assert r.max() == pytest.approx(g.tip_radius(side))
        assert r.min() == pytest.approx(start)
        # Below the lowest point a mating tip reaches, by the clearance (or down to the base).
        assert start <= g.active_profile_radius(side) - min(
            g.collision_root_clearance, g.active_profile_radius(side) - g.flank_start_radius(side)
        ) + 1e-12
        assert g.root_radius(side) <= start
        # Convex, and inside the full tooth: |angle| <= its half-thickness at every radius.
        edges = np.roll(p, -1, axis=0) - p
        nxt = np.roll(edges, -1, axis=0)
        assert np.all(edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0] >= -1e-15)
        half = np.asarray(g.half_thickness_angle(side, r))
        assert np.all(np.abs(np.arctan2(p[:, 1], p[:, 0])) <= half + 1e-12)


def test_active_profile_radius_is_where_the_mating_tip_meets_the_line_of_action() -> None:
    g = GearTrainSpec()
    phi = math.radians(g.pressure_angle)
    for side, other in (("load", "pinion"), ("pinion", "load")):
        # The point at distance s from this gear's base tangent point along the line of action
        # is at distance (a sin phi - s) from the other's: there the other's radius is its tip.
        s = math.sqrt(g.active_profile_radius(side) ** 2 - g.base_radius(side) ** 2)
        r_other = math.hypot(g.base_radius(other), g.centre_distance * math.sin(phi) - s)
        assert r_other == pytest.approx(g.tip_radius(other))
