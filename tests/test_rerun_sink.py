"""RerunSink: recordings Rerun accepts, holding the trace's numbers, sent in columns not per tick."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

os.environ["RERUN_ANALYTICS"] = "0"

import rerun as rr  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from mms_twin.io.rerun_sink import RerunSink, body_meshes, wesn_signal_columns  # noqa: E402
from mms_twin.io.trace import TraceBuffer, standard_columns  # noqa: E402

ALPHA = 1.2e-3
T = 1e-3

# Five hinge joints named as in models/mms4.xml (whose bodies have other names, as there); the load
# carries a mesh "tooth" off its axis so the body-frame export of mesh geoms is checked.
TEST_XML = """
<mujoco>
  <asset><mesh name="tooth" vertex="0 0 0  0.01 0 0  0 0.01 0  0 0 0.01"/></asset>
  <worldbody>
    <body name="load_gear"><joint name="load" type="hinge" axis="0 0 1"/>
      <geom type="cylinder" size="0.25 0.01"/>
      <geom type="mesh" mesh="tooth" pos="0.25 0 0"/></body>
    <body name="pinion1" pos="0.3 0 0"><joint name="motor1" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.05 0.01 0.01"/></body>
    <body name="pinion2" pos="-0.3 0 0"><joint name="motor2" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.05 0.01 0.01"/></body>
    <body name="pinion3" pos="0 0.3 0"><joint name="motor3" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.05 0.01 0.01"/></body>
    <body name="pinion4" pos="0 -0.3 0"><joint name="motor4" type="hinge" axis="0 0 1"/>
      <geom type="box" size="0.05 0.01 0.01"/></body>
  </worldbody>
</mujoco>
"""

SIGNALS = ("e1", "beta", "wesn_m_norm", "wesn_i_norm")


def rerun_cli():
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else shutil.which("rerun")


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(TEST_XML)


def synthetic_trace(n, seed=0):
    cols = standard_columns(SIGNALS)
    buf = TraceBuffer(cols, n)
    rng = np.random.default_rng(seed)
    for k in range(n):
        row = rng.standard_normal(len(cols))
        row[0] = k * T
        buf.append(row)
    trace = buf.as_dict()
    trace["motor1_angle"] = np.linspace(0.0, 3.0, n)  # a known rotation for the pose check
    return trace


def chunks(trace, size):
    n = len(trace["time"])
    for start in range(0, n, size):
        yield {k: v[start : start + size] for k, v in trace.items()}


def temporal_batches(path, entity):
    """(times s, values) of every non-static chunk of ``entity`` in the recording, in time order."""
    times, values = [], []
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.entity_path == entity and not chunk.is_static:
            rb = chunk.to_record_batch()
            times.append(rb.column("sim_time").cast("int64").to_numpy() * 1e-9)
            values.append(rb)
    order = np.argsort([t[0] for t in times])
    return [times[i] for i in order], [values[i] for i in order]


def record(tmp_path, model, trace, size=500):
    path = tmp_path / "recording.rrd"
    sink = RerunSink(recording_path=path, backlash_half_width=ALPHA, model=model, display_rate=30.0)
    for chunk in chunks(trace, size):
        sink.send_chunk(chunk)
    assert not path.exists(), "the recording must not look whole before close()"
    assert sink.close() == path
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory, model):
    trace = synthetic_trace(2000)
    return record(tmp_path_factory.mktemp("rrd"), model, trace), trace


def test_rrd_verify_accepts_the_recording(recording):
    cli = rerun_cli()
    assert cli is not None, "the rerun CLI ships with rerun-sdk: it must be next to the interpreter or on PATH"
    path, _ = recording
    result = subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert [p.name for p in path.parent.iterdir()] == ["recording.rrd"]  # no partial left


def test_recorded_error_and_envelope_equal_the_trace(recording):
    path, trace = recording
    times, batches = temporal_batches(path, "/error")
    t = np.concatenate(times)
    values = np.concatenate([np.array(rb.column("Scalars:scalars").to_pylist()) for rb in batches])
    np.testing.assert_allclose(t, trace["time"], atol=1e-9)
    np.testing.assert_array_equal(values[:, 0], trace["error"])
    np.testing.assert_array_equal(values[:, 1], trace["envelope"])
    np.testing.assert_array_equal(values[:, 2], -trace["envelope"])


def test_backlash_entity_carries_alpha_lines(recording):
    path, trace = recording
    _, batches = temporal_batches(path, "/backlash")
    values = np.concatenate([np.array(rb.column("Scalars:scalars").to_pylist()) for rb in batches])
    np.testing.assert_array_equal(values[:, 2], trace["z3"])
    assert np.all(values[:, 4] == ALPHA) and np.all(values[:, 5] == -ALPHA)


def test_poses_at_display_rate_rotate_like_the_joint(recording):
    path, trace = recording
    times, batches = temporal_batches(path, "/world/motor1")
    t = np.concatenate(times)
    duration = trace["time"][-1] + T
    assert abs(t.size - duration * 30.0) <= 1  # 30 Hz, across chunk boundaries
    assert np.all(np.diff(t) > 1 / 30.0 - 2 * T)
    quat = np.concatenate([np.array(rb.column("Transform3D:quaternion").to_pylist()) for rb in batches]).reshape(-1, 4)
    trans = np.concatenate([np.array(rb.column("Transform3D:translation").to_pylist()) for rb in batches]).reshape(-1, 3)
    angle = np.interp(t, trace["time"], trace["motor1_angle"])
    # hinge about +z: (x, y, z, w) = (0, 0, sin(θ/2), cos(θ/2)), up to the quaternion sign
    expected = np.column_stack([np.zeros_like(angle), np.zeros_like(angle), np.sin(angle / 2), np.cos(angle / 2)])
    sign = np.sign(np.sum(quat * expected, axis=1))[:, None]
    np.testing.assert_allclose(quat * sign, expected, atol=1e-6)  # float32 in Rerun
    np.testing.assert_allclose(trans, np.tile([0.3, 0.0, 0.0], (t.size, 1)), atol=1e-6)


@pytest.mark.parametrize("body_quat", ["1 0 0 0", "0.9238795 0 0.3826834 0"])
def test_closed_form_poses_equal_mujoco_kinematics(tmp_path, body_quat):
    """The vectorised hinge poses are MuJoCo's own: compared with mj_kinematics per frame on the
    gear-train layout and on a tilted body with a tilted axis and a nonzero qpos0."""
    xml = TEST_XML.replace('<body name="pinion2" pos="-0.3 0 0">',
                           f'<body name="pinion2" pos="-0.3 0 0" quat="{body_quat}">')
    xml = xml.replace('<joint name="motor2" type="hinge" axis="0 0 1"/>',
                      '<joint name="motor2" type="hinge" axis="0.3 -0.4 1" ref="0.2"/>')
    model = mujoco.MjModel.from_xml_string(xml)
    sink = RerunSink(recording_path=tmp_path / "p.rrd", backlash_half_width=ALPHA, model=model)
    assert sink._closed_form_poses
    rng = np.random.default_rng(3)
    angles = {j: rng.uniform(-7.0, 7.0, 40) for j in ("load", "motor1", "motor2", "motor4")}  # motor3 at rest
    fast = sink.body_poses(40, angles)
    sink._closed_form_poses = False
    slow = sink.body_poses(40, angles)
    sink.close()
    np.testing.assert_allclose(fast[0], slow[0], atol=1e-12)
    np.testing.assert_allclose(fast[1], slow[1], atol=1e-12)


def test_poses_fall_back_to_kinematics_for_a_joint_off_the_body_origin(tmp_path):
    xml = TEST_XML.replace('<joint name="motor1" type="hinge" axis="0 0 1"/>',
                           '<joint name="motor1" type="hinge" axis="0 0 1" pos="0.01 0 0"/>')
    model = mujoco.MjModel.from_xml_string(xml)
    sink = RerunSink(recording_path=tmp_path / "p.rrd", backlash_half_width=ALPHA, model=model)
    assert not sink._closed_form_poses
    pos, _ = sink.body_poses(2, {"motor1": np.array([0.0, np.pi])})
    sink.close()
    np.testing.assert_allclose(pos[1, 1], [0.32, 0.0, 0.0], atol=1e-12)  # swung about the off-centre anchor


def test_static_meshes_logged_once_per_body(recording):
    path, _ = recording
    meshes = {
        c.entity_path
        for c in RrdReader(str(path)).store().stream()
        if c.is_static and "Mesh3D:vertex_positions" in c.to_record_batch().schema.names
    }
    assert meshes == {"/world/load", "/world/motor1", "/world/motor2", "/world/motor3", "/world/motor4"}


def test_body_meshes_are_in_the_body_frame(model):
    meshes = body_meshes(model, ["load_gear", "pinion1"])
    verts, faces, colors = meshes["load_gear"]
    tooth = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]) + [0.25, 0, 0]
    for v in tooth:  # MuJoCo recentres the mesh; the export must undo that
        assert np.min(np.linalg.norm(verts - v, axis=1)) < 1e-9
    assert faces.max() < len(verts) and colors.shape == (len(verts), 4)
    box = meshes["pinion1"][0]
    np.testing.assert_allclose(box.max(axis=0), [0.05, 0.01, 0.01])


def test_rr_log_is_never_per_tick(tmp_path, model, monkeypatch):
    counts = {}
    real_log = rr.RecordingStream.log

    for n in (20, 2000):
        calls = []
        monkeypatch.setattr(rr.RecordingStream, "log", lambda self, *a, **k: calls.append(a[0]) or real_log(self, *a, **k))
        sink = RerunSink(recording_path=tmp_path / f"r{n}.rrd", backlash_half_width=ALPHA, model=model)
        for chunk in chunks(synthetic_trace(n), n // 2):
            sink.send_chunk(chunk)
        sink.close()
        counts[n] = len(calls)
    assert counts[20] == counts[2000]


def test_fast_scalar_columns_match_the_documented_builder(tmp_path):
    sink = RerunSink(recording_path=tmp_path / "x.rrd", backlash_half_width=ALPHA)
    values = np.random.default_rng(1).standard_normal((7, 3))
    for v in (values, values[:, 0]):
        ours = sink._scalars_column(v).as_arrow_array()
        documented = list(rr.Scalars.columns(scalars=v))[0].as_arrow_array()
        assert ours.equals(documented)
    sink.close()


def test_sink_without_outputs_does_nothing(tmp_path, model):
    sink = RerunSink(recording_path=None, backlash_half_width=ALPHA, model=model)
    assert not sink.enabled
    sink.send_chunk(synthetic_trace(10))
    assert sink.close() is None
    assert list(tmp_path.iterdir()) == []


def test_close_without_data_still_gives_a_valid_file(tmp_path):
    cli = rerun_cli()
    assert cli is not None, "the rerun CLI ships with rerun-sdk: it must be next to the interpreter or on PATH"
    path = RerunSink(recording_path=tmp_path / "empty.rrd", backlash_half_width=ALPHA).close()
    assert subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, timeout=120).returncode == 0


def test_wesn_view_picks_weight_norm_signals():
    cols = standard_columns(SIGNALS)
    assert wesn_signal_columns(cols) == ("ctrl.wesn_m_norm", "ctrl.wesn_i_norm")


def test_invalid_arguments_rejected(tmp_path):
    with pytest.raises(ValueError, match="rerun.backlash_half_width must be >= 0, got -1"):
        RerunSink(recording_path=tmp_path / "x.rrd", backlash_half_width=-1)
    with pytest.raises(ValueError, match="rerun.model has no joint named 'motor9'"):
        RerunSink(
            recording_path=tmp_path / "x.rrd",
            backlash_half_width=ALPHA,
            model=mujoco.MjModel.from_xml_string(TEST_XML),
            joint_names=("load", "motor9"),
        )


def test_streaming_to_a_server_also_saves_the_file(tmp_path):
    import socket

    with socket.socket() as s:  # a free port for an in-process gRPC server (no viewer)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = rr.RecordingStream("mms-twin-test-server")
    url = server.serve_relay(grpc_port=port)
    sink = RerunSink(recording_path=tmp_path / "recording.rrd", connect_url=url, backlash_half_width=ALPHA)
    sink.send_chunk(synthetic_trace(200))
    path = sink.close()
    server.disconnect()
    assert sink.stream_error is None
    _, batches = temporal_batches(path, "/error")
    assert sum(rb.num_rows for rb in batches) == 200



def test_the_web_viewer_is_served_with_the_sdks_current_api(tmp_path):
    # `--web` runs in a child process in the CLI tests, where a deprecation warning is only a
    # line on stderr: here the sink is made in-process, so a renamed SDK call (GrpcServerSink
    # became RelayServerSink in rerun-sdk 0.47) fails the suite before it is removed for good.
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sink = RerunSink(recording_path=tmp_path / "recording.rrd", web=True, backlash_half_width=ALPHA)
        try:
            sink.send_chunk(synthetic_trace(200))
            path = sink.close()
        finally:
            sink.stop_serving()
    assert sink.stream_error is None
    assert sink.web_url and sink.web_url.startswith("http://127.0.0.1:")
    deprecated = [str(w.message) for w in caught if issubclass(w.category, DeprecationWarning)
                  and "rerun" in (w.filename + str(w.message)).lower()]  # fmt: skip
    assert not deprecated, deprecated
    _, batches = temporal_batches(path, "/error")
    assert sum(rb.num_rows for rb in batches) == 200

# -- the blueprint the viewer opens with (what it looks like: docs/img/rerun_viewer.png) ---------


def components_by_entity(chunks):
    """{entity path: {component column: its first row}} of the given chunks."""
    out = {}
    for chunk in chunks:
        rb = chunk.to_record_batch()
        fields = out.setdefault(chunk.entity_path, {})
        fields.update({n: rb.column(n).to_pylist()[0] for n in rb.schema.names if ":" in n})
    return out


def blueprint_components(path):
    """Components of the recording's default blueprint, by entity (``/view/<id>``, ``/time_panel``...)."""
    reader = RrdReader(str(path))
    (entry,) = reader.blueprints()
    return components_by_entity(reader.store(store=entry).stream())


def static_components(path):
    """Static components of the recording (series styles, meshes), by entity."""
    return components_by_entity(c for c in RrdReader(str(path)).store().stream() if c.is_static)


def views_by_origin(blueprint):
    return {
        f["ViewBlueprint:space_origin"][0]: (entity, f["ViewBlueprint:class_identifier"][0])
        for entity, f in blueprint.items()
        if "ViewBlueprint:space_origin" in f
    }


def test_blueprint_has_a_view_for_every_signal_and_the_3d_train(recording):
    views = views_by_origin(blueprint_components(recording[0]))
    expected = {"/load", "/error", "/backlash", "/ctrl", *(f"/torque/motor{i}" for i in range(1, 5))}
    assert {o for o, (_, kind) in views.items() if kind == "TimeSeries"} == expected
    assert views["/world"][1] == "3D"


def test_error_and_backlash_axes_are_scaled_to_alpha(recording):
    path, _ = recording
    blueprint = blueprint_components(path)
    views = views_by_origin(blueprint)
    ranges = {o: blueprint[f"{views[o][0]}/ScalarAxis"]["ScalarAxis:range"][0] for o in ("/error", "/backlash")}
    assert all(np.isclose(lo, -hi) for lo, hi in ranges.values())  # centred on zero
    # the ±alpha lines fill most of the backlash axis; the error axis is a few alpha, not rho0
    assert ALPHA < ranges["/backlash"][1] <= 2 * ALPHA
    assert ALPHA < ranges["/error"][1] <= 5 * ALPHA


def test_series_colours_show_on_the_dark_viewer_background(recording):
    colors = [c for c in (f.get("SeriesLines:colors") for f in static_components(recording[0]).values()) if c]
    assert colors, "series must carry explicit colours"
    for packed in (v for c in colors for v in c):
        r, g, b = (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255
        assert max(r, g, b) >= 100, f"colour {(r, g, b)} is near black"


def test_wesn_norms_are_told_apart_by_colour(recording):
    static = static_components(recording[0])
    colors = [static[f"/ctrl/{s}"]["SeriesLines:colors"] for s in ("wesn_m_norm", "wesn_i_norm")]
    assert colors[0] != colors[1]


def test_a_file_opens_playing_and_a_live_stream_follows(recording, tmp_path):
    import socket

    time_panel = blueprint_components(recording[0])["/time_panel"]
    assert time_panel["TimePanelBlueprint:timeline"] == ["sim_time"]
    # rerun-sdk >= 0.45 keeps no play state in the blueprint: the viewer plays a file from the
    # start by itself, and a blueprint value would override that; the file asks only to loop.
    assert "TimePanelBlueprint:play_state" not in time_panel
    assert time_panel["TimePanelBlueprint:loop_mode"] == [rr.blueprint.components.LoopMode.All.value]

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = rr.RecordingStream("mms-twin-test-server")
    url = server.serve_relay(grpc_port=port)
    sink = RerunSink(recording_path=tmp_path / "live.rrd", connect_url=url, backlash_half_width=ALPHA)
    sink.send_chunk(synthetic_trace(20))
    path = sink.close()
    server.disconnect()
    live_panel = blueprint_components(path)["/time_panel"]
    # a live stream is followed by the viewer's own default; looping would fight it
    assert "TimePanelBlueprint:loop_mode" not in live_panel


def test_a_file_only_run_is_recorded_in_blocks_of_a_fixed_number_of_calls(tmp_path, monkeypatch):
    """execute() sends a file-only recording in RECORD_BLOCK_TICKS blocks plus the rest, each
    block the same number of send_columns calls whatever its length, and every tick reaches the
    file exactly as in the trace."""
    from mms_twin.run import runner
    from mms_twin.run.scenario import load_scenario

    scenario_file = tmp_path / "blocks.toml"
    scenario_file.write_text(
        'name = "blocks"\nduration = 0.7\nseed = 2\ncontroller = "proposed"\n'
        '[plant]\nkind = "lumped"\n[reference]\nkind = "sine"\namplitude = 0.2\nfrequency = 1.0\n'
    )
    monkeypatch.setattr(runner, "RECORD_BLOCK_TICKS", 300)
    blocks, calls = [], []
    real_send_chunk, real_send_columns = RerunSink.send_chunk, rr.RecordingStream.send_columns

    def counting_send_columns(self, *args, **kwargs):
        calls[-1] += 1
        return real_send_columns(self, *args, **kwargs)

    def counting_send_chunk(self, columns):
        blocks.append(len(columns["time"]))
        calls.append(0)
        return real_send_chunk(self, columns)

    monkeypatch.setattr(rr.RecordingStream, "send_columns", counting_send_columns)
    monkeypatch.setattr(RerunSink, "send_chunk", counting_send_chunk)
    run = runner.execute(load_scenario(scenario_file), out_dir=tmp_path / "out", quiet=True)
    assert blocks == [300, 300, 100]
    assert len(set(calls)) == 1 and calls[0] > 0  # per block, never per tick
    _, batches = temporal_batches(tmp_path / "out" / "recording.rrd", "/error")
    recorded = np.concatenate([np.array(rb.column("Scalars:scalars").to_pylist()) for rb in batches])
    np.testing.assert_array_equal(recorded[:, 0], run.trace["error"])
