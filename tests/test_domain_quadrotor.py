"""The planar quadrotor (domains/quadrotor): dynamics, judge, oracle, validation."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from domains.quadrotor.domain import QuadrotorDomain
from toil.errors import ConfigError
from toil.rollout import plan_policy, rollout

ROOT = Path(__file__).resolve().parent.parent
CONFIG = {k: v for k, v in yaml.safe_load((ROOT / "conf" / "domain" / "quadrotor.yaml").read_text()).items()
          if k != "_target_"}


@pytest.fixture(scope="module")
def quad():
    return QuadrotorDomain(**CONFIG)


@pytest.fixture(scope="module")
def oracle(quad):
    from domains.quadrotor.oracle import QuadrotorOracle

    return QuadrotorOracle(quad)


def test_hover_thrust_holds_altitude_and_wind_pushes_sideways(quad):
    mass = 1.2
    hover = np.full(2, 0.5 * mass * quad.gravity)
    res = quad.step(quad.x0, hover, 0.5, np.array([mass, 0.02, 0.0]))
    assert res.status is None
    np.testing.assert_allclose(res.next_state, quad.x0, atol=1e-12)
    windy = quad.step(quad.x0, hover, 0.5, np.array([mass, 0.02, 2.0])).next_state
    assert windy[3] > 0 and windy[0] > 0 and abs(windy[1] - quad.x0[1]) < 1e-12  # drag towards the wind
    still_air = QuadrotorDomain(**{**CONFIG, "drag": 0.0})  # 10% short of hover: falls at 0.1 g
    low = still_air.step(quad.x0, 0.9 * hover, 0.5, np.array([mass, 0.02, 0.0])).next_state
    np.testing.assert_allclose(low[1] - quad.x0[1], -0.5 * 0.1 * quad.gravity * 0.25, rtol=1e-9)


def test_differential_thrust_rotates_and_tilts_the_thrust(quad):
    mass, inertia, dt = 1.0, 0.02, 0.3
    u = np.array([4.0, 5.0])  # right rotor stronger: counter-clockwise
    x = quad.step(quad.x0, u, dt, np.array([mass, inertia, 0.0])).next_state
    alpha = quad.arm * (u[1] - u[0]) / inertia
    np.testing.assert_allclose(x[5], alpha * dt, rtol=1e-12)  # theta is quadratic in time: RK4 exact
    np.testing.assert_allclose(x[2], 0.5 * alpha * dt ** 2, rtol=1e-12)
    assert x[3] < 0  # positive theta tilts the thrust towards -x


def test_step_batch_and_step_many_equal_step(quad):
    rng = np.random.default_rng(3)
    states = np.column_stack([rng.uniform(0, 1, 5), rng.uniform(1, 2, 5), rng.normal(0, 0.2, (5, 4))])
    controls = rng.uniform(2, 8, (5, 2))
    durations = rng.uniform(0.05, 0.2, 5)
    params = np.column_stack([rng.uniform(0.5, 1.5, 5), rng.uniform(0.01, 0.04, 5), rng.uniform(-3, 3, 5)])
    many = quad.step_many(states, controls, durations, list(params))
    for b in range(5):
        one = quad.step(states[b], controls[b], durations[b], params[b])
        batch = quad.step_batch(states[b:b + 1], controls[b:b + 1], durations[b:b + 1], params[b:b + 1],
                                quad.n_substeps(durations[b]))
        np.testing.assert_array_equal(many[b].next_state, one.next_state)
        assert many[b].status == one.status
        np.testing.assert_allclose(batch[0], one.next_state, rtol=0, atol=1e-12)


def test_the_judge_sees_obstacles_ground_walls_and_bad_thrust(quad):
    p = np.array([1.0, 0.02, 0.0])
    ox, oz, r = quad.obstacles[0]
    towards = np.array([ox - r - 0.3, oz, 0.0, 3.0, 0.0, 0.0])  # 0.3 m short, 3 m/s straight at it
    hover = np.full(2, 0.5 * quad.gravity)
    assert quad.step(towards, hover, 0.05, p).status is None
    assert quad.step(towards, hover, 0.2, p).status == "collision"
    # the first event wins: a path through the goal disk ends there
    assert quad.judge_points(np.array([quad.goal, [ox, oz]]))[0] == "goal"
    assert quad.judge_points(np.array([[ox, oz], quad.goal]))[0] == "collision"
    falling = np.array([0.0, 0.05, 0.0, 0.0, -1.0, 0.0])
    assert quad.step(falling, np.zeros(2), 0.1, p).status == "collision"  # the ground
    assert quad.judge_points(np.array([[quad.world[1] + 0.1, 2.0]]))[0] == "out_of_bounds"
    for bad in ([-0.1, 5.0], [5.0, quad.u_max + 0.1], [np.nan, 1.0]):
        assert quad.step(quad.x0, np.array(bad), 0.1, p).status == "invalid"
    u, dt = quad.clip_control(np.array([-1.0, quad.u_max + 5]), 1.0, 0.2)
    np.testing.assert_array_equal(u, [0.0, quad.u_max])
    assert dt == pytest.approx(0.3)


def test_a_graze_between_substep_points_is_a_collision():
    quad = QuadrotorDomain(**{**CONFIG, "obstacles": [[3.0, 1.0, 0.05]]})
    # 10 m/s: substep points 0.2 m apart skip the 0.1 m obstacle; the Hermite points do not
    x = np.array([2.9, 1.0, 0.0, 10.0, 0.0, 0.0])
    points = quad._integrate(x, np.full(2, 0.5 * quad.gravity), 0.02, np.array([1.0, 0.02, 0.0]), 1)[:, 0]
    assert quad.judge_points(points[:, :2])[0] is None
    assert quad.step(x, np.full(2, 0.5 * quad.gravity), 0.02, np.array([1.0, 0.02, 0.0])).status == "collision"


def test_oracle_plans_succeed_under_the_true_dynamics_and_fail_for_a_far_alpha(quad, oracle):
    light, heavy = np.array([0.55, 0.015, -2.0]), np.array([1.45, 0.035, 2.0])
    plans = {}
    for name, params in (("light", light), ("heavy", heavy)):
        from toil.domain import Task

        task = Task(params=params, condition=params)
        plan = oracle.solve(quad.x0, task)
        assert plan, plan
        assert plan.controls.shape == (oracle.N, 2) and plan.states.shape == (oracle.N + 1, 6)
        assert np.all(plan.controls >= 0) and np.all(plan.controls <= quad.u_max)
        r = rollout(quad, plan_policy(plan.controls, plan.durations), task, 40)
        assert r.success and r.outcome == "goal"
        plans[name] = plan
    # the light body's thrusts drop the heavy body; the heavy one's overshoot with the light one
    assert quad.judge_plan(quad.x0, plans["light"].controls, plans["light"].durations, heavy)[0] != "goal"
    assert quad.judge_plan(quad.x0, plans["heavy"].controls, plans["heavy"].durations, light)[0] != "goal"


def test_oracle_replans_from_a_mid_flight_state(quad, oracle):
    from toil.domain import Task

    params = np.array([1.0, 0.02, 1.0])
    x = np.array([1.0, 2.3, 0.1, 1.5, 0.3, 0.0])
    plan = oracle.solve(x, Task(params=params, condition=params))
    assert plan and np.array_equal(plan.states[0], x)
    assert quad.judge_plan(x, plan.controls, plan.durations, params)[0] == "goal"


def test_robust_plan_reaches_the_goal_under_every_posterior_sample(quad, oracle):
    from toil.domain import Task
    from toil.settings import local_trajectories

    rng = np.random.default_rng(0)
    o = np.array([0.8])
    samples = quad.sample_posterior(o, 2, rng)
    assert np.all(samples[:, 0] > quad.body_mass) and np.all(samples[:, 1:] == [quad.partial_inertia, quad.partial_wind])
    plan = oracle.solve(quad.x0, Task(params=samples[1], condition=o, posterior_samples=samples))
    assert plan and plan.info["robust"]
    for s in samples:
        assert quad.judge_plan(quad.x0, plan.controls, plan.durations, s)[0] == "goal"
    assert len(local_trajectories(plan)) == 2


def test_an_impossible_goal_is_a_failure_not_a_plan(quad):
    from domains.quadrotor.oracle import QuadrotorOracle
    from toil.domain import Task

    walled = QuadrotorDomain(**{**CONFIG, "obstacles": [[4.0, 2.5, 2.4]], "goal": [8.0, 2.5]})
    tight = QuadrotorOracle(walled, n_knots=6, n_retries=0, max_iter=50)
    params = np.array([1.45, 0.03, 0.0])
    result = tight.solve(walled.x0, Task(params=params, condition=params))
    assert not result and "no verified plan" in result.reason


def test_oracle_options_and_its_domain_are_checked(quad, oracle):
    from domains.airplane.domain import AirplaneDomain
    from domains.quadrotor.oracle import QuadrotorOracle

    with pytest.raises(ConfigError, match="oracle.n_knots"):
        QuadrotorOracle(quad, n_knots=1)
    assert oracle.with_knots(oracle.n_knots) is oracle
    short = oracle.with_knots(4)
    assert short.n_knots == 4 and short.thrust_margin == oracle.thrust_margin
    with pytest.raises(ConfigError, match="oracle.thrust_margin"):
        QuadrotorOracle(quad, thrust_margin=0.6)
    with pytest.raises(ConfigError, match="oracle.time_bounds"):
        QuadrotorOracle(quad, time_bounds=[2.0, 1.0])
    with pytest.raises(ConfigError, match="serves domain=quadrotor only"):
        QuadrotorOracle(AirplaneDomain())
    assert isinstance(AirplaneDomain(), QuadrotorOracle.domain_type) is False
    assert isinstance(quad, QuadrotorOracle.domain_type)


@pytest.mark.parametrize("kwargs, key", [
    ({"goal_radius": 0}, "domain.goal_radius"),
    ({"obstacles": [[0.0, 1.0, 0.5]]}, r"domain.obstacles\[0\]"),   # covers the start
    ({"obstacles": [[8.0, 2.0, 0.3]]}, r"domain.obstacles\[0\]"),   # overlaps the goal
    ({"obstacles": [[1.0, 2.0]]}, "domain.obstacles"),
    ({"goal": [9.8, 2.5]}, "domain.goal"),                          # the disk leaves the world
    ({"mass_range": [1.0, 0.5]}, "domain.mass_range"),
    ({"u_max": 8.0}, "domain.u_max"),                               # cannot lift the heaviest body
    ({"payload_log_std": -0.1}, "domain.payload_log_std"),
    ({"lqr_r": [1.0, 1.0]}, "domain.lqr_r"),
    ({"max_substep": 0.1}, "domain.max_substep"),
    ({"world": [5.0, 1.0, 5.0]}, "domain.world"),
])
def test_bad_configuration_is_a_config_error_naming_the_key(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        QuadrotorDomain(**{**CONFIG, **kwargs})


def test_a_bad_domain_key_stops_the_run_with_one_line_and_exit_2(tmp_path, capsys):
    """What scripts/train.py does with it (toil.cli.prepare), in-process: no oracle is built."""
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR, prepare

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["domain=quadrotor", "domain.u_max=8"])
    with pytest.raises(SystemExit) as stop:
        prepare(cfg, tmp_path / "run")
    assert stop.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "domain.u_max=8" in lines[0] and "hover thrust" in lines[0]
