"""The airplane's robust oracle (Eqn. 3): its fallback to a subset of the samples, control margin."""

import numpy as np
import pytest

from domains.airplane.oracle import AirplaneOracle
from toil.domain import Task
from toil.errors import ConfigError
from toil.settings import local_trajectories
from toil.types import OracleFailure


def _task(gains, true_index=0):
    samples = np.column_stack([np.full(len(gains), 15.0), np.asarray(gains, float)])
    return Task(params=samples[true_index].copy(), condition=np.array([1.0]), posterior_samples=samples)


@pytest.fixture(scope="module")
def dropping_oracle(airplane):
    return AirplaneOracle(airplane, robust_samples=3, n_retries=0, robust_max_dropped=1, robust_max_iter=150)


def test_sample_subsets_drop_the_most_sluggish_gain_first(airplane):
    oracle = AirplaneOracle(airplane, n_retries=0, robust_max_dropped=1)
    samples = _task([1.0, 0.4, 1.6, 0.8, 1.2]).posterior_samples
    subsets = [s.tolist() for s in oracle.sample_subsets(samples)]
    assert subsets == [[0, 1, 2, 3, 4], [0, 2, 3, 4], [0, 1, 3, 4]]
    two = AirplaneOracle(airplane, n_retries=0, robust_max_dropped=2)
    assert [s.tolist() for s in two.sample_subsets(samples)][3:] == [[0, 2, 4], [0, 3, 4], [0, 1, 3]]
    strict = AirplaneOracle(airplane, n_retries=0)  # the constructor's default keeps Eqn. 3 as it is
    assert [s.tolist() for s in strict.sample_subsets(samples)] == [[0, 1, 2, 3, 4]]


@pytest.mark.slow
def test_no_plan_for_every_sample_falls_back_to_the_rest_and_names_the_dropped(airplane, dropping_oracle):
    # a gain of 0.03 cannot turn the plane around the first obstacle: no shared plan exists
    task = _task([1.0, 0.03, 1.1], true_index=0)
    traj = dropping_oracle.solve(airplane.x0, task)
    assert traj, getattr(traj, "reason", "")
    assert traj.info["dropped_samples"] == [1]
    kept = task.posterior_samples[[0, 2]]
    np.testing.assert_array_equal(traj.info["posterior_samples"], kept)
    assert [a["samples"] for a in traj.info["attempts"]] == [[0, 1, 2], [0, 2]]
    for sample in kept:  # verified under every kept sample with the fine simulator
        assert airplane.judge_plan(airplane.x0, traj.controls, traj.durations, sample)[0] == "goal"
    parts = local_trajectories(traj)  # local controllers only for samples the plan was verified on
    assert [p.params[1] for p in parts] == [1.0, 1.1]


@pytest.mark.slow
def test_without_the_fallback_the_same_task_is_a_failure(airplane):
    strict = AirplaneOracle(airplane, robust_samples=3, n_retries=0, robust_max_iter=150)
    result = strict.solve(airplane.x0, _task([1.0, 0.03, 1.1]))
    assert isinstance(result, OracleFailure) and "no robust plan" in result.reason
    assert len(result.info["attempts"]) == 1


def test_a_feasible_task_keeps_every_sample(airplane, dropping_oracle):
    traj = dropping_oracle.solve(airplane.x0, _task([0.9, 1.0, 1.1]))
    assert traj and traj.info["dropped_samples"] == []
    assert len(local_trajectories(traj)) == 3


def test_control_margin_bounds_the_robust_plan(airplane):
    oracle = AirplaneOracle(airplane, robust_samples=3, n_retries=0, robust_u_margin=0.7)
    traj = oracle.solve(airplane.x0, _task([0.9, 1.0, 1.1]))
    assert traj, getattr(traj, "reason", "")
    assert np.abs(traj.controls).max() <= 0.7 * airplane.u_max + 1e-9
    for sample in traj.info["posterior_samples"]:  # the NLP's own bound, not a clip that would break the plan
        assert airplane.judge_plan(airplane.x0, traj.controls, traj.durations, sample)[0] == "goal"


@pytest.mark.parametrize("key, value", [("robust_max_dropped", -1), ("robust_max_dropped", 1.5),
                                        ("robust_u_margin", 0.0), ("robust_u_margin", 1.2)])
def test_bad_robust_option_is_a_config_error(airplane, key, value):
    with pytest.raises(ConfigError, match=f"oracle.{key}"):
        AirplaneOracle(airplane, **{key: value})
