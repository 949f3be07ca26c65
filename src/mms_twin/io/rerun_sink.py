"""Rerun logging of a run: buffered trace columns, the gear train in 3D, and a blueprint.

Performance rule (docs/contracts.md): never one ``rr.log`` per tick. The loop buffers ticks in a
:class:`~mms_twin.io.trace.TraceBuffer` and hands a block of rows to :meth:`RerunSink.send_chunk`,
which sends each entity's block with one ``send_columns`` call. ``rr.log`` is used only for
static data (series styles, meshes, view coordinates).

Entities (timeline ``sim_time``, a duration in s)::

    load/angle         load angle, reference, reference ± envelope                   rad
    error              e, +envelope, -envelope                                       rad
    torque/motor{i}    applied torque, its bias part                           N·m, motor side
    backlash           z_1..z_4, +alpha, -alpha                                 rad, load side
    ctrl/<name>        each controller signal (``ctrl.<name>`` columns)
    state/...          velocities, motor angles, mesh torques, penetration
    world/<joint>      static Mesh3D of the joint's body (its visual geoms merged) + Transform3D
                       at display rate, for joints ``load``, ``motor1``..``motor4``

A run ends with :meth:`RerunSink.close`; until then the file is ``.<name>.partial`` next to the
target, so an interrupted run never leaves a ``recording.rrd`` that looks whole.
"""

from __future__ import annotations

import os
import re
import socket
import time
import urllib.parse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from mms_twin.interface import LOAD_NAME, MOTOR_NAMES, N_MOTORS
from mms_twin.io.trace import CTRL_PREFIX, motor_columns

if TYPE_CHECKING:
    import mujoco

__all__ = ["JOINT_NAMES", "TIMELINE", "RerunSink", "body_meshes", "check_viewer_url", "wesn_signal_columns"]

CONNECT_TIMEOUT = 1.5
"""s, how long the sink tries to reach a ``connect_url`` viewer, or waits for a spawned one to
come up, before giving it up (the run goes on; the file sink is unaffected)."""
FLUSH_TIMEOUT = 2.0
"""s, how long :meth:`RerunSink.close` waits for a live viewer to take the data."""

_VIEWER_SCHEMES = ("rerun", "rerun+http", "rerun+https")


def check_viewer_url(url: str) -> str:
    """``''`` if ``url`` is a Rerun viewer address (``rerun+http://host:port/proxy``), else the
    one-line reason it is not."""
    parsed = urllib.parse.urlsplit(url)
    if parsed.scheme not in _VIEWER_SCHEMES or not parsed.hostname:
        return (f"expected a Rerun viewer address like rerun+http://127.0.0.1:9876/proxy "
                f"(scheme {', '.join(_VIEWER_SCHEMES)}), got {url!r}")
    try:
        parsed.port
    except ValueError:
        return f"invalid port in {url!r}"
    return ""


def _unreachable(url: str, timeout: float) -> str:
    """``''`` if a TCP connection to the viewer at ``url`` opens within ``timeout`` s, else why not."""
    parsed = urllib.parse.urlsplit(url)
    port = parsed.port or (443 if parsed.scheme == "rerun+https" else 9876)
    try:
        with socket.create_connection((parsed.hostname, port), timeout=timeout):
            return ""
    except OSError as err:
        return f"viewer {url} unreachable ({err.strerror or err})"

TIMELINE = "sim_time"
"""Name of the Rerun timeline (a duration, s of simulated time)."""

JOINT_NAMES: tuple[str, ...] = (LOAD_NAME, *MOTOR_NAMES)
"""Hinge joints posed in the 3D view (docs/contracts.md); each one's body is drawn."""

# Motor colours shared by every per-motor plot and the 3D pinions (tab10-like, RGB).
MOTOR_COLORS: tuple[tuple[int, int, int], ...] = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
MOTOR_COLOR_NAMES = ("blue", "orange", "green", "red")
LOAD_COLOR = (150, 150, 160)  # the load gear in 3D when the model keeps MuJoCo's default grey
# Plot colours are chosen for the viewer's dark background (a black reference was invisible).
LOAD_ANGLE_COLOR = (255, 190, 60)
REFERENCE_COLOR = (235, 235, 235)
ERROR_COLOR = (240, 80, 80)
ENVELOPE_COLOR = (150, 150, 150)
ALPHA_COLOR = (150, 150, 150)
WESN_COLORS: tuple[tuple[int, int, int], ...] = ((190, 120, 255), (90, 200, 220), (240, 130, 190), (200, 200, 90))

ERROR_AXIS_ALPHAS = 3.0
"""The error view spans ±3·alpha: the spec scale (error within alpha), so the steady error and
the settled envelope are readable; the initial envelope (rho0, tens of alpha) is cut off."""
BACKLASH_AXIS_ALPHAS = 1.5
"""The backlash view spans ±1.5·alpha: z_i rests on ±alpha and mesh compliance adds a little."""


def _pale(color: tuple[int, int, int]) -> tuple[int, int, int]:
    """Half way to white: a motor's bias line, told apart from its torque on a dark background."""
    return tuple((c + 255) // 2 for c in color)  # type: ignore[return-value]


def wesn_signal_columns(columns: Sequence[str]) -> tuple[str, ...]:
    """Controller signal columns shown in the WESN view: ``ctrl.*`` containing 'wesn' or 'norm'."""
    return tuple(
        c for c in columns if c.startswith(CTRL_PREFIX) and ("wesn" in c.lower() or "norm" in c.lower())
    )


def _entity_part(name: str) -> str:
    """A controller signal name as one entity-path part (Rerun splits paths on '/')."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", name)


# -- MuJoCo geometry → Mesh3D -------------------------------------------------------------------

_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
    dtype=np.uint32,
)  # fmt: skip


def _box(half: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]:
    sx, sy, sz = half
    verts = np.array(
        [[-sx, -sy, -sz], [sx, -sy, -sz], [sx, sy, -sz], [-sx, sy, -sz],
         [-sx, -sy, sz], [sx, -sy, sz], [sx, sy, sz], [-sx, sy, sz]]
    )  # fmt: skip
    return verts, _BOX_FACES


def _cylinder(radius: float, half_height: float, segments: int = 48) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]:
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    bottom = np.column_stack([ring, np.full(segments, -half_height)])
    top = np.column_stack([ring, np.full(segments, half_height)])
    verts = np.vstack([bottom, top, [[0, 0, -half_height], [0, 0, half_height]]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    cb, ct = 2 * segments, 2 * segments + 1
    faces = np.vstack([
        np.column_stack([k, k1, k1 + segments]),
        np.column_stack([k, k1 + segments, k + segments]),
        np.column_stack([np.full(segments, cb), k1, k]),
        np.column_stack([np.full(segments, ct), k + segments, k1 + segments]),
    ]).astype(np.uint32)  # fmt: skip
    return verts, faces


def _quat_to_matrix(q: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotation matrix of a unit quaternion (w, x, y, z), MuJoCo's convention."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def body_meshes(
    model: mujoco.MjModel, body_names: Sequence[str], *, max_group: int = 2
) -> dict[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32], npt.NDArray[np.uint8]]]:
    """Merge each body's visible geoms into one triangle mesh in the body frame.

    Parameters
    ----------
    model : mujoco.MjModel
    body_names : sequence of str
        Bodies to export (each must exist).
    max_group : int, optional
        Geoms with ``geom_group <= max_group`` are exported (MuJoCo's viewer shows 0..2).

    Returns
    -------
    dict name -> (vertices (V, 3) m, triangles (F, 3) uint32, vertex colours (V, 4) uint8)
        Mesh, box and cylinder geoms are exported; other primitives are skipped. A body
        without exportable geoms is left out.
    """
    import mujoco

    out = {}
    for body in body_names:
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if body_id < 0:
            raise ValueError(f"rerun.model has no body named {body!r}")
        verts_all, faces_all, colors_all = [], [], []
        offset = 0
        for g in np.flatnonzero(model.geom_bodyid == body_id):
            if model.geom_group[g] > max_group:
                continue
            gtype = model.geom_type[g]
            if gtype == mujoco.mjtGeom.mjGEOM_MESH:
                m = model.geom_dataid[g]
                va, vn = model.mesh_vertadr[m], model.mesh_vertnum[m]
                fa, fn = model.mesh_faceadr[m], model.mesh_facenum[m]
                verts = np.asarray(model.mesh_vert[va : va + vn], dtype=np.float64)
                faces = np.asarray(model.mesh_face[fa : fa + fn], dtype=np.uint32)
            elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
                verts, faces = _box(model.geom_size[g])
            elif gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
                verts, faces = _cylinder(model.geom_size[g][0], model.geom_size[g][1])
            else:
                continue
            # Geom frame -> body frame (MuJoCo already folds the mesh offset into geom_pos/quat).
            verts = verts @ _quat_to_matrix(model.geom_quat[g]).T + model.geom_pos[g]
            # A geom with a material is drawn in the material's colour (as MuJoCo's viewer does).
            mat = model.geom_matid[g]
            rgba_f = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
            rgba = np.clip(np.asarray(rgba_f) * 255.0, 0, 255).astype(np.uint8)
            verts_all.append(verts)
            faces_all.append(faces + offset)
            colors_all.append(np.broadcast_to(rgba, (len(verts), 4)))
            offset += len(verts)
        if verts_all:
            out[body] = (np.vstack(verts_all), np.vstack(faces_all), np.vstack(colors_all))
    return out


class _Tee:
    """Two recording streams fed as one (the run's main stream and the web viewer's)."""

    def __init__(self, *streams: Any) -> None:
        self._streams = streams

    def log(self, *args: Any, **kwargs: Any) -> None:
        for stream in self._streams:
            stream.log(*args, **kwargs)

    def send_columns(self, *args: Any, **kwargs: Any) -> None:
        for stream in self._streams:
            stream.send_columns(*args, **kwargs)

    def send_recording_name(self, *args: Any, **kwargs: Any) -> None:
        for stream in self._streams:
            stream.send_recording_name(*args, **kwargs)

    def send_property(self, *args: Any, **kwargs: Any) -> None:
        for stream in self._streams:
            stream.send_property(*args, **kwargs)

    def flush(self, **kwargs: Any) -> None:
        self._streams[0].flush(**kwargs)


class RerunSink:
    """Send a run to Rerun: a ``.rrd`` file, a spawned viewer, and/or a running viewer.

    Parameters
    ----------
    application_id : str, optional
        Rerun application id (the blueprint is stored per application).
    recording_path : path or None
        Where to save the recording (``recording.rrd``); ``None`` for no file.
    spawn : bool, optional
        Start the native viewer (the wheel's ``rerun`` executable) and stream to it. When it
        cannot start (no display), :attr:`viewer_error` says why and the other sinks go on.
    spawn_port : int or None, optional
        gRPC port of the spawned viewer (default: a free port).
    web : bool, optional
        Serve the run over gRPC on 127.0.0.1 and host the Rerun web viewer for it; the address
        to open is :attr:`web_url`. Both servers live as long as this process.
    connect_url : str or None, optional
        Stream to a running viewer, e.g. ``rerun+http://127.0.0.1:9876/proxy``.
    backlash_half_width : float
        alpha, rad, load side: drawn as ±alpha lines around z_i.
    model : mujoco.MjModel or None, optional
        The twin's model, for the 3D view; ``None`` leaves the view out.
    joint_names : sequence of str, optional
        Hinge joints whose bodies are drawn and posed (default ``load``, ``motor1``..``motor4``,
        docs/contracts.md); entity ``world/<joint>`` holds that joint's body.
    display_rate : float, optional
        Hz, rate of the 3D poses sent by :meth:`send_chunk` (default 30).
    recording_id : str or None, optional
        Fixed id (e.g. derived from the scenario and seed) so reruns are comparable.

    All outputs may be combined; with none, the sink accepts calls and does nothing (so a
    benchmark can run the same loop without logging).

    Raises
    ------
    ValueError
        On a negative ``backlash_half_width`` or ``display_rate`` <= 0.
    """

    def __init__(
        self,
        *,
        application_id: str = "mms-twin",
        recording_path: str | os.PathLike[str] | None,
        spawn: bool = False,
        connect_url: str | None = None,
        backlash_half_width: float,
        model: mujoco.MjModel | None = None,
        joint_names: Sequence[str] = JOINT_NAMES,
        display_rate: float = 30.0,
        recording_id: str | None = None,
        spawn_port: int | None = None,
        web: bool = False,
    ) -> None:
        if not backlash_half_width >= 0:
            raise ValueError(f"rerun.backlash_half_width must be >= 0, got {backlash_half_width}")
        if not display_rate > 0:
            raise ValueError(f"rerun.display_rate must be > 0, got {display_rate}")
        # The SDK's own log lines (multi-line gRPC errors on stderr) stay quiet unless asked for
        # with RUST_LOG: a failing sink is reported once, in one line, by whoever runs it.
        os.environ.setdefault("RUST_LOG", "off")
        import rerun as rr

        self._rr = rr
        self._alpha = float(backlash_half_width)
        self._display_period = 1.0 / display_rate
        self._last_bucket = np.iinfo(np.int64).min
        self._joint_names = tuple(joint_names)
        self._body_ids: list[int] = []
        self._model = model
        self._data = None
        self._qpos_adr: dict[str, int] = {}
        self._styled: set[str] = set()
        self._closed_form_poses = False
        self._offsets: dict[tuple[int, int], npt.NDArray[np.int32]] = {}
        self._columns: tuple[str, ...] | None = None
        self._closed = False
        self.stream_error: str | None = None
        """Why streaming to a viewer failed (``None``: it did not). An unreachable
        ``connect_url`` is given up in the constructor within ``CONNECT_TIMEOUT`` (the file sink
        goes on); a viewer that goes away shows at :meth:`close`."""
        self.flush_timeout = FLUSH_TIMEOUT
        """s, how long :meth:`close` waits for the sinks to take the data."""

        self._path = Path(recording_path) if recording_path is not None else None
        self._partial = (
            self._path.with_name(f".{self._path.name}.partial") if self._path is not None else None
        )
        sinks: list[Any] = []
        self.web_url: str | None = None
        """With ``web``: the address to open in a browser."""
        self.viewer = None
        if spawn:
            from mms_twin.io.rerun_viewer import ViewerUnavailable, spawn_viewer

            try:
                self.viewer = spawn_viewer(port=spawn_port)
                sinks.append(rr.GrpcSink(self.viewer.url))
            except ViewerUnavailable as err:
                self.stream_error = f"--spawn: {err}"
        web_sink = None
        if web:
            from mms_twin.io.rerun_viewer import free_port, web_viewer_url

            grpc_port, web_port = free_port(), free_port()
            try:
                # The server keeps every message for viewers that connect late (a browser opened
                # after the run has finished still gets the whole run).
                web_sink = rr.RelayServerSink(bind_ip="127.0.0.1", port=grpc_port)
                rr.serve_web_viewer(web_port=web_port, open_browser=False,
                                    connect_to=f"rerun+http://127.0.0.1:{grpc_port}/proxy")
                self.web_url = web_viewer_url(web_port=web_port, grpc_port=grpc_port)
            except Exception as err:  # the web viewer is optional: never the run's end
                self.stream_error = f"--web: cannot serve the Rerun web viewer ({err})"
        if connect_url is not None:
            problem = check_viewer_url(connect_url) or _unreachable(connect_url, CONNECT_TIMEOUT)
            if problem:
                self.stream_error = problem  # give the viewer up now; the file sink goes on
            else:
                sinks.append(rr.GrpcSink(connect_url))
        if self._partial is not None:
            self._partial.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(self._partial))
        self.enabled = bool(sinks) or web_sink is not None
        self._main_rec = rr.RecordingStream(application_id, recording_id=recording_id, default_enabled=self.enabled)
        self._sinks = sinks
        self._web_sink = web_sink
        self._web_rec = None
        self._rec: Any = self._main_rec
        if web_sink is not None:
            # The web server lives on its own stream so that closing the file (which ends the
            # main stream) leaves it serving until :meth:`stop_serving`.
            self._web_rec = rr.RecordingStream(application_id, recording_id=recording_id)
            self._rec = _Tee(self._main_rec, self._web_rec)
        if not self.enabled:
            return
        if model is not None:
            self._setup_model(model)
        # Sinks are attached when the first chunk defines the columns (the blueprint needs them).

    # -- setup ----------------------------------------------------------------------------------

    def _setup_model(self, model: mujoco.MjModel) -> None:
        import mujoco

        self._data = mujoco.MjData(model)
        body_names = []
        for name in self._joint_names:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                raise ValueError(f"rerun.model has no joint named {name!r}")
            self._qpos_adr[name] = int(model.jnt_qposadr[j])
            self._body_ids.append(int(model.jnt_bodyid[j]))
            body_names.append(model.body(int(model.jnt_bodyid[j])).name)
        # A hinge whose body hangs from the world with its anchor at the body origin (every
        # joint of the gear train) is posed in closed form, vectorised over frames: a fixed
        # position and body_quat ⊗ (cos(q/2), sin(q/2)·axis), MuJoCo's own kinematics for a
        # hinge. Any other layout falls back to mj_kinematics per frame.
        hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
        self._closed_form_poses = all(
            int(model.body_parentid[b]) == 0 and int(model.body_jntnum[b]) == 1
            and int(model.jnt_type[model.body_jntadr[b]]) == hinge
            and not np.any(model.jnt_pos[model.body_jntadr[b]])
            for b in self._body_ids
        )
        joints = [int(model.body_jntadr[b]) for b in self._body_ids]
        self._pose_fixed = (
            np.array([model.body_pos[b] for b in self._body_ids], dtype=np.float64),
            np.array([model.body_quat[b] for b in self._body_ids], dtype=np.float64),
            np.array([model.jnt_axis[j] for j in joints], dtype=np.float64),
            np.array([model.qpos0[model.jnt_qposadr[j]] for j in joints], dtype=np.float64),
        )
        meshes = body_meshes(model, body_names)
        self._meshes = {joint: meshes[body] for joint, body in zip(self._joint_names, body_names) if body in meshes}

    def _start(self, columns: Sequence[str]) -> None:
        """Attach sinks with the blueprint, then log the static data."""
        rr = self._rr
        self._columns = tuple(columns)
        if self._sinks:
            self._main_rec.set_sinks(*self._sinks, default_blueprint=self.blueprint(self._columns))
        if self._web_rec is not None:
            self._web_rec.set_sinks(self._web_sink, default_blueprint=self.blueprint(self._columns, live=True))
        rec = self._rec
        rec.log("load/angle", rr.SeriesLines(
            names=["load angle", "reference", "reference + envelope", "reference - envelope"],
            colors=[LOAD_ANGLE_COLOR, REFERENCE_COLOR, ENVELOPE_COLOR, ENVELOPE_COLOR], widths=[2, 1, 1, 1],
        ), static=True)  # fmt: skip
        rec.log("error", rr.SeriesLines(
            names=["error", "+envelope", "-envelope"],
            colors=[ERROR_COLOR, ENVELOPE_COLOR, ENVELOPE_COLOR], widths=[2, 1, 1],
        ), static=True)  # fmt: skip
        for i, color in enumerate(MOTOR_COLORS, start=1):
            rec.log(f"torque/motor{i}", rr.SeriesLines(
                names=[f"motor{i} torque", f"motor{i} bias"],
                colors=[color, _pale(color)], widths=[2, 1.5],
            ), static=True)  # fmt: skip
        rec.log("backlash", rr.SeriesLines(
            names=[*(f"z{i}" for i in range(1, N_MOTORS + 1)), "+alpha", "-alpha"],
            colors=[*MOTOR_COLORS, ALPHA_COLOR, ALPHA_COLOR], widths=[2, 2, 2, 2, 1, 1],
        ), static=True)  # fmt: skip
        for k, column in enumerate(wesn_signal_columns(self._columns)):
            self._style_once(self._ctrl_entity(column), column[len(CTRL_PREFIX) :], WESN_COLORS[k % len(WESN_COLORS)])
        if self._model is not None:
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            palette = {LOAD_NAME: LOAD_COLOR, **dict(zip(MOTOR_NAMES, MOTOR_COLORS))}
            for joint, (verts, faces, colors) in self._meshes.items():
                if np.all(colors == np.array([127, 127, 127, 255], dtype=np.uint8)):
                    # The model kept MuJoCo's default grey: colour pinions like their plots.
                    colors = np.broadcast_to((*palette.get(joint, LOAD_COLOR), 255), colors.shape)
                rec.log(f"world/{joint}", rr.Mesh3D(
                    vertex_positions=verts, triangle_indices=faces, vertex_colors=colors,
                    # MuJoCo does not promise a winding order for hull faces: draw both sides.
                    face_rendering=rr.components.MeshFaceRendering.DoubleSided,
                ), static=True)  # fmt: skip

    def blueprint(self, columns: Sequence[str], *, live: bool | None = None) -> Any:
        """The layout the viewer opens with (checked by screenshot, docs/img/rerun_viewer.png).

        Left: load angle vs reference ± envelope, error ± envelope, the four motor torques with
        their bias parts (2 × 2). Right: the gear train in 3D, the backlash angles z_i ± alpha,
        the WESN weight norms. The error and backlash axes are fixed to multiples of alpha
        (``ERROR_AXIS_ALPHAS``, ``BACKLASH_AXIS_ALPHAS``; automatic when alpha = 0); the others
        fit their data. The time panel is collapsed to its play bar on ``sim_time``: a file opens
        playing in a loop from the start (so the gears turn at once), a live stream follows the
        newest data.
        """
        import rerun.blueprint as rrb

        def y_axis(half_width: float) -> Any:
            return rrb.ScalarAxis(range=(-half_width, half_width)) if half_width > 0 else None

        # Legends go where these signals leave room: the sine starts rising (empty lower left),
        # the torque and WESN transients are at the start (empty upper right).
        load = rrb.TimeSeriesView(origin="/load", name="load angle, reference ± envelope (rad)",
                                  plot_legend=rrb.Corner2D.LeftBottom)  # fmt: skip
        error = rrb.TimeSeriesView(origin="/error", name="tracking error ± envelope (rad)",
                                   axis_y=y_axis(ERROR_AXIS_ALPHAS * self._alpha))  # fmt: skip
        torques = rrb.Grid(
            *(rrb.TimeSeriesView(origin=f"/torque/motor{i}", name=f"motor{i} torque & bias (N·m, motor side)",
                                 plot_legend=rrb.Corner2D.RightTop)
              for i in range(1, N_MOTORS + 1)),
            grid_columns=2,
        )  # fmt: skip
        # Six series would hide the plot behind their legend; the title names the colours instead.
        backlash = rrb.TimeSeriesView(
            origin="/backlash",
            name=f"backlash z1..z4 ({', '.join(MOTOR_COLOR_NAMES)}) ± alpha (rad, load side)",
            axis_y=y_axis(BACKLASH_AXIS_ALPHAS * self._alpha),
            plot_legend=rrb.PlotLegend(visible=False),
        )
        left = rrb.Vertical(load, error, torques, row_shares=[2, 2, 4])
        right: list[Any] = []
        if self._model is not None:
            right.append(rrb.Spatial3DView(origin="/world", name="gear train", eye_controls=self._eye()))
        right.append(backlash)
        wesn = wesn_signal_columns(columns)
        if wesn:
            paths = [f"/{self._ctrl_entity(c)}" for c in wesn]
            right.append(rrb.TimeSeriesView(origin="/ctrl", contents=paths, name="WESN weight norms",
                                            plot_legend=rrb.Corner2D.RightTop))  # fmt: skip
        shares = ([4] if self._model is not None else []) + [2] + ([2] if wesn else [])
        layout = rrb.Horizontal(left, rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2])
        if live is None:
            live = any(not isinstance(sink, self._rr.FileSink) for sink in self._sinks)
        return rrb.Blueprint(layout, *self._panels(live=live))

    def _eye(self) -> Any:
        """Initial camera: above and in front of the model's centre, far enough for its extent
        (MuJoCo's ``stat.center``/``stat.extent``), looking down ~45° so every pinion shows."""
        import rerun.blueprint as rrb

        center = np.asarray(self._model.stat.center, dtype=np.float64)
        extent = float(self._model.stat.extent)
        direction = np.array([0.45, -0.75, 0.85])
        position = center + 1.55 * extent * direction / np.linalg.norm(direction)
        return rrb.EyeControls3D(position=position, look_target=center, eye_up=(0.0, 0.0, 1.0))

    @staticmethod
    def _ctrl_entity(column: str) -> str:
        """Entity of a ``ctrl.<name>`` column (no leading '/')."""
        return f"ctrl/{_entity_part(column[len(CTRL_PREFIX):])}"

    def _panels(self, *, live: bool) -> tuple[Any, ...]:
        import rerun.blueprint as rrb

        # Room for the plots: side panels closed, the time panel down to its play bar. Since
        # rerun-sdk 0.45 the play state is no longer a blueprint field: the viewer plays a file
        # from the start and follows a live source by itself, so a file only asks to loop.
        playback = {} if live else {"loop_mode": rrb.components.LoopMode.All}
        return (
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(state="collapsed", timeline=TIMELINE, **playback),
        )

    # -- per chunk ------------------------------------------------------------------------------

    def _style_once(self, entity: str, name: str, color: tuple[int, int, int] | None = None) -> None:
        if entity not in self._styled:
            self._styled.add(entity)
            colors = None if color is None else [color]
            self._rec.log(entity, self._rr.SeriesLines(names=[name], colors=colors), static=True)

    def _scalars_column(self, values: npt.NDArray[np.float64]) -> Any:
        """``Scalars`` column of ``values`` (rows,) or (rows, series): one batch of ``series``
        scalars per row. Same result as ``rr.Scalars.columns(scalars=values)``, built directly
        from the flat array with cached offsets because that call costs more than the rest here."""
        rr = self._rr
        rows = values.shape[0]
        width = 1 if values.ndim == 1 else values.shape[1]
        offsets = self._offsets.get((rows, width))
        if offsets is None:
            offsets = self._offsets[(rows, width)] = np.arange(0, rows * width + 1, width, dtype=np.int32)
        flat = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
        return rr.ComponentColumn(rr.Scalars.descriptor_scalars(), rr.components.ScalarBatch(flat), offsets=offsets)

    def send_chunk(self, trace_columns: Mapping[str, npt.ArrayLike]) -> None:
        """Send a block of ticks: one ``send_columns`` call per entity, plus 3D poses.

        Parameters
        ----------
        trace_columns : mapping str -> array_like, each shape (rows,)
            A block of trace rows (``TraceBuffer.as_dict(start, stop)``) with the standard
            columns; every chunk must carry the same column set as the first.
        """
        if not self.enabled:
            return
        if self._closed:
            raise RuntimeError("RerunSink.send_chunk called after close()")
        rr = self._rr
        cols = {name: np.asarray(v, dtype=np.float64) for name, v in trace_columns.items()}
        if self._columns is None:
            self._start(tuple(cols))
        time = cols["time"]
        if time.size == 0:
            return
        # One time column for every entity; timedelta64 converts much faster than float seconds.
        index = [rr.TimeColumn(TIMELINE, duration=np.round(time * 1e9).astype("timedelta64[ns]"))]
        rec = self._rec

        def send(entity: str, values: npt.NDArray[np.float64]) -> None:
            rec.send_columns(entity, indexes=index, columns=[self._scalars_column(values)])

        ref, env = cols["reference"], cols["envelope"]
        send("load/angle", np.column_stack([cols["load_angle"], ref, ref + env, ref - env]))
        send("error", np.column_stack([cols["error"], env, -env]))
        for i, (tq, bias) in enumerate(zip(motor_columns("motor{i}_torque"), motor_columns("motor{i}_bias")), 1):
            send(f"torque/motor{i}", np.column_stack([cols[tq], cols[bias]]))
        alpha = np.full(time.size, self._alpha)
        send("backlash", np.column_stack([*(cols[z] for z in motor_columns("z{i}")), alpha, -alpha]))
        for pattern, entity in (
            ("motor{i}_angle", "state/motor_angle"),
            ("motor{i}_velocity", "state/motor_velocity"),
            ("mesh{i}_torque", "state/mesh_torque"),
        ):
            self._style_once(entity, pattern.replace("{i}", "1..4"))
            send(entity, np.column_stack([cols[c] for c in motor_columns(pattern)]))
        for name in ("load_velocity", "reference_velocity", "penetration"):
            if name in cols:
                self._style_once(f"state/{name}", name)
                send(f"state/{name}", cols[name])
        for name, values in cols.items():
            if name.startswith(CTRL_PREFIX):
                entity = self._ctrl_entity(name)
                self._style_once(entity, name[len(CTRL_PREFIX) :])
                send(entity, values)

        if self._model is not None:
            due = self._display_ticks(time)
            if due.size:
                angles = {}
                for joint in self._joint_names:
                    column = "load_angle" if joint == LOAD_NAME else f"{joint}_angle"
                    if column in cols:
                        angles[joint] = cols[column][due]
                self.send_poses(time[due], angles)

    def _display_ticks(self, time: npt.NDArray[np.float64]) -> npt.NDArray[np.intp]:
        """Ticks of this chunk that open a new display period (continuing across chunks)."""
        bucket = np.floor(time / self._display_period + 1e-9).astype(np.int64)
        previous = np.concatenate([[self._last_bucket], bucket[:-1]])
        self._last_bucket = int(bucket[-1])
        return np.flatnonzero(bucket != previous)

    def body_poses(
        self, frames: int, angles_by_joint: Mapping[str, npt.ArrayLike]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """World position (bodies, frames, 3) m and orientation (bodies, frames, 4) (w, x, y, z)
        of each posed body (order of ``joint_names``) at the given hinge angles (rad, (frames,)
        each; joints not given at their reference position): in closed form when every posed
        body hangs from the world on one hinge anchored at its origin, else by
        ``mj_kinematics`` per frame."""
        import mujoco

        model, data = self._model, self._data
        body_ids = self._body_ids
        pos = np.empty((len(body_ids), frames, 3))
        quat = np.empty((len(body_ids), frames, 4))
        angles = {j: np.asarray(a, dtype=np.float64) for j, a in angles_by_joint.items()}
        if self._closed_form_poses:
            body_pos, body_quat, axis, qpos0 = self._pose_fixed
            for b, joint in enumerate(self._joint_names):
                pos[b] = body_pos[b]
                half = 0.5 * ((angles[joint] if joint in angles else np.full(frames, qpos0[b])) - qpos0[b])
                c, sn = np.cos(half), np.sin(half)
                w1, x1, y1, z1 = body_quat[b]
                x2, y2, z2 = sn * axis[b, 0], sn * axis[b, 1], sn * axis[b, 2]
                quat[b, :, 0] = w1 * c - x1 * x2 - y1 * y2 - z1 * z2
                quat[b, :, 1] = w1 * x2 + x1 * c + y1 * z2 - z1 * y2
                quat[b, :, 2] = w1 * y2 - x1 * z2 + y1 * c + z1 * x2
                quat[b, :, 3] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * c
            quat /= np.linalg.norm(quat, axis=2, keepdims=True)
        else:
            data.qpos[:] = model.qpos0
            for f in range(frames):
                for joint, a in angles.items():
                    data.qpos[self._qpos_adr[joint]] = a[f]
                mujoco.mj_kinematics(model, data)
                pos[:, f] = data.xpos[body_ids]
                quat[:, f] = data.xquat[body_ids]
        return pos, quat

    def send_poses(self, times: npt.ArrayLike, angles_by_joint: Mapping[str, npt.ArrayLike]) -> None:
        """Send body transforms for the 3D view, one ``send_columns`` per body.

        Parameters
        ----------
        times : array_like, shape (frames,)
            s, simulated time of each frame (send these at display rate, not per tick).
        angles_by_joint : mapping str -> array_like, shape (frames,)
            Hinge angle (the joint's qpos, rad; motor joints are motor side) per joint; joints not
            given keep their reference position. Body poses come from MuJoCo's forward kinematics.
        """
        if not self.enabled or self._model is None:
            return
        rr = self._rr
        times = np.asarray(times, dtype=np.float64)
        frames = times.size
        pos, quat = self.body_poses(frames, angles_by_joint)
        index = [rr.TimeColumn(TIMELINE, duration=np.round(times * 1e9).astype("timedelta64[ns]"))]
        # One transform per row; built directly (same Arrow data as rr.Transform3D.columns,
        # cheaper).
        offsets = np.arange(frames + 1, dtype=np.int32)
        for b, joint in enumerate(self._joint_names):
            xyzw = quat[b][:, [1, 2, 3, 0]]  # MuJoCo (w, x, y, z) -> Rerun (x, y, z, w)
            columns = [
                rr.ComponentColumn(
                    rr.Transform3D.descriptor_translation(), rr.components.Translation3DBatch(pos[b]), offsets=offsets
                ),
                rr.ComponentColumn(
                    rr.Transform3D.descriptor_quaternion(), rr.components.RotationQuatBatch(xyzw), offsets=offsets
                ),
            ]
            self._rec.send_columns(f"world/{joint}", indexes=index, columns=columns)

    # -- recording properties ---------------------------------------------------------------

    def set_properties(self, properties: Mapping[str, Mapping[str, Any]], *, name: str | None = None) -> None:
        """Attach the run's description to the recording (the viewer's recording properties).

        Parameters
        ----------
        properties : mapping group -> mapping key -> value
            E.g. ``{"scenario": {...}, "controller": {...}, "metrics": {...}}``; each group is one
            property entity (``/__properties/<group>``). Values are str, int, float or bool;
            ``None`` values are left out.
        name : str, optional
            The recording's name shown in the viewer.
        """
        if not self.enabled or self._closed:
            return
        if self._columns is None:
            self._start(())
        rr = self._rr
        if name:
            self._rec.send_recording_name(name)
        for group, values in properties.items():
            clean = {k: v for k, v in values.items() if v is not None}
            if clean:
                self._rec.send_property(group, rr.AnyValues(**clean))

    # -- end ------------------------------------------------------------------------------------

    def close(self) -> Path | None:
        """Flush everything, close the sinks and move the file into place.

        Returns the recording path (``None`` without a file). Safe to call twice.
        """
        if self._closed:
            return self._path
        self._closed = True
        if not self.enabled:
            return None
        if self._columns is None:
            # Nothing was sent: still attach the sinks so the file is a valid empty recording.
            self._start(())
        file_error = ""
        try:
            self._rec.flush(timeout_sec=self.flush_timeout)
            if self._web_rec is not None:
                self._web_rec.flush(timeout_sec=self.flush_timeout)
        except RuntimeError as exc:
            # The SDK says which sink failed only in words: its file writer ("File-writer
            # thread shut down prematurely" after a full disk), else a viewer. A viewer that
            # went away must not cost the run its file: note it and carry on.
            live = any(not isinstance(sink, self._rr.FileSink) for sink in self._sinks)
            if self._partial is not None and (not live or "file" in str(exc).lower()):
                file_error = " ".join(str(exc).split())
            else:
                self.stream_error = str(exc)
        finally:
            self._main_rec.disconnect()  # closes the file sink, writing its footer
        if self._partial is not None and self._path is not None:
            if file_error or not self._partial.is_file() or self._partial.stat().st_size == 0:
                self._partial.unlink(missing_ok=True)  # never a recording that is not whole
                raise OSError(f"the recording file could not be written ({file_error or 'no data reached it'})")
            os.replace(self._partial, self._path)
        return self._path

    def stop_serving(self) -> None:
        """End the web viewer's gRPC server (``web``); the file and other sinks are unaffected."""
        if self._web_rec is not None:
            self._web_rec.disconnect()
            self._web_rec = None

    def abort(self) -> None:
        """Give up after a failure: stop sending, close the sinks, delete the partial file.

        Never raises; a later :meth:`close` does nothing.
        """
        self._closed = True
        self.enabled = False
        try:
            self._main_rec.disconnect()
            self.stop_serving()
        except Exception:  # noqa: BLE001 - already failing; leave nothing half-written
            pass
        if self._partial is not None:
            self._partial.unlink(missing_ok=True)

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
