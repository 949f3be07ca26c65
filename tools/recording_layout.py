"""What the recording's entity layout costs: one 10 s trace sent to a Rerun file three ways.

    python tools/recording_layout.py [--rows 10000] [--repeats 3]

The run's recording sends one ``send_columns`` per entity (``io/rerun_sink.py``), and every
entity carries its own time column and list offsets. This sends the same number of float64
series per row (63, the default ``proposed`` run's) as the sink lays them out today (40
entities: the plots, the state groups and one entity per controller signal), with the 27
controller signals as one entity (14), and as a single entity (1), and prints the CPU time of
the sends and of the flush that writes the file, and the file's size (docs/plant.md, "The
closed loop against bare physics"). CPU time counts Rerun's own threads, where most of the
work is done.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

PLOTS = {"load": 4, "error": 3, **{f"torque{i}": 2 for i in range(1, 5)}, "backlash": 6,
         "motor_angle": 4, "motor_velocity": 4, "mesh_torque": 4, "load_velocity": 1,
         "reference_velocity": 1, "penetration": 1}  # fmt: skip
LAYOUTS = {
    "today (one entity per controller signal)": {**PLOTS, **{f"ctrl{i}": 1 for i in range(27)}},
    "controller signals as one entity": {**PLOTS, "ctrl": 27},
    "everything as one entity": {"all": 63},
}


def send(layout: dict[str, int], rows: int, path: Path) -> tuple[float, float, int]:
    """CPU s of the sends, CPU s of the flush (file written), bytes of the file."""
    import rerun as rr

    rng = np.random.default_rng(0)
    data = {entity: rng.standard_normal((rows, n)) for entity, n in layout.items()}
    rec = rr.RecordingStream("mms-twin-layout", recording_id="layout")
    rec.set_sinks(rr.FileSink(str(path)))
    index = [rr.TimeColumn("sim_time", duration=(np.arange(rows) * 1_000_000).astype("timedelta64[ns]"))]
    start = time.process_time()
    for entity, values in data.items():
        offsets = np.arange(0, values.size + 1, values.shape[1], dtype=np.int32)
        column = rr.ComponentColumn(rr.Scalars.descriptor_scalars(), rr.components.ScalarBatch(values.ravel()),
                                    offsets=offsets)  # fmt: skip
        rec.send_columns(entity, indexes=index, columns=[column])
    sent = time.process_time()
    rec.flush(timeout_sec=60)
    rec.disconnect()
    return sent - start, time.process_time() - sent, path.stat().st_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            for name, layout in LAYOUTS.items():
                s, f, size = send(layout, args.rows, Path(tmp) / f"{k}-{len(layout)}.rrd")
                print(f"{name:42s} {len(layout):2d} entities: send {s * 1e3:5.1f} ms CPU, flush {f * 1e3:5.1f} ms CPU,"
                      f" {size / 1e6:5.2f} MB", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
