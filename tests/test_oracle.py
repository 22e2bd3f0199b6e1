import numpy as np
import pytest

from domains.airplane.oracle import AirplaneOracle
from toil.domain import Task
from toil.errors import ConfigError
from toil.types import OracleFailure


@pytest.mark.parametrize("v", [5.0, 17.0, 30.0])
def test_solution_resimulated_reaches_the_goal(airplane, oracle, v):
    traj = oracle.solve(airplane.x0, Task(np.array([v, 1.0]), np.array([v])))
    assert traj, getattr(traj, "reason", "")
    status, fine, knots = airplane.judge_plan(airplane.x0, traj.controls, traj.durations, traj.params)
    assert status == "goal"
    np.testing.assert_allclose(knots, traj.states)
    assert np.all(np.abs(traj.controls) <= airplane.u_max)
    assert traj.horizon == 20


def test_solves_from_a_mid_rollout_state_reusing_the_built_nlp(airplane, oracle):
    solver = oracle._solver
    x = np.array([0.5, 30.0, -0.05, 0.05])
    traj = oracle.solve(x, Task(np.array([12.0, 1.0]), np.array([12.0])))
    assert traj and oracle._solver is solver
    np.testing.assert_allclose(traj.states[0], x)


def test_infeasible_problem_is_a_failure_not_a_trajectory(airplane):
    tight = AirplaneOracle(airplane, time_bounds=(0.1, 0.2), n_retries=1, max_cpu_time=2.0)
    result = tight.solve(airplane.x0, Task(np.array([10.0, 1.0]), np.array([10.0])))
    assert isinstance(result, OracleFailure) and not result
    assert len(result.info["attempts"]) == 2


def test_bad_oracle_option_is_a_config_error(airplane):
    with pytest.raises(ConfigError, match="oracle.n_knots"):
        AirplaneOracle(airplane, n_knots=2)
