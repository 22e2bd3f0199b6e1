import numpy as np
import pytest

from domains.airplane.fast_oracle import WarmStartAirplaneOracle
from toil.errors import ConfigError


@pytest.fixture(scope="module")
def warm(airplane):
    return WarmStartAirplaneOracle(airplane)


def test_warm_started_plans_are_verified_and_stored(airplane, warm):
    tasks = airplane.sample_tasks(4, np.random.default_rng(7))
    plans = [warm.solve(airplane.x0, t) for t in tasks]
    assert all(plans) and warm.n_stored == 4
    assert warm.n_warm_solves >= 3  # every solve after the first started from a stored one
    for plan, task in zip(plans, tasks):
        verdict, _, knots = airplane.judge_plan(airplane.x0, plan.controls, plan.durations, task.params)
        assert verdict == "goal"
        np.testing.assert_allclose(knots, plan.states)
        assert plan.info["attempts"][0].get("warm") or plan.info["attempts"][0].get("warm_status") or plan is plans[0]


def test_remembered_training_trajectory_seeds_a_warm_start(airplane, warm, small_trajectories):
    fresh = WarmStartAirplaneOracle(airplane, remember=False)
    assert fresh.remember_trajectory(small_trajectories[0]) and fresh.n_stored == 1
    task = airplane.sample_tasks(1, np.random.default_rng(11))[0]
    plan = fresh.solve(airplane.x0, task)
    assert plan and fresh.n_warm_solves == 1 and fresh.n_stored == 1


def test_bad_options_are_config_errors(airplane):
    with pytest.raises(ConfigError, match="oracle.mu_init"):
        WarmStartAirplaneOracle(airplane, mu_init=0)
