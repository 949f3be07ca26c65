"""What a recording streamed during the loop would still cost after it: the tail.

    python tools/recording_tail.py [--seconds 10] [--repeats 3]

Runs the default ``proposed`` run without a recording, then sends its trace to a Rerun file
through the run's own sink (``io/rerun_sink.py``) three ways and prints the wall time the
caller waits:

* ``after the loop``: the whole trace in one block, then ``close`` (what ``mms-twin run`` does);
* ``streamed, 2000`` and ``streamed, 500``: blocks of that many ticks with the loop's own pace
  between them (the run's wall time per tick, slept), so Rerun's threads encode each block
  while the next is "simulated"; only the last block and ``close`` are timed: what a recorder
  working beside the loop (a thread or a helper process) would leave on the loop's path.

Divided by the run's ticks, these are microseconds per tick to set against the bare replay's
period (docs/plant.md, "The closed loop against bare physics").
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from mms_twin.io.rerun_sink import RerunSink
from mms_twin.run import bench
from mms_twin.run.build import design_model, make_plant
from mms_twin.run.runner import _view_model, execute


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    scenario = bench._scenario(args.seconds, "proposed")
    run = execute(scenario, recording=False, quiet=True)
    trace, ticks = run.trace, len(run.trace["time"])
    pace = run.summary["wall_time_s"] / ticks  # s of loop per tick
    design, model = design_model(scenario), _view_model(make_plant(scenario), scenario)

    def sink(folder: str) -> RerunSink:
        return RerunSink(recording_path=Path(folder) / "tail.rrd", backlash_half_width=design.backlash_half_width,
                         model=model, display_rate=scenario.outputs.display_rate, recording_id="tail")  # fmt: skip

    def block(start: int, stop: int) -> dict:
        return {name: values[start:stop] for name, values in trace.items()}

    print(f"{ticks} ticks, the loop's pace {pace * 1e6:.1f} us/tick")
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as folder:
            s = sink(folder)
            start = time.perf_counter()
            s.send_chunk(block(0, ticks))
            s.close()
            waited = time.perf_counter() - start
        line = [f"after the loop {waited * 1e3:5.1f} ms ({waited / ticks * 1e6:.2f} us/tick)"]
        for size in (2000, 500):
            with tempfile.TemporaryDirectory() as folder:
                s = sink(folder)
                last = max(ticks - size, 0)
                for first in range(0, last, size):
                    s.send_chunk(block(first, min(first + size, last)))
                    time.sleep(size * pace)
                start = time.perf_counter()
                s.send_chunk(block(last, ticks))
                s.close()
                waited = time.perf_counter() - start
            line.append(f"streamed, {size}: {waited * 1e3:5.1f} ms ({waited / ticks * 1e6:.2f} us/tick)")
        print("; ".join(line), flush=True)


if __name__ == "__main__":
    main()
