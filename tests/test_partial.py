"""The partially observable setting: tasks, the robust oracle (Eqn. 3), and a tiny end-to-end run."""

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from conftest import run_script
from domains.airplane.oracle import AirplaneOracle
from toil.domain import PartiallyObservableDomain, Task
from toil.errors import ConfigError
from toil.generator import ControllerSpec, FeatureScaler, TrajectoryGenerator, build_local_controller
from toil.rollout import rollout
from toil.settings import (feedback_param_indices, local_trajectories, sample_partial_tasks,
                           sample_tasks)
from toil.types import OracleFailure

ROOT = Path(__file__).resolve().parent.parent
PARTIAL = OmegaConf.create({"name": "partial", "n_samples": 3})


@pytest.fixture(scope="module")
def robust_oracle(airplane):
    return AirplaneOracle(airplane, robust_samples=3)


@pytest.fixture(scope="module")
def partial_tasks(airplane):
    return sample_partial_tasks(airplane, 3, 3, np.random.default_rng(0))


# -- tasks: what the policy sees -----------------------------------------------------------
def test_partial_task_conditions_on_the_observation_only(airplane, partial_tasks):
    assert isinstance(airplane, PartiallyObservableDomain)
    for task in partial_tasks:
        assert task.condition.shape == (1,) and airplane.mass_range[0] <= task.condition[0] <= airplane.mass_range[1]
        assert task.posterior_samples.shape == (3, 2)
        # simulated with one of the samples the robust oracle sees; the gain is not in the condition
        assert any(np.array_equal(task.params, s) for s in task.posterior_samples)
        assert not np.isin(task.params[1], task.condition)
        np.testing.assert_array_equal(task.posterior_samples[:, 0], airplane.partial_speed)


def test_policy_receives_the_observation_and_cannot_tell_two_gains_apart(airplane):
    seen = []

    def spy(state, condition, step):
        seen.append(np.array(condition))
        return None, None, None

    o = np.array([1.2])
    light, heavy = Task(np.array([15.0, 0.5]), o), Task(np.array([15.0, 1.5]), o)
    for task in (light, heavy):
        rollout(airplane, spy, task, 3)
    assert all(np.array_equal(c, o) for c in seen)
    assert np.array_equal(airplane.features(airplane.x0, light.condition), airplane.features(airplane.x0, heavy.condition))


def test_posterior_is_positive_mass_dependent_and_uncertain(airplane):
    rng = np.random.default_rng(1)
    light = airplane.sample_posterior(np.array([0.5]), 4000, rng)[:, 1]
    heavy = airplane.sample_posterior(np.array([2.0]), 4000, rng)[:, 1]
    assert np.all(light > 0) and np.all(heavy > 0)
    assert np.median(light) == pytest.approx(airplane.gain_scale / 0.5, rel=0.03)
    assert np.median(heavy) == pytest.approx(airplane.gain_scale / 2.0, rel=0.03)
    assert np.std(np.log(heavy)) == pytest.approx(airplane.gain_log_std, rel=0.05)


def partial_domains():
    from test_domain_conformance import all_domains

    return [d for d in all_domains() if isinstance(d, PartiallyObservableDomain)]


@pytest.mark.parametrize("domain", partial_domains(), ids=lambda d: d.name)
def test_partial_domain_conforms(domain):
    o = np.atleast_1d(domain.sample_observation(np.random.default_rng(0)))
    samples = domain.sample_posterior(o, 4, np.random.default_rng(0))
    assert o.ndim == 1 and samples.shape == (4, len(domain.param_names)) and np.all(np.isfinite(samples))
    a = sample_partial_tasks(domain, 2, 4, np.random.default_rng(3))
    b = sample_partial_tasks(domain, 2, 4, np.random.default_rng(3))  # randomness is passed in
    np.testing.assert_array_equal(a[1].posterior_samples, b[1].posterior_samples)
    assert domain.features(np.stack([domain.x0] * 2), a[0].condition).shape[0] == 2


def test_setting_decides_tasks_and_feedback_parameters(airplane):
    observable = OmegaConf.create({"name": "observable"})
    assert feedback_param_indices(airplane, "observable") == (0,)
    assert feedback_param_indices(airplane, "partial") == ()
    assert sample_tasks(airplane, observable, 2, np.random.default_rng(0))[0].posterior_samples is None
    assert sample_tasks(airplane, PARTIAL, 2, np.random.default_rng(0))[0].posterior_samples.shape == (3, 2)
    from toil.config_schema import validate_node

    with pytest.raises(ConfigError, match="setting.n_samples"):
        validate_node("setting", {"name": "partial", "n_samples": 0})


# -- the robust oracle ----------------------------------------------------------------------------
@pytest.mark.slow
def test_robust_plan_shares_controls_and_succeeds_on_every_sample(airplane, robust_oracle, partial_tasks):
    task = partial_tasks[0]
    traj = robust_oracle.solve(airplane.x0, task)
    assert traj, getattr(traj, "reason", "")
    assert traj.controls.shape == (20, 1) and np.allclose(traj.durations, traj.durations[0])
    sample_states = np.asarray(traj.info["sample_states"])
    assert sample_states.shape == (3, 21, 4)
    for sample, states in zip(task.posterior_samples, sample_states):  # one shared plan, re-simulated
        status, _, knots = airplane.judge_plan(airplane.x0, traj.controls, traj.durations, sample)
        assert status == "goal"
        np.testing.assert_allclose(knots, states)
    # the gains differ, so the same controls give different paths
    assert np.abs(sample_states[0] - sample_states[1]).max() > 0.1
    np.testing.assert_array_equal(traj.condition, task.condition)


@pytest.mark.slow
def test_robust_nlp_is_built_once_and_reused(airplane, robust_oracle, partial_tasks):
    problem = robust_oracle.robust_problem(3)
    robust_oracle.solve(np.array([-1.0, 10.0, 0.1, 0.0]), partial_tasks[1])
    assert robust_oracle.robust_problem(3) is problem


@pytest.mark.slow
def test_robust_plan_that_fails_a_sample_when_resimulated_is_a_failure(airplane, partial_tasks):
    from domains.airplane.domain import AirplaneDomain

    judge = AirplaneDomain(obstacles=airplane.obstacles.tolist())
    oracle = AirplaneOracle(judge, robust_samples=3, n_retries=0)
    # an obstacle the NLP was built without: the re-simulation must catch what the plan hits
    judge.obstacles = np.vstack([judge.obstacles, [[0.0, 50.0, 6.0], [0.0, 30.0, 6.0], [0.0, 70.0, 6.0]]])
    result = oracle.solve(judge.x0, partial_tasks[0])
    assert isinstance(result, OracleFailure) and not result
    assert "fail on sample" in result.reason and "collision" in result.reason


@pytest.mark.slow
def test_infeasible_robust_problem_is_a_failure(airplane, partial_tasks):
    tight = AirplaneOracle(airplane, time_bounds=(0.1, 0.2), n_retries=0, robust_samples=3)
    result = tight.solve(airplane.x0, partial_tasks[0])
    assert isinstance(result, OracleFailure) and result.info["robust"]
    assert "no robust plan" in result.reason


def test_observable_tasks_still_take_the_single_sample_path(airplane, robust_oracle):
    traj = robust_oracle.solve(airplane.x0, Task(np.array([17.0, 1.0]), np.array([17.0])))
    assert traj and "robust" not in traj.info


def test_a_robust_plan_gives_one_local_trajectory_per_sample(airplane, robust_oracle, partial_tasks):
    task = partial_tasks[0]
    traj = robust_oracle.solve(airplane.x0, task)
    parts = local_trajectories(traj)
    assert len(parts) == 3
    for part, sample in zip(parts, task.posterior_samples):
        np.testing.assert_array_equal(part.controls, traj.controls)  # the shared plan
        np.testing.assert_array_equal(part.params, sample)
        np.testing.assert_array_equal(part.condition, task.condition)  # o, never alpha
        status, _, knots = airplane.judge_plan(airplane.x0, part.controls, part.durations, sample)
        assert status == "goal"
        np.testing.assert_allclose(knots, part.states)
    single = robust_oracle.solve(airplane.x0, Task(np.array([17.0, 1.0]), np.array([17.0])))
    assert local_trajectories(single) == [single]


def test_local_controllers_of_robust_plans_use_no_parameter_feedback(airplane, robust_oracle, partial_tasks):
    trajs = [p for task in partial_tasks[:2] for p in local_trajectories(robust_oracle.solve(airplane.x0, task))]
    scaler = FeatureScaler().fit(np.vstack([airplane.features(t.states, t.condition) for t in trajs]))
    spec = ControllerSpec("tvlqr", None, True)
    fb = feedback_param_indices(airplane, "partial")
    gen = TrajectoryGenerator(airplane, scaler, 0.2, spec, fb)
    for t in trajs:
        gen.add(build_local_controller(airplane, t, scaler, spec, fb))
    assert gen.controllers[0].gains.shape == (20, 2, 4)  # state feedback only: no alpha column
    # on its own task (simulated with one of its samples) the generator flies the robust plan
    r = rollout(airplane, lambda s, c, k: gen.act(s, c), partial_tasks[0], 40)
    assert r.success and np.all(r.covered[:r.n_steps])


# -- end to end -----------------------------------------------------------------------------------
def run(script, *args):
    return run_script(script, *args, timeout=900)


TINY_PARTIAL = ["setting=partial", "n_train=3", "n_test=3", "n_val=3", "oracle.n_retries=0"]  # one attempt per call: fast


@pytest.fixture(scope="module")
def partial_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("partial_run")
    res = run("train.py", f"hydra.run.dir={out}", *TINY_PARTIAL)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


@pytest.mark.slow
def test_tiny_partial_run_writes_observations_and_the_outside_check_agrees(partial_run):
    m = json.loads((partial_run / "metrics.json").read_text())
    assert m["setting"] == "partial" and m["n_test"] == 3 and m["oracle_calls"] >= 3
    z = np.load(partial_run / "rollouts.npz", allow_pickle=False)
    assert z["observations"].shape == (3, 1) and z["speed"].shape == (3,) and z["gain"].shape == (3,)
    np.testing.assert_array_equal(z["observations"], z["condition"])
    assert np.all(z["speed"] == 15.0) and len(set(z["gain"].tolist())) == 3
    check = run("check_rollouts.py", str(partial_run))
    assert check.returncode == 0 and "3/3 verdicts agree" in check.stdout, check.stdout + check.stderr


@pytest.mark.slow
def test_evaluate_redraws_the_same_partial_test_instances(partial_run, tmp_path):
    res = run("evaluate.py", f"run_dir={partial_run}", f"out_dir={tmp_path}")
    assert res.returncode == 0, res.stderr[-2000:]
    a, b = np.load(partial_run / "rollouts.npz"), np.load(tmp_path / "rollouts.npz")
    for key in ("observations", "gain", "states", "success"):
        np.testing.assert_array_equal(a[key], b[key])


@pytest.mark.slow
def test_partial_trajopt_is_judged_on_the_same_instances(partial_run, tmp_path):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "setting=partial", "algo=trajopt", "n_test=3")
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((tmp_path / "metrics.json").read_text())["online_oracle_calls"] == 3
    mine, toil = np.load(tmp_path / "rollouts.npz"), np.load(partial_run / "rollouts.npz")
    for key in ("observations", "speed", "gain"):  # same o and the same sampled alpha
        np.testing.assert_array_equal(mine[key], toil[key])
    check = run("check_rollouts.py", str(tmp_path))
    assert check.returncode == 0 and "3/3 verdicts agree" in check.stdout, check.stdout + check.stderr


@pytest.mark.parametrize("override, key", [
    ("domain.mass_range=[-1,2]", "domain.mass_range"),
    ("domain.mass_range=[0,2]", "domain.mass_range"),
    ("setting.n_samples=0", "setting.n_samples"),
    ("domain.gain_log_std=-0.1", "domain.gain_log_std"),
    ("domain.partial_speed=0", "domain.partial_speed"),
])
def test_bad_partial_input_stops_before_any_oracle_call(tmp_path, override, key):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "setting=partial", override)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "oracle").exists()
