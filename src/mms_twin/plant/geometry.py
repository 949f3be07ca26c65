"""Gear-train geometry: the spec of the four-pinion rig and its involute tooth profiles.

The rig (Wang, Ren et al. 2016, §2): four identical pinions, each on its own motor, mesh one
load gear at the centre, at 90° spacing. Teeth are standard full-depth involutes (addendum
1·module, dedendum 1.25·module) at the standard centre distance; the backlash is made by
thinning every tooth by half the total circular backlash at its pitch circle, so the free play
is real clearance between flanks, not a joint limit.

Units: metres, radians (``pressure_angle`` in degrees, as gear tables give it), kg·m², N·m·s/rad,
seconds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
from pydantic import ConfigDict

from mms_twin.interface import N_MOTORS

# Default MuJoCo solimp (dmin, dmax, width, midpoint, power): ours, MuJoCo's defaults; they give
# the stiffness estimate in GearTrainSpec.mesh_stiffness_estimate.
DEFAULT_SOLIMP: tuple[float, float, float, float, float] = (0.9, 0.95, 0.001, 0.5, 2.0)


def involute(angle: float | npt.NDArray[np.float64]) -> float | npt.NDArray[np.float64]:
    """inv(a) = tan(a) - a, the involute function (rad -> rad)."""
    return np.tan(angle) - angle


MAX_TEETH = 400
"""Most teeth on one gear: the model holds one convex collision mesh per tooth."""
MAX_PROFILE_POINTS = 64
"""Most involute points per flank of a collision tooth (collision cost grows with it)."""


@dataclasses.dataclass(frozen=True, slots=True)
class GearTrainSpec:
    """The four-pinion gear train, defaults = the default rig (``models/mms4.xml``).

    Attributes
    ----------
    module : float
        Gear module (pitch diameter per tooth), m; the default rig's is 5 mm.
    load_teeth : int
        Tooth count of the load gear, a multiple of 4 (four pinions 90° apart), at most
        400 (``MAX_TEETH``); gear ratio n = load_teeth / pinion_teeth.
    pinion_teeth : int
        Tooth count of each pinion, fewer than ``load_teeth`` and enough to avoid undercut at
        the pressure angle.
    face_width : float
        Tooth face width, m.
    pressure_angle : float
        Standard pressure angle, degrees.
    circular_backlash : float
        Total circular backlash b at the load pitch circle, m. Load-side free play of one pinion
        is b / R_load (docs/method.md §1: alpha = b / (2 R)).
    motor_inertia : float
        Rotor + pinion inertia about the motor axis, kg·m², motor side (n² times it = the
        load-referred J_i; 0.002 gives 0.05 as in the paper).
    load_inertia : float
        Load gear + load inertia about its axis, kg·m².
    motor_damping : float
        Bearing viscous damping on each motor shaft, N·m·s/rad, motor side.
    load_damping : float
        Bearing viscous damping on the load shaft, N·m·s/rad, load side.
    physics_timestep : float
        MuJoCo timestep, s.
    contact_timeconst_factor : float
        Tooth contact solref time constant in units of ``physics_timestep`` (MuJoCo needs >= 2).
    contact_dampratio : float
        Tooth contact solref damping ratio.
    contact_solimp : tuple of 5 floats
        Tooth contact solimp (dmin, dmax, width m, midpoint, power).
    tooth_friction : float
        Sliding friction coefficient between flanks; 0 gives frictionless condim-1 contacts
        (ours: fewer constraint rows, and flank friction is small in lubricated spur gears).
    contact_margin : float
        Contact detection margin, m.
    rated_motor_torque : float
        Tooth load the contact settings must carry, N·m, motor side: the predicted tooth
        penetration at this torque must stay below 0.02·module.
    n_profile_points : int
        Involute points per flank of each collision tooth (its convex hull is the collision
        shape), spaced for equal chord sag (:meth:`flank_sag`); enough points keep the sag below
        the mesh deflection at rated torque, so the load-deflection law is linear (what 12 and
        24 points gave, and why the load keeps as many: docs/plant.md, "Contact settings, and
        why" and "Speed levers"). Collision cost grows with it; at most 64
        (``MAX_PROFILE_POINTS``).
    collision_root_clearance : float
        The collision teeth stop this far (m) below the lowest point the mating tip can reach
        (:meth:`active_profile_radius`); the root below it, which no mating tooth touches without
        a skipped tooth, is left out of the collision shape (smaller, cheaper to collide:
        docs/plant.md, "Speed levers").
    """

    __pydantic_config__ = ConfigDict(extra="forbid")

    module: float = 0.005
    load_teeth: int = 100
    pinion_teeth: int = 20
    face_width: float = 0.02
    pressure_angle: float = 20.0
    circular_backlash: float = 0.5e-3
    motor_inertia: float = 0.002
    load_inertia: float = 1.0
    motor_damping: float = 1e-4
    load_damping: float = 2.5e-3
    physics_timestep: float = 0.5e-3
    contact_timeconst_factor: float = 2.0
    contact_dampratio: float = 1.0
    contact_solimp: tuple[float, float, float, float, float] = DEFAULT_SOLIMP
    tooth_friction: float = 0.0
    contact_margin: float = 0.0
    rated_motor_torque: float = 5.0
    n_profile_points: int = 24
    collision_root_clearance: float = 0.5e-3

    def __post_init__(self) -> None:
        _positive = (
            "module", "face_width", "motor_inertia", "load_inertia", "physics_timestep",
            "contact_dampratio", "rated_motor_torque",
        )  # fmt: skip
        for name in _positive:
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"geometry.{name} must be > 0, got {value}")
        for name in ("motor_damping", "load_damping", "tooth_friction", "contact_margin",
                     "collision_root_clearance"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"geometry.{name} must be >= 0, got {value}")
        if not self.circular_backlash >= 0:
            raise ValueError(
                f"geometry.circular_backlash must be >= 0, got {self.circular_backlash}"
            )
        if not 14.5 <= self.pressure_angle <= 30.0:
            raise ValueError(
                f"geometry.pressure_angle must be in [14.5, 30] deg, got {self.pressure_angle}"
            )
        if not 3 <= self.n_profile_points <= MAX_PROFILE_POINTS:
            raise ValueError(
                f"geometry.n_profile_points must be in [3, {MAX_PROFILE_POINTS}], got {self.n_profile_points}"
            )
        for name in ("load_teeth", "pinion_teeth"):
            value = getattr(self, name)
            if not 1 <= value <= MAX_TEETH:
                # bounds the model's size (one convex mesh per tooth) before anything else is judged
                raise ValueError(f"geometry.{name} must be in [1, {MAX_TEETH}], got {value}")
        if len(self.contact_solimp) != 5 or not 0 < self.contact_solimp[0] <= self.contact_solimp[1] < 1:
            raise ValueError(
                "geometry.contact_solimp must be 5 numbers with 0 < dmin <= dmax < 1, "
                f"got {self.contact_solimp}"
            )
        if self.load_teeth % N_MOTORS != 0:
            # Four pinions 90° apart sit mid-gap together only if 90° is a whole number of pitches.
            raise ValueError(
                f"geometry.load_teeth must be a multiple of {N_MOTORS}, got {self.load_teeth}"
            )
        if self.load_teeth <= self.pinion_teeth:
            raise ValueError(
                f"geometry.load_teeth must be > pinion_teeth ({self.pinion_teeth}), "
                f"got {self.load_teeth}"
            )
        # Undercut: a rack-generated pinion with addendum 1*m is undercut below 2/sin^2(phi).
        phi = math.radians(self.pressure_angle)
        min_teeth = math.ceil(2.0 / math.sin(phi) ** 2 - 1e-9)
        if self.pinion_teeth < min_teeth:
            raise ValueError(
                f"geometry.pinion_teeth must be >= {min_teeth} (no undercut at pressure_angle "
                f"{self.pressure_angle} deg), got {self.pinion_teeth}"
            )
        # Interference: the load tips must end contact before the pinion's base tangent point
        # (Shigley §13-7: r_a,gear <= sqrt(r_b,gear^2 + (a sin phi)^2)).
        a = self.centre_distance
        limit = math.hypot(self.base_radius("load"), a * math.sin(phi))
        if self.tip_radius("load") > limit + 1e-12:
            raise ValueError(
                f"geometry.pinion_teeth must be large enough that the load gear tips clear the "
                f"pinion base circle (involute interference), got {self.pinion_teeth} with "
                f"load_teeth {self.load_teeth} at pressure_angle {self.pressure_angle} deg"
            )
        # Pinions must not touch each other (adjacent ones are a*sqrt(2) apart).
        if 2.0 * self.tip_radius("pinion") >= math.sqrt(2.0) * a:
            raise ValueError(
                f"geometry.pinion_teeth must keep adjacent pinions apart, got {self.pinion_teeth}"
            )
        if self.contact_ratio() < 1.1:
            raise ValueError(
                f"geometry.pinion_teeth must give a contact ratio >= 1.1, got {self.pinion_teeth} "
                f"(contact ratio {self.contact_ratio():.3f})"
            )
        tooth = math.pi * self.module / 2.0
        if self.circular_backlash >= tooth:
            raise ValueError(
                f"geometry.circular_backlash must be < the tooth thickness pi*module/2 = "
                f"{tooth:.6g} m, got {self.circular_backlash}"
            )
        for side in ("load", "pinion"):
            land = 2.0 * self.tip_radius(side) * self.half_thickness_angle(side, self.tip_radius(side))
            if land < 0.2 * self.module:
                raise ValueError(
                    f"geometry.circular_backlash must leave a {side} tip land >= 0.2*module "
                    f"= {0.2 * self.module:.6g} m, got {self.circular_backlash} "
                    f"(tip land {land:.6g} m)"
                )
        if self.contact_timeconst_factor < 2.0:
            raise ValueError(
                "geometry.contact_timeconst_factor must be >= 2 (MuJoCo clamps the contact time "
                f"constant to 2*timestep), got {self.contact_timeconst_factor}"
            )
        # Tooth penetration along the line of action at rated torque (load base radius times the
        # load-side deflection); beyond ~2 % of the module the soft contact no longer models a
        # steel mesh and fast reversals start to skip teeth (ours).
        deflection = self.rated_motor_torque * self.gear_ratio / self.mesh_stiffness_estimate
        penetration = deflection * self.base_radius("load")
        if penetration > 0.02 * self.module:
            raise ValueError(
                f"geometry.physics_timestep must be small enough that the tooth contact "
                f"(timeconst {self.contact_timeconst_factor:g}*timestep) penetrates < 0.02*module "
                f"= {0.02 * self.module:.3g} m at rated_motor_torque, got {self.physics_timestep} "
                f"(penetration {penetration:.3g} m)"
            )

    # ------------------------------------------------------------------ derived quantities
    @property
    def gear_ratio(self) -> float:
        """n = load_teeth / pinion_teeth, pinion turns per load turn."""
        return self.load_teeth / self.pinion_teeth

    @property
    def load_pitch_radius(self) -> float:
        """R_load = module * load_teeth / 2, m."""
        return self.pitch_radius("load")

    @property
    def pinion_pitch_radius(self) -> float:
        """R_pinion = module * pinion_teeth / 2, m."""
        return self.pitch_radius("pinion")

    @property
    def centre_distance(self) -> float:
        """Standard centre distance R_load + R_pinion, m."""
        return self.load_pitch_radius + self.pinion_pitch_radius

    @property
    def backlash_angle(self) -> float:
        """Total load-side free play of one pinion, 2*alpha = b / R_load, rad."""
        return self.circular_backlash / self.load_pitch_radius

    @property
    def backlash_half_width(self) -> float:
        """alpha = b / (2 R_load), rad, load side (docs/method.md §1)."""
        return 0.5 * self.backlash_angle

    @property
    def contact_timeconst(self) -> float:
        """Tooth contact solref time constant, s."""
        return self.contact_timeconst_factor * self.physics_timestep

    @property
    def load_referred_motor_inertia(self) -> float:
        """J_i = n² J_rotor, kg·m² (docs/method.md §1 units)."""
        return self.gear_ratio**2 * self.motor_inertia

    @property
    def mesh_stiffness_estimate(self) -> float:
        """Predicted static mesh stiffness of MuJoCo's soft contact, N·m/rad, load-referred.

        Ours, from MuJoCo's constraint model: with impedance d, the constrained acceleration is
        a = (1-d)·a0 + d·a_ref, a_ref = -k_ref·r, k_ref = 1/(dmax²·tc²·zeta²). At rest under an
        applied generalised force F on effective inertia J (a0 = F/J, a = 0) the deflection is
        r = (1-d)/d · F/(J k_ref), so K = J·k_ref·d/(1-d), with J the reduced inertia of one
        mesh J_i·J_m/(J_i+J_m) and d = dmin (deflections << solimp width). Identification
        measures the real value; this only screens settings.
        """
        dmin, dmax = self.contact_solimp[0], self.contact_solimp[1]
        k_ref = 1.0 / (dmax**2 * self.contact_timeconst**2 * self.contact_dampratio**2)
        j_i, j_m = self.load_referred_motor_inertia, self.load_inertia
        return j_i * j_m / (j_i + j_m) * k_ref * dmin / (1.0 - dmin)

    # ------------------------------------------------------------------ per-gear geometry
    def teeth(self, side: str) -> int:
        """Tooth count of ``side`` ("load" or "pinion")."""
        if side == "load":
            return self.load_teeth
        if side == "pinion":
            return self.pinion_teeth
        raise ValueError(f"side must be 'load' or 'pinion', got {side!r}")

    def pitch_radius(self, side: str) -> float:
        """R = m N / 2, m."""
        return 0.5 * self.module * self.teeth(side)

    def base_radius(self, side: str) -> float:
        """R_b = R cos(phi), m."""
        return self.pitch_radius(side) * math.cos(math.radians(self.pressure_angle))

    def tip_radius(self, side: str) -> float:
        """Addendum radius R + m, m (full-depth teeth)."""
        return self.pitch_radius(side) + self.module

    def root_radius(self, side: str) -> float:
        """Dedendum radius R - 1.25 m, m."""
        return self.pitch_radius(side) - 1.25 * self.module

    def pitch_thickness(self, side: str) -> float:
        """Circular tooth thickness at the pitch circle, m: pi m / 2 - b / 2 (backlash split
        evenly between the gears, ours)."""
        return 0.5 * math.pi * self.module - 0.5 * self.circular_backlash

    def half_thickness_angle(self, side: str, radius: float | npt.NDArray[np.float64]):
        """Angular half-thickness psi(r) of a tooth at radius r >= R_b, rad.

        psi(r) = s / (2 R) + inv(phi) - inv(phi_r), cos(phi_r) = R_b / r (standard involute
        tooth thickness relation, e.g. Shigley §13-5).
        """
        phi = math.radians(self.pressure_angle)
        r_b = self.base_radius(side)
        phi_r = np.arccos(np.clip(r_b / np.asarray(radius, dtype=float), -1.0, 1.0))
        out = self.pitch_thickness(side) / (2.0 * self.pitch_radius(side)) + involute(phi) - involute(phi_r)
        return float(out) if np.ndim(out) == 0 else out

    def flank_start_radius(self, side: str) -> float:
        """Lowest radius of the involute flank: max(base, root), m."""
        return max(self.base_radius(side), self.root_radius(side))

    def tooth_profile(self, side: str, n_points: int | None = None) -> npt.NDArray[np.float64]:
        """Outline of one tooth centred on +x in its gear's frame, shape (P, 2), m.

        Counter-clockwise: the lower-angle flank from the root up to the tip, then the upper
        flank back down; ``n_points`` involute points per flank, plus a radial foot from the
        root circle to the base circle where the base circle lies above the root (the usual
        form of a 20-tooth pinion). The outline is convex, so its convex hull (MuJoCo's
        collision shape) is the tooth itself. With the interference check passed, mating tips
        never reach the radial foot.
        """
        n = self.n_profile_points if n_points is None else n_points
        radii = self._flank_radii(side, n)
        psi = np.asarray(self.half_thickness_angle(side, radii))
        if self.base_radius(side) > self.root_radius(side):
            radii = np.concatenate([[self.root_radius(side)], radii])
            psi = np.concatenate([[psi[0]], psi])
        lower = np.column_stack([radii * np.cos(-psi), radii * np.sin(-psi)])
        upper = np.column_stack([radii * np.cos(psi), radii * np.sin(psi)])[::-1]
        return np.vstack([lower, upper])

    def active_profile_radius(self, side: str) -> float:
        """Lowest radius of ``side``'s flank that the mating tooth's tip reaches, m.

        Where the mating tip circle crosses the line of action (Shigley §13-7): the contact point
        lies s = a·sin(phi) - sqrt(R_a,other² - R_b,other²) from this gear's base tangent point,
        so r = sqrt(R_b² + s²). Below it the flank never carries load at the standard centre
        distance.
        """
        other = "pinion" if side == "load" else "load"
        phi = math.radians(self.pressure_angle)
        reach = math.sqrt(self.tip_radius(other) ** 2 - self.base_radius(other) ** 2)
        s = self.centre_distance * math.sin(phi) - reach
        return math.hypot(self.base_radius(side), max(s, 0.0))

    def collision_start_radius(self, side: str) -> float:
        """Lowest radius of the collision tooth, m: ``collision_root_clearance`` below
        :meth:`active_profile_radius`, but not below the flank start (max(base, root))."""
        return max(
            self.flank_start_radius(side),
            self.active_profile_radius(side) - self.collision_root_clearance,
        )

    def collision_profile(self, side: str) -> npt.NDArray[np.float64]:
        """Outline of ``side``'s collision tooth, shape (P, 2), m, in the frame of
        :meth:`tooth_profile`: the flanks from :meth:`collision_start_radius` to the tip with
        ``n_profile_points`` points each, closed by a straight chord at the bottom (convex: a
        subset of the tooth)."""
        radii = self._flank_radii(side, self.n_profile_points, self.collision_start_radius(side))
        psi = np.asarray(self.half_thickness_angle(side, radii))
        lower = np.column_stack([radii * np.cos(-psi), radii * np.sin(-psi)])
        upper = np.column_stack([radii * np.cos(psi), radii * np.sin(psi)])[::-1]
        return np.vstack([lower, upper])

    def _flank_radii(self, side: str, n: int, start: float | None = None) -> npt.NDArray[np.float64]:
        """``n`` flank radii from ``start`` (default the flank start) to the tip, spaced for
        equal chord sag, m.

        Ours: with roll angle eps (rho = r_b·eps the involute's radius of curvature), a chord
        over d_eps sags by ~ r_b·eps·d_eps²/8, so points uniform in eps^(3/2) make every chord
        sag alike; uniform radii would put the largest errors mid-flank, where contact is.
        """
        r_b = self.base_radius(side)
        r0 = self.flank_start_radius(side) if start is None else start
        r1 = self.tip_radius(side)
        eps0 = math.sqrt(max(r0**2 - r_b**2, 0.0)) / r_b
        eps1 = math.sqrt(r1**2 - r_b**2) / r_b
        eps = np.linspace(eps0**1.5, eps1**1.5, n) ** (2.0 / 3.0)
        radii = r_b * np.sqrt(1.0 + eps**2)
        radii[0], radii[-1] = r0, r1
        return radii

    def _flank_xy(self, side: str, radii: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        psi = np.asarray(self.half_thickness_angle(side, radii))
        return np.column_stack([radii * np.cos(psi), radii * np.sin(psi)])

    def flank_sag(self, side: str, n_points: int | None = None) -> float:
        """Largest deviation of the polygonal flank from the true involute, m (measured)."""
        n = self.n_profile_points if n_points is None else n_points
        coarse = self._flank_radii(side, n)
        fine = np.linspace(coarse[0], coarse[-1], 40 * n)
        c, f = self._flank_xy(side, coarse), self._flank_xy(side, fine)
        worst = 0.0
        for a, b in zip(c[:-1], c[1:], strict=True):
            seg = b - a
            length = float(np.hypot(*seg))
            t = ((f - a) @ seg) / length**2
            inside = (t >= 0) & (t <= 1)
            if inside.any():
                d = np.abs((f[inside] - a) @ np.array([-seg[1], seg[0]])) / length
                worst = max(worst, float(d.max()))
        return worst

    def tooth_angles(self, side: str, pinion_index: int = 0) -> npt.NDArray[np.float64]:
        """Angles of the tooth centre lines at zero joint angles, rad, in the gear's own frame.

        Assembly (ours): pinion i sits at azimuth psi_i = i·90° around the load. The load has a
        *space* centred on each psi_i (its teeth at (k + 1/2)·2pi/N_load) and pinion i a *tooth*
        pointing at the load centre (azimuth psi_i + pi), so at zero joint angles every pinion
        tooth is in the middle of its load gap: z_i = 0 is mid-gap.
        """
        n = self.teeth(side)
        k = np.arange(n)
        if side == "load":
            return (k + 0.5) * 2.0 * math.pi / n
        return self.pinion_azimuth(pinion_index) + math.pi + k * 2.0 * math.pi / n

    @staticmethod
    def pinion_azimuth(pinion_index: int) -> float:
        """Azimuth of pinion ``pinion_index`` (0..3) around the load centre, rad."""
        return 0.5 * math.pi * pinion_index

    def contact_ratio(self) -> float:
        """Transverse contact ratio (length of action / base pitch), Shigley eq. 13-8."""
        phi = math.radians(self.pressure_angle)
        length = (
            math.sqrt(self.tip_radius("load") ** 2 - self.base_radius("load") ** 2)
            + math.sqrt(self.tip_radius("pinion") ** 2 - self.base_radius("pinion") ** 2)
            - self.centre_distance * math.sin(phi)
        )
        return length / (math.pi * self.module * math.cos(phi))
