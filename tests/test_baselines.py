"""Baselines (supervised, DAgger, nearest) and the side-by-side benchmark, at tiny sizes."""

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import run_script
from toil.algorithms.nearest import NearestPlanPolicy
from toil.types import Trajectory

ROOT = Path(__file__).resolve().parent.parent


def run(script, *args):
    return run_script(script, *args, timeout=900)


def test_nearest_picks_the_plan_with_the_nearest_condition():
    plans = [Trajectory(np.zeros((2, 4)), np.zeros((1, 1)), np.ones(1), np.array([v, 1.0]), np.array([v]))
             for v in (5.0, 10.0, 20.0)]
    policy = NearestPlanPolicy(plans)
    assert policy.plan_for(np.array([11.0])).condition[0] == 10.0
    assert policy.plan_for(np.array([100.0])).condition[0] == 20.0



def test_the_tables_policy_looks_up_at_step_0_and_replays_that_plan():
    plans = [Trajectory(np.zeros((3, 4)), np.full((2, 1), v), np.array([0.1, 0.2]), np.array([v, 1.0]), np.array([v]))
             for v in (5.0, 10.0, 20.0)]
    policy = NearestPlanPolicy(plans).policy()
    x = np.zeros(4)
    u, dt, _ = policy(x, np.array([11.0]), 0)
    assert u[0] == 10.0 and dt == 0.1
    u, dt, _ = policy(x, np.array([100.0]), 1)  # later steps replay the plan chosen at step 0
    assert u[0] == 10.0 and dt == 0.2
    assert policy(x, np.array([11.0]), 2)[0] is None  # past the plan's end: nothing to apply
    assert policy(x, np.array([100.0]), 0)[0][0] == 20.0  # a new episode looks up again

def test_a_baseline_given_toils_answers_uses_each_it_can_and_counts_them(tmp_path):
    """algo.answers_from: the table holds every plan TOIL's oracle solved from the start (not the
    mid-rollout one), the regressor every plan; both count TOIL's calls (a failure included) and
    charge their solve time."""
    import json as _json
    from types import SimpleNamespace

    from omegaconf import OmegaConf

    from toil.algorithms.supervised import given_answers
    from toil.oracle_store import save_trajectory

    folder = tmp_path / "toil" / "oracle"
    x0, elsewhere = np.zeros(4), np.array([0.5, 3.0, 0.1, 0.0])
    for call, (start, reason) in enumerate(((x0, "initial"), (x0, "failure"), (elsewhere, "uncovered"))):
        plan = Trajectory(np.vstack([start, start]), np.zeros((1, 1)), np.ones(1), np.array([5.0 + call, 1.0]),
                          np.array([5.0 + call]))
        save_trajectory(folder / f"{call:04d}.npz", plan, {"event": {"call": call, "reason": reason, "x0": start.tolist(),
                                                                     "params": [5.0 + call, 1.0], "ok": True, "time_s": 2.0}})
    (folder / "failures.jsonl").write_text(_json.dumps({"call": 3, "reason": "initial", "x0": x0.tolist(),
                                                        "params": [9.0, 1.0], "ok": False, "time_s": 1.0,
                                                        "failure": "no plan"}) + "\n")
    ctx = SimpleNamespace(cfg=OmegaConf.create({"algo": {"answers_from": str(tmp_path / "toil")}}),
                          domain=SimpleNamespace(x0=x0))
    table, calls, time_s = given_answers(ctx, whole_plans=True)
    assert [t.condition[0] for t in table] == [5.0, 6.0] and (calls, time_s) == (4, 7.0)
    regressor_data, calls, _ = given_answers(ctx, whole_plans=False)
    assert len(regressor_data) == 3 and calls == 4


@pytest.mark.slow
def test_supervised_makes_only_the_initial_oracle_calls(tmp_path):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "algo=supervised", "n_train=3", "n_test=2", "n_val=2")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["algo"] == "supervised" and m["oracle_calls"] == 3 and m["n_pairs"] == 3 * 20


@pytest.mark.slow
def test_dagger_labels_every_visited_state_with_an_oracle_call(tmp_path):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "algo=dagger", "n_train=2", "n_test=2", "n_val=2",
              "algo.iterations=1", "max_steps=25")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    labels = [json.loads(line) for line in (tmp_path / "oracle" / "failures.jsonl").read_text().splitlines()] \
        if (tmp_path / "oracle" / "failures.jsonl").exists() else []
    saved = len(list((tmp_path / "oracle").glob("*.npz")))
    assert m["oracle_calls"] == saved + len(labels) == m["oracle_failures"] + saved
    assert m["oracle_calls"] > 2 + 10  # the 2 initial calls and at least one label per visited step
    assert m["n_pairs"] == 2 * 20 + (m["oracle_calls"] - 2 - m["oracle_failures"])


@pytest.mark.slow
def test_dagger_rolls_out_a_random_subset_of_tasks_when_asked(tmp_path):
    common = ["algo=dagger", "n_train=4", "n_test=1", "n_val=1", "algo.iterations=1", "max_steps=25"]
    res = run("train.py", f"hydra.run.dir={tmp_path / 'one'}", *common, "algo.tasks_per_iteration=1")
    assert res.returncode == 0, res.stderr[-3000:]
    events = [json.loads(str(np.load(f)["meta"]))["event"] for f in (tmp_path / "one" / "oracle").glob("*.npz")]
    labelled = {e["task_index"] for e in events if e["reason"] == "dagger_label"}
    assert len(labelled) == 1  # one task rolled out, every one of its steps labelled
    bad = run("train.py", f"hydra.run.dir={tmp_path / 'bad'}", *common, "algo.tasks_per_iteration=0")
    assert bad.returncode == 2 and "algo.tasks_per_iteration" in bad.stderr


@pytest.mark.slow
def test_benchmark_writes_tables_json_and_figure(tmp_path):
    res = run("benchmark.py", f"hydra.run.dir={tmp_path}", "n_train=3", "n_val=3", "n_test=3",
              "algo.iterations=1", "max_steps=25")
    assert res.returncode == 0, res.stderr[-3000:]
    results = json.loads((tmp_path / "benchmark.json").read_text())
    assert [r["algo"] for r in results] == ["trajopt", "toil", "dagger", "supervised", "nearest"]
    for r in results:
        for key in ("algo", "success_rate", "generation_time_s", "training_time_s", "oracle_calls"):
            assert key in r
        assert (tmp_path / r["algo"] / "rollouts.npz").is_file()
    md = (tmp_path / "benchmark.md").read_text()
    assert md.startswith("`python scripts/benchmark.py") and "McNemar p vs TOIL" in md and "nearest" in md
    for r in results:  # every row: its interval; every row but TOIL's: the paired test against it
        lo, hi = r["success_ci"]
        assert 0 <= lo <= r["success_rate"] <= hi <= 1 and len(r["instance_success"]) == r["n_test"] == 3
        assert ("p_vs_toil" in r) == (r["algo"] != "toil")
        if r["algo"] != "toil":
            assert 0 <= r["p_vs_toil"] <= 1
    assert (tmp_path / "success.png").stat().st_size > 1000
    # the table and the regressor are given TOIL's answers (its calls, their solve time charged);
    # DAgger reuses toil's initial answers (same training tasks), charged their time
    by_algo = {r["algo"]: r for r in results}
    assert by_algo["toil"]["oracle_calls_reused"] == 0
    for algo in ("supervised", "nearest"):
        assert by_algo[algo]["oracle_calls"] == by_algo["toil"]["oracle_calls"] >= 3
        assert 3 <= by_algo[algo]["oracle_answers_used"] <= by_algo[algo]["oracle_calls"]
        assert by_algo[algo]["training_time_s"] >= by_algo[algo]["oracle_solve_time_s"] > 0
    assert by_algo["dagger"]["oracle_calls_reused"] >= 3
    # the same test instances for every algorithm
    speeds = [np.load(tmp_path / r["algo"] / "rollouts.npz")["speed"] for r in results]
    for s in speeds[1:]:
        np.testing.assert_array_equal(s, speeds[0])


@pytest.mark.slow
def test_benchmark_rejects_algo_override(tmp_path):
    res = run("benchmark.py", f"hydra.run.dir={tmp_path}", "algo=toil")
    assert res.returncode == 2 and "benchmark_algos" in res.stderr


@pytest.mark.slow
def test_a_rows_config_error_is_one_line_and_exit_2(tmp_path):
    """A key an algorithm checks itself (a condition-weight list of the wrong length, refused by
    TOIL before its first oracle call) stops a benchmark as train.py stops: no traceback."""
    res = run("benchmark.py", f"hydra.run.dir={tmp_path}", "detector.condition_weight=[1,0.1]", "n_train=1",
              "n_val=1", "n_test=1", "benchmark_algos=[toil,nearest]")
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "detector.condition_weight" in lines[0] and "(1 here)" in lines[0]
    assert not list((tmp_path / "toil" / "oracle").glob("*.npz"))
