"""What ``mms-twin model check|export`` and ``mms-twin bench`` call: fast checks of the model.

Kept apart from the generator so the CLI stays thin and these stay testable.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import mujoco
import numpy as np

from mms_twin.interface import LOAD_NAME, MOTOR_NAMES, N_MOTORS
from mms_twin.plant.geometry import GearTrainSpec
from mms_twin.plant.mjcf import DEFAULT_MODEL_PATH, build_model, install_collision_hooks, proxy_reason, to_xml


def export(path: str | Path | None = None, geometry: GearTrainSpec | None = None) -> Path:
    """Write the generator's MJCF (default rig, default ``models/mms4.xml``); returns the path."""
    target = DEFAULT_MODEL_PATH if path is None else Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(to_xml(GearTrainSpec() if geometry is None else geometry))
    return target


def render(
    path: str | Path,
    geometry: GearTrainSpec | None = None,
    *,
    width: int = 640,
    height: int = 480,
) -> Path:
    """Render the gear train at rest to a PNG file, framed to the whole train, labelled.

    The camera looks at the model's centre from above at an angle, at a distance fitted to its
    extent (so no pinion is cropped); the load gear and each motor's pinion are labelled at the
    projection of their body origins. Needs an OpenGL context: a display, or ``MUJOCO_GL=egl``/
    ``osmesa`` set before MuJoCo is imported (``mms-twin model render`` sets ``egl`` when there is
    no display). Raises RuntimeError saying so when none can be made.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    g = GearTrainSpec() if geometry is None else geometry
    model = build_model(g)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as err:  # MuJoCo raises FatalError or a GL library error
        raise RuntimeError(
            f"no OpenGL context for rendering ({err}); set MUJOCO_GL=egl or osmesa, or run with a display"
        ) from None
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    bodies = {name: int(model.jnt_bodyid[model.joint(name).id]) for name in (LOAD_NAME, *MOTOR_NAMES)}
    points = np.array([data.xpos[b] for b in bodies.values()])
    centre = points.mean(axis=0)
    reach = float(np.max(np.linalg.norm(points - centre, axis=1))) + g.pinion_pitch_radius + g.module
    camera.lookat[:] = centre
    camera.elevation, camera.azimuth = -60.0, 90.0
    fovy = math.radians(float(model.vis.global_.fovy))
    aspect = min(1.0, width / height)
    camera.distance = 1.3 * reach / (math.tan(fovy / 2) * aspect)
    with renderer:
        renderer.update_scene(data, camera=camera)
        image = renderer.render()
        cam = renderer.scene.camera[0]
        pos, fwd, up = np.array(cam.pos), np.array(cam.forward), np.array(cam.up)
    right = np.cross(fwd, up)
    tan_half = math.tan(fovy / 2)

    def pixel(x: np.ndarray) -> tuple[float, float]:
        """Pinhole projection with MuJoCo's vertical field of view (pixels, origin top left)."""
        d = x - pos
        depth = float(d @ fwd)
        u = float(d @ right) / depth / (tan_half * width / height)
        v = float(d @ up) / depth / tan_half
        return (u + 1) / 2 * width, (1 - v) / 2 * height

    fig = Figure(figsize=(width / 100, height / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(image)
    ax.set_axis_off()
    labels = {LOAD_NAME: f"load gear ({g.load_teeth} teeth)"}
    labels.update({m: f"{m} ({g.pinion_teeth}-tooth pinion)" for m in MOTOR_NAMES})
    cx, cy = pixel(centre)
    for name, b in bodies.items():
        x, y = pixel(data.xpos[b])
        dx, dy = x - cx, y - cy
        norm = math.hypot(dx, dy)
        # pinion labels outside the train, pointing at their pinion; the load's at its centre
        offset = (0.0, 0.0) if norm < 1 else (28 * dx / norm, -28 * dy / norm)
        ax.annotate(labels[name], (x, y), xytext=offset, textcoords="offset points", ha="center", va="center",
                    arrowprops=None if norm < 1 else dict(arrowstyle="-", color="white", lw=0.6),
                    fontsize=8, color="white", bbox=dict(boxstyle="round,pad=0.2", fc="black", alpha=0.6, lw=0))
    ax.text(0.01, 0.01, f"n = {g.gear_ratio:g}, free play 2α = {g.backlash_angle * 1e3:.3g} mrad (load side)",
            transform=ax.transAxes, fontsize=8, color="white", va="bottom")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, format="png")
    return target


def check(geometry: GearTrainSpec | None = None, *, seconds: float = 0.2) -> str:
    """Build the model, compare the committed file with the generator, drive it ``seconds``.

    The committed file is :data:`~mms_twin.plant.mjcf.DEFAULT_MODEL_PATH` under the working
    directory (checked only for the default rig, and only where it exists: in a checkout).

    Returns a short report; raises RuntimeError naming the problem (stale or missing committed
    file for the default rig, non-finite state, MuJoCo warnings, ratio off by > 0.5 %).
    """
    g = GearTrainSpec() if geometry is None else geometry
    lines = []
    model = build_model(g)
    why = proxy_reason(g)
    kind = "gear proxies, plant/proxy.py" if not why else f"every tooth a geom: {why}"
    lines.append(
        f"model: {model.nbody - 1} bodies, {model.ngeom} geoms ({kind}), timestep {model.opt.timestep * 1e3:g} ms, "
        f"n = {g.gear_ratio:g}, free play 2α = {g.backlash_angle * 1e3:.4g} mrad "
        f"(half-width α = {g.backlash_half_width * 1e3:.4g} mrad, load side)"
    )
    if g == GearTrainSpec():
        if not DEFAULT_MODEL_PATH.exists():
            lines.append(f"committed model: no {DEFAULT_MODEL_PATH} in this directory (not a checkout); generator used")
        else:
            if DEFAULT_MODEL_PATH.read_text() != to_xml(g):
                raise RuntimeError(
                    f"{DEFAULT_MODEL_PATH} differs from the generator output: run `mms-twin model export`"
                )
            mujoco.MjModel.from_xml_path(str(DEFAULT_MODEL_PATH))
            lines.append(f"committed model: {DEFAULT_MODEL_PATH.name} matches the generator and loads")
    data = mujoco.MjData(model)
    load_q = model.jnt_qposadr[model.joint(LOAD_NAME).id]
    motor_q = np.array([model.jnt_qposadr[model.joint(n).id] for n in MOTOR_NAMES])
    act = np.array([model.actuator(n).id for n in MOTOR_NAMES])
    data.ctrl[act] = 0.5
    steps = max(1, round(seconds / g.physics_timestep))
    mujoco.mj_step(model, data, nstep=steps // 4)
    q0 = data.qpos.copy()
    mujoco.mj_step(model, data, nstep=steps - steps // 4)
    if not np.all(np.isfinite(data.qpos)):
        raise RuntimeError("non-finite joint state while driving the model")
    warnings = {mujoco.mjtWarning(i).name: int(w) for i, w in enumerate(data.warning.number) if w}
    if warnings:
        raise RuntimeError(f"MuJoCo warnings while driving the model: {warnings}")
    dq = data.qpos - q0
    ratio = float(np.mean(dq[motor_q]) / dq[load_q])
    if abs(ratio / g.gear_ratio - 1.0) > 5e-3:
        raise RuntimeError(f"transmission ratio {ratio:.5f} differs from {g.gear_ratio:g} by > 0.5 %")
    z = data.qpos[motor_q] / g.gear_ratio - data.qpos[load_q]
    lines.append(
        f"driven {seconds:g} s at 0.5 N·m per motor: ratio {ratio:.5f}, "
        f"z/alpha = {np.array2string(z / g.backlash_half_width, precision=3)}"
    )
    return "\n".join(lines)


def bare_physics_rate(
    geometry: GearTrainSpec | None = None,
    *,
    seconds: float = 2.0,
    torque: float = 2.5,
    model: mujoco.MjModel | None = None,
    hooks: bool = True,
) -> dict[str, float]:
    """Bare ``mj_step`` rate of the twin under reversing drive (no Python per step).

    Four motors, square-wave torque ±``torque`` N·m at 1, 3.3, 8.7 and 20 Hz, applied in 1 ms
    blocks of ``mj_step(nstep=...)`` so the Python overhead is negligible. ``model`` (a compiled
    gear train with the contract's names, e.g. :func:`mms_twin.plant.mjcf.baseline_model`)
    replaces the one built from ``geometry``. With ``hooks`` the tooth-pair pre-test and the
    exact narrow phase are installed first, as a twin installs them (plant/pretest.py,
    plant/narrow.py; a model without their polygons is stepped as MuJoCo steps it); without,
    whatever is installed stays. Returns ``{"steps_per_second", "real_time_factor",
    "physics_timestep", "seconds", "mean_contacts"}``.
    """
    if hooks:
        install_collision_hooks()
    if model is None:
        model = build_model(GearTrainSpec() if geometry is None else geometry)
    dt = float(model.opt.timestep)
    data = mujoco.MjData(model)
    act = np.array([model.actuator(n).id for n in MOTOR_NAMES])
    freqs = np.array([1.0, 3.3, 8.7, 20.0])
    block = max(1, round(1e-3 / dt))
    n_blocks = max(1, round(seconds / (block * dt)))
    contacts = 0
    elapsed = 0.0
    for k in range(n_blocks):
        t = k * block * dt
        data.ctrl[act] = torque * np.sign(np.sin(2 * math.pi * freqs * t + np.arange(N_MOTORS) * 0.7) + 1e-12)
        start = time.perf_counter()
        mujoco.mj_step(model, data, nstep=block)
        elapsed += time.perf_counter() - start
        contacts += data.ncon
    steps = n_blocks * block
    return {
        "steps_per_second": steps / elapsed,
        "real_time_factor": steps * dt / elapsed,
        "physics_timestep": dt,
        "seconds": steps * dt,
        "mean_contacts": contacts / n_blocks,
    }
