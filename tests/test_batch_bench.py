"""The ``mujoco.batch`` throughput figure of docs/plant.md ("Many twins at once") measures the
twin's physics: the batch and the processes it is compared with step the same model, with
the twin's collision hooks, to the same bits."""

import numpy as np
import pytest


@pytest.mark.slow
def test_batch_rows_equal_single_process_runs_of_the_twin_model():
    from mms_twin.plant import narrow, pretest
    from mms_twin.run.bench import batch_throughput

    result = batch_throughput(3, seconds=0.02)
    # the processes build their model and hooks themselves; a row that differs would mean the
    # two sides stepped different physics (e.g. the polygons or the hooks missing on one side)
    assert result["bit_identical"], result
    assert narrow.installed() and pretest.installed(), "the batch stepped without the twin's hooks"
    assert np.isfinite(result["batch_sim_s_per_wall_s"]) and result["batch_sim_s_per_wall_s"] > 0
