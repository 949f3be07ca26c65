"""compare(): local processes and a Dask cluster give the same runs for the same seeds."""

from __future__ import annotations

import json

import pytest

from mms_twin.run.compare import compare
from mms_twin.run.scenario import parse_scenario

TINY = {
    "name": "tiny",
    "duration": 0.3,
    "seed": 5,
    "plant": {"kind": "lumped", "sensors": {"motor_noise_std": 2e-4, "load_noise_std": 5e-5}},
    "reference": {"kind": "sine", "amplitude": 0.2, "frequency": 1.0},
    "outputs": {"recording": False},
}


@pytest.mark.slow
def test_local_processes_and_in_process_runs_agree(tmp_path):
    scenario = parse_scenario(TINY)
    a = compare(scenario, ["pid", "proposed"], out_dir=tmp_path / "a", jobs=1, log=lambda _: None)
    b = compare(scenario, ["pid", "proposed"], out_dir=tmp_path / "b", jobs=2, log=lambda _: None)
    for name in ("pid", "proposed"):
        assert a[name]["metrics"] == b[name]["metrics"]
        assert a[name]["seed"] == 5


@pytest.mark.slow
def test_a_dask_cluster_runs_the_same_comparison(tmp_path):
    import distributed  # the test extra installs it: a missing one must fail, not skip
    scenario = parse_scenario(TINY)
    local = compare(scenario, ["pid", "proposed"], out_dir=tmp_path / "local", jobs=1, log=lambda _: None)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster:
        remote = compare(scenario, ["pid", "proposed"], out_dir=tmp_path / "dask",
                         scheduler=cluster.scheduler_address, log=lambda _: None)
    for name in ("pid", "proposed"):
        assert remote[name]["metrics"] == local[name]["metrics"], name
    written = json.loads((tmp_path / "dask" / "comparison.json").read_text())
    assert list(written) == ["pid", "proposed"]


def test_compare_quiet_prints_only_runs_that_did_not_complete_and_where_the_results_are(tmp_path, capsys):
    from mms_twin.cli import main

    path = tmp_path / "tiny.toml"
    path.write_text('name = "tiny"\nduration = 0.2\n[plant]\nkind = "lumped"\n')
    assert main(["compare", str(path), "--controllers", "pid,proposed", "--jobs", "1",
                 "--out", str(tmp_path / "q"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert out.strip().splitlines() == [out.strip()] and out.startswith("results in")
    assert (tmp_path / "q" / "comparison.md").is_file()
    assert main(["compare", str(path), "--controllers", "pid,proposed", "--jobs", "1",
                 "--out", str(tmp_path / "loud")]) == 0
    out = capsys.readouterr().out
    assert "pid: completed" in out and (tmp_path / "loud" / "comparison.md").read_text() in out
