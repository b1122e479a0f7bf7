"""Experiment sweeps (issue 9): tasks, scoring, and the same numbers on every executor (process pool, Dask)."""
import json
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.experiments import sweep
from motorsim_ppl.models import reaching
from motorsim_ppl.readout.recognition import leaders

# A small, fast grid: 2-target conditions with and without a switch, short clips.
TINY = dict(conditions=["simple/no-switch", "simple/switch"], particles=[40], thresholds=[0.6, 0.8],
            methods=["smc", "ideal"], seeds=[0, 1], clips=2, frames=24)


def numbers(rows):
    """Rows without wall times, as canonical JSON (NaN compares equal to NaN here)."""
    return json.dumps([{k: v for k, v in row.items() if k != "wall_time_s"} for row in rows], sort_keys=True)


def test_response_frame_counts_a_full_hold_after_start():
    leader = np.array([-1, 1, 1, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    assert sweep.response_frame(leader, 0, hold=5) == 7
    assert sweep.response_frame(leader, 0, hold=6) is None
    assert sweep.response_frame(leader, 1, hold=2) == 2
    assert sweep.response_frame(leader, 1, hold=2, start=3) == 9     # the early run lies before the switch
    assert sweep.response_frame(leader, 0, hold=5, start=4) is None  # a run must lie wholly after start


def test_clips_are_reproducible_and_prefixes():
    cond = sweep.condition("complex/switch")
    _, few = sweep.make_clips(cond, 2, seed=3)
    targets, many = sweep.make_clips(cond, 4, seed=3)
    assert targets.shape == (5, 2) and len(many) == 4
    for a, b in zip(few, many):
        assert bool((a.z == b.z).all()) and a.final_goal == b.final_goal and a.switch_frame == b.switch_frame
    assert all(c.switch_frame is not None and c.final_goal != int(c.goal[0]) for c in many)
    assert all(c.z.shape == (56, 2) for c in many)
    _, other = sweep.make_clips(cond, 1, seed=4)
    assert not bool((other[0].z == many[0].z).all())


def test_grid_condition_is_a_large_repertoire():
    targets = sweep.condition("grid/no-switch").targets()
    assert targets.shape == (121, 2) and len(np.unique(targets, axis=0)) == 121


def test_build_tasks_is_the_product_and_ideal_ignores_particles():
    tasks = sweep.build_tasks(["simple/no-switch"], [50, 100], ["smc", "ideal"], [0, 1], clips=2)
    assert sum(t.method == "smc" for t in tasks) == 4
    assert sum(t.method == "ideal" for t in tasks) == 2
    with pytest.raises(msp.ModelError, match="unknown method"):
        sweep.build_tasks(["simple/no-switch"], [50], ["magic"], [0], clips=1)
    with pytest.raises(msp.ModelError, match="unknown condition"):
        sweep.build_tasks(["medium"], [50], ["smc"], [0], clips=1)
    with pytest.raises(msp.ModelError, match="threshold"):
        sweep.build_tasks(["simple/no-switch"], [50], ["smc"], [0], clips=1, thresholds=[1.5])


def test_switch_ideal_observer_refuses_a_huge_bank():
    cond = sweep.condition("grid/switch")
    with pytest.raises(msp.ModelError, match="Kalman filters"):
        sweep.ideal_observer(cond, cond.targets(), cond.frames)


def test_switch_ideal_observer_follows_the_new_goal():
    """The switch-time bank ends on the final goal of 2-target switch clips; the static bank (power check) cannot
    always: it has to explain the whole path by one goal, so at the switch its posterior lags by many frames."""
    cond = sweep.condition("simple/switch")
    targets, clips = sweep.make_clips(cond, 3, seed=0)
    z = torch.stack([c.z for c in clips])
    bank = sweep.ideal_observer(cond, targets, z.shape[1]).run({"z": z}).marginal("i").numpy()
    static = msp.exact(reaching.build(targets)).run({"z": z}).marginal("i").numpy()
    lags = []
    for b, clip in enumerate(clips):
        assert bank[b, -1, clip.final_goal] > 0.99
        lead = {name: leaders(post[b], 0.7) for name, post in (("bank", bank), ("static", static))}
        first = {name: sweep.response_frame(lead[name], clip.final_goal, 5, clip.switch_frame) for name in lead}
        assert first["bank"] is not None
        lags.append((first["static"] or z.shape[1]) - first["bank"])
    assert min(lags) >= 0 and max(lags) > 0


def test_in_process_sweep_table():
    rows = sweep.sweep(**TINY, workers=0, progress=False)
    assert len(rows) == 2 * 2 * 2 * 2   # condition x method x seed x threshold (one particle count)
    keys = {(r["condition"], r["method"], r["seed"], r["threshold"]) for r in rows}
    assert len(keys) == len(rows)
    for row in rows:
        assert 0.0 <= row["accuracy"] <= 1.0 and 0.0 <= row["decided_fraction"] <= 1.0
        assert row["particles"] == (0 if row["method"] == "ideal" else 40)
        assert math.isnan(row["active_fraction_at_20"]) == (row["method"] == "ideal")
        if row["method"] == "smc":
            assert 0.0 < row["active_fraction_at_20"] <= 1.0


def test_write_table(tmp_path):
    rows = [{"condition": "simple/no-switch", "threshold": 0.7, "mean_response_ms": math.nan, "seed": np.int64(1)}]
    csv_path, json_path = sweep.write_table(rows, tmp_path, meta={"seeds": [1]})
    assert csv_path.read_text().splitlines()[0] == "condition,threshold,mean_response_ms,seed"
    assert json.loads(json_path.read_text())["meta"] == {"seeds": [1]}


@pytest.mark.filterwarnings("ignore::ResourceWarning")
@pytest.mark.filterwarnings("ignore:.*[Pp]ort.*:UserWarning")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_dask_cluster_gives_the_process_pool_numbers():
    """Acceptance: a sweep on a real dask.distributed.LocalCluster gives the same numbers as the process pool."""
    distributed = pytest.importorskip("distributed")

    local = sweep.sweep(**TINY, workers=1, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) \
            as cluster, distributed.Client(cluster) as client:
        on_client = sweep.sweep(**TINY, scheduler=client, progress=False)
        by_address = sweep.sweep(**{**TINY, "seeds": [1]}, scheduler=cluster.scheduler_address, progress=False)
    assert numbers(on_client) == numbers(local)
    assert numbers(by_address) == numbers([r for r in local if r["seed"] == 1])


def test_difference_pairs_the_clips_where_both_responded():
    first = {"response_frames": {"0.7": [10, None, 12, 8]}}
    second = {"response_frames": {"0.7": [9, 5, None, 6]}}
    diff = sweep.difference(first, second)["0.7"]
    assert diff["paired_clips"] == 2 and diff["mean_frames"] == 1.5 and diff["mean_ms"] == 60.0
    assert diff["sem_ms"] == pytest.approx(20.0)       # sd of (40, 80) ms is 28.28, over sqrt(2)
    assert math.isnan(sweep.difference({"response_frames": {"0.7": [None]}},
                                       {"response_frames": {"0.7": [3]}})["0.7"]["mean_ms"])


def test_correct_rate_follows_the_goal_of_each_frame():
    # One clip: goal 0 for 6 frames, then goal 1; the posterior decides 0 at frame 4 and 1 at frame 10.
    posterior = np.array([[0.9, 0.1]] * 6 + [[0.1, 0.9]] * 6)[None]
    goals = [np.array([0] * 6 + [1] * 6)]
    rate = sweep.correct_rate(posterior, goals, 0.7)
    assert rate == [0.0] * 4 + [1.0] * 2 + [0.0] * 4 + [1.0] * 2


def test_sweep_command_writes_the_table(tmp_path, capsys):
    from motorsim_ppl.cli import main

    argv = ["sweep", "--conditions", "simple/no-switch", "--particles", "30", "--seeds", "0", "--clips", "1",
            "--thresholds", "0.7", "--workers", "0", "--out", str(tmp_path)]
    assert main(argv) == 0
    table = json.loads((tmp_path / "sweep.json").read_text())
    assert [row["method"] for row in table["rows"]] == ["smc", "ideal"] and table["meta"]["seeds"] == [0]
    assert (tmp_path / "sweep.csv").read_text().startswith("condition,particles,threshold,method,seed")
    assert "2 rows" in capsys.readouterr().out


def test_module_doctest():
    import doctest

    assert doctest.testmod(sweep, raise_on_error=False).failed == 0
