"""Sweeps of the pipeline on a local Ray cluster: the same results as the runs one after another."""
import json

import pytest

from torchrl_a2.pipeline.sweep import expand_sweep, run_configuration

TINY = {"evaluate": {"episodes": 8, "seed": 0, "references": ["dob-pd"]},
        # The minimizer's time limit must not bind (about 1 s here), or the byte-equality below would
        # depend on how loaded the machine is: its improvement passes stop where the clock says.
        "extract": {"episodes": 6, "key_episodes": 4, "diagram_episodes": 0, "policy_episodes": 4,
                    "minimize_time_limit": 30.0},
        "hybrid": {"episodes": 24, "rounds": 1, "validation_episodes": 8, "min_steps": 10, "figure_episodes": 2}}
SWEEP = {"name": "tiny", "base": TINY, "grid": {"extract.seed": [30000, 31000]}}


def test_a_wrong_sweep_is_refused_naming_the_option():
    with pytest.raises(ValueError, match="'extract.seed' must be a non-empty list"):
        expand_sweep({"grid": {"extract.seed": []}})
    with pytest.raises(ValueError, match=r"configuration \{'extract.episodes': 0\}: extract.episodes must be"):
        expand_sweep({"grid": {"extract.episodes": [0]}})
    with pytest.raises(ValueError, match="unknown sweep key"):
        expand_sweep({"grid": {"seed": [0]}, "grids": {}})


@pytest.mark.slow
def test_sweep_on_local_ray_equals_the_runs_one_after_another(tmp_path):
    ray = pytest.importorskip("ray")
    from torchrl_a2.pipeline.cli import main

    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(SWEEP))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    try:  # a cluster already running is used as it is (loopback only)
        assert main(["sweep", "--config", str(path), "--out", str(tmp_path / "sweep"), "--no-progress"]) == 0
    finally:
        ray.shutdown()
    summary = json.loads((tmp_path / "sweep" / "summary.json").read_text())
    assert summary["configurations"] == 2 and (tmp_path / "sweep" / "summary.png").exists()
    runs = expand_sweep(SWEEP)
    assert [r["values"] for r in summary["runs"]] == [values for values, _ in runs]
    # The first configuration run alone gives the same bytes (the second, 15 s more, would check the same).
    alone, swept = tmp_path / "alone", tmp_path / "sweep" / "runs" / "000"
    row = run_configuration(runs[0][1], str(alone))
    assert summary["runs"][0]["R"] == row["R"]
    for name in ("evaluation/metrics.json", "machine/kmmn.json", "hybrid/summary.json"):
        assert (swept / name).read_bytes() == (alone / name).read_bytes(), name
    machines = [json.loads((d / "machine" / "reduced.json").read_text()) for d in (swept, alone)]
    for m in machines:
        m["stats"].pop("seconds_total")  # how long minimizing took: the one field that may differ
    assert machines[0] == machines[1]
    first, second = (json.loads((tmp_path / "sweep" / "runs" / f"{i:03d}" / "machine" / "reduced.json").read_text())
                     for i in range(2))
    assert first != second  # the grid's extraction seeds recorded different episodes
