"""TraceBuffer and the trace schema: rows land where the schema says, growth keeps data."""

import dataclasses

import numpy as np
import pytest

from mms_twin.io.trace import (
    BASE_COLUMNS,
    MOTOR_QUANTITIES,
    TraceBuffer,
    TraceLayout,
    motor_columns,
    standard_columns,
    trace_layout,
)


def test_standard_columns_order_and_motor_groups_are_adjacent():
    cols = standard_columns(["e1", "wesn_norm"])
    assert cols[: len(BASE_COLUMNS)] == BASE_COLUMNS
    assert cols[-2:] == ("ctrl.e1", "ctrl.wesn_norm")
    assert len(cols) == len(set(cols))
    for pattern in MOTOR_QUANTITIES:
        names = motor_columns(pattern)
        first = cols.index(names[0])
        # The loop writes each per-motor array with one slice; that needs adjacency.
        assert cols[first : first + 4] == names
    for name in ("motor3_torque", "motor2_bias", "z4", "mesh1_torque", "penetration"):
        assert name in cols


def test_layout_gives_every_schema_column_exactly_one_place_named_after_it():
    cols = standard_columns(["e1", "wesn_norm"])
    at = trace_layout(cols)
    owner = {}
    for field in (f.name for f in dataclasses.fields(TraceLayout)):
        place = getattr(at, field)
        for j in range(len(cols))[place] if isinstance(place, slice) else [place]:
            assert j not in owner, f"{cols[j]} placed by both {owner[j]} and {field}"
            owner[j] = field
    assert sorted(owner) == list(range(len(cols)))
    assert [cols[j] for j in range(len(cols))[at.z]] == ["z1", "z2", "z3", "z4"]
    assert cols[at.load_angle] == "load_angle" and cols[at.penetration] == "penetration"
    assert cols[at.signals] == ("ctrl.e1", "ctrl.wesn_norm")
    assert trace_layout(standard_columns([])).signals == slice(len(cols) - 2, len(cols) - 2)


def test_layout_refuses_columns_outside_the_schema_or_split_blocks():
    cols = list(standard_columns(["e1"]))
    j = cols.index("envelope") + 1
    with pytest.raises(ValueError, match=r"1 column\(s\) outside the standard schema"):
        trace_layout([*cols[:j], "extra", *cols[j:]])
    with pytest.raises(ValueError, match="ctrl.<name> columns must be the contiguous tail"):
        trace_layout([*cols, "extra"])
    swapped = cols.copy()
    i = cols.index("motor1_torque")
    swapped[i], swapped[i + 1] = swapped[i + 1], swapped[i]
    with pytest.raises(ValueError, match=r"motor\{i\}_torque must be 4 adjacent columns in motor order"):
        trace_layout(swapped)


def test_standard_columns_rejects_empty_signal_name():
    with pytest.raises(ValueError, match="controller.signal_names must be non-empty strings, got ''"):
        standard_columns(["ok", ""])


def test_duplicate_columns_rejected():
    with pytest.raises(ValueError, match=r"trace.columns must be unique, got duplicates \['a'\]"):
        TraceBuffer(["a", "b", "a"], 3)


def test_bad_capacity_rejected():
    with pytest.raises(ValueError, match="trace.capacity must be an integer >= 1, got 0"):
        TraceBuffer(["a"], 0)


def test_rows_written_by_append_and_next_row_read_back_by_column():
    cols = standard_columns(["s"])
    buf = TraceBuffer(cols, capacity=4)
    rows = np.arange(3 * len(cols), dtype=float).reshape(3, len(cols))
    buf.append(rows[0])
    buf.append(rows[1])
    row = buf.next_row()
    i = buf.index("motor1_angle")
    row[:] = rows[2]
    row[i : i + 4] = [10.0, 20.0, 30.0, 40.0]
    assert len(buf) == 3
    np.testing.assert_array_equal(buf.column("time"), rows[:, 0])
    np.testing.assert_array_equal(buf.column("motor3_angle")[-1], 30.0)
    d = buf.as_dict()
    assert tuple(d) == cols
    assert all(a.shape == (3,) and a.flags.c_contiguous for a in d.values())
    np.testing.assert_array_equal(d["ctrl.s"], rows[:, -1])


def test_as_dict_is_a_copy_and_column_is_read_only():
    buf = TraceBuffer(["t", "x"], capacity=2)
    buf.append([0.0, 1.0])
    d = buf.as_dict()
    d["x"][0] = 99.0
    assert buf.column("x")[0] == 1.0
    with pytest.raises(ValueError):
        buf.column("x")[0] = 5.0


def test_growth_past_capacity_keeps_every_row():
    buf = TraceBuffer(["k"], capacity=1)
    for k in range(100):
        buf.append([float(k)])
    assert len(buf) == 100 and buf.capacity >= 100
    np.testing.assert_array_equal(buf.column("k"), np.arange(100.0))


def test_as_dict_slice_and_unknown_column():
    buf = TraceBuffer(["k"], capacity=10)
    for k in range(5):
        buf.append([float(k)])
    np.testing.assert_array_equal(buf.as_dict(1, 3)["k"], [1.0, 2.0])
    np.testing.assert_array_equal(buf.as_dict(3, 99)["k"], [3.0, 4.0])
    with pytest.raises(KeyError, match="trace has no column 'nope'"):
        buf.column("nope")


def test_reserved_rows_count_only_once_committed_and_the_buffer_grows_for_them():
    buf = TraceBuffer(("time", "x"), capacity=2)
    buf.append(np.array([0.0, 1.0]))
    rows = buf.reserve(5)  # past the capacity: grows first
    assert rows.shape == (5, 2) and len(buf) == 1 and buf.capacity >= 6
    rows[:3] = [[0.001, 2.0], [0.002, 3.0], [0.003, 4.0]]
    buf.commit(3)
    assert len(buf) == 4 and buf.column("x").tolist() == [1.0, 2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="trace.commit"):
        buf.commit(buf.capacity)
