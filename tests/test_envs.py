"""toil.envs (docs/interop.md): every domain and setting as a Gymnasium environment that passes
gymnasium's own checker and replays exactly under a seed; a trained generator scored by SB3's
`evaluate_policy` exactly as TOIL scores it; a run's oracle plans as a Minari dataset that loads
back equal to the run's arrays; algo=sb3 as a row."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import HAS_HAND, one_error_line, run_script

gym = pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")
pytest.importorskip("minari")

import toil.envs as envs  # noqa: E402  (registers the ids)
from toil.cli import saved_run_config  # noqa: E402

IDS = [pytest.param(i, marks=pytest.mark.skipif("manip" in i and not HAS_HAND, reason="needs the manip extra"))
       for i in envs.env_ids()]


def offers_an_environment(ident) -> bool:
    """Whether the id's domain has what an environment needs: a goal distance and a control box."""
    from toil.cli import build_domain
    from toil.domain import ActionBox, ControlBox, GoalDistance

    domain = build_domain(envs.compose_config(ident.split("/")[1].rsplit("-", 2)[0], "observable"))
    return isinstance(domain, GoalDistance) and isinstance(domain, (ControlBox, ActionBox))


@pytest.mark.parametrize("ident", IDS)
def test_every_domain_and_setting_passes_gymnasiums_checker(ident):
    from gymnasium.utils.env_checker import check_env

    from toil.errors import ConfigError

    if not offers_an_environment(ident):  # one clear line naming the missing capability
        with pytest.raises(ConfigError, match="GoalDistance|ActionBox"):
            gym.make(ident)
        return
    env = gym.make(ident)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    base = env.unwrapped
    assert obs.shape == (base.state_dim + base.condition_dim,)
    np.testing.assert_array_equal(obs[:base.state_dim], base.domain.x0)
    if ident.endswith("-partial-v0"):  # the policy sees o, never alpha
        assert not np.array_equal(obs[base.state_dim:], info["params"][list(base.domain.observed_param_indices)])


def _episodes(env, seed, n, rng):
    out = []
    obs, info = env.reset(seed=seed)
    for _ in range(n):
        episode = [obs, info["params"]]
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1.2, 1.2, env.action_space.shape)
                                                                * env.action_space.high)
            episode += [obs, reward, terminated, truncated, info["outcome"]]
            done = terminated or truncated
        out.append(episode)
        obs, info = env.reset()
    return out


@pytest.mark.parametrize("ident", ["toil/airplane-observable-v0", "toil/airplane-partial-v0",
                                   "toil/quadrotor-partial-v0"])
def test_seeding_reproduces_episodes_exactly(ident):
    first = _episodes(gym.make(ident), 11, 3, np.random.default_rng(0))
    again = _episodes(gym.make(ident), 11, 3, np.random.default_rng(0))
    other = _episodes(gym.make(ident), 12, 3, np.random.default_rng(0))
    for a, b in zip(first, again):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    assert not np.array_equal(first[0][1], other[0][1])  # another seed, another task


def test_the_reward_is_progress_with_a_failure_penalty_and_the_judge_ends_episodes():
    env = envs.make_env("airplane", "observable")
    obs, info = env.reset(seed=0)
    box = env.action_space
    # straight ahead into the first obstacle: progress until the judge calls the collision
    total, outcome, steps = 0.0, None, 0
    while outcome is None:
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.5]))
        total, steps = total + reward, steps + 1
        outcome = info["outcome"] if terminated or truncated else None
    assert outcome == "collision" and terminated and not info["is_success"]
    progress = (env.distance_scale - env.domain.goal_distance(env._state)) / env.distance_scale
    assert total == pytest.approx(progress - env.failure_penalty)
    # an action outside the box is clipped to it, never an invalid control
    env.reset(seed=0)
    _, _, terminated, _, info = env.step(box.high * 10)
    assert info["outcome"] != "invalid"
    # the step budget truncates: a timeout, no penalty
    short = envs.make_env("airplane", "observable", overrides=["max_steps=2"])
    short.reset(seed=0)
    short.step(np.array([0.0, 0.1]))
    _, reward, terminated, truncated, info = short.step(np.array([0.0, 0.1]))
    assert truncated and not terminated and info["outcome"] == "timeout" and reward > 0


def test_bad_instances_and_missing_capabilities_are_one_clear_error():
    from toil.errors import ConfigError

    with pytest.raises(ConfigError, match="instances"):
        envs.make_env("airplane", "observable", instances="test")
    env = envs.make_env("airplane", "observable", instances="dev", overrides=["n_test=3"])
    with pytest.raises(ConfigError, match=r"options.instance.*\[0, 2\]"):
        env.reset(options={"instance": 3})


# -- a trained generator as a policy, and its oracle plans as a dataset ------------------------------
def _train(tmp_path_factory, name, *overrides):
    run_dir = tmp_path_factory.mktemp(name)
    out = run_script("train.py", f"hydra.run.dir={run_dir}", "n_val=5", *overrides, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return run_dir


@pytest.fixture(scope="module")
def observable_run(tmp_path_factory):
    return _train(tmp_path_factory, "observable", "n_train=3", "n_test=8", "algo.max_passes=1")


@pytest.fixture(scope="module")
def partial_run(tmp_path_factory):  # the reported partial rule: stateful (sticky, progress, identify)
    return _train(tmp_path_factory, "partial", "setting=partial", "n_train=2", "n_test=5",
                  "setting.n_samples=3")


def _sb3_score(run_dir):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    cfg = saved_run_config(run_dir)
    env = envs.env_from_config(cfg, instances=True)  # the run's own test instances, in order
    outcomes = []

    def record(local, _):
        if local["done"]:
            outcomes.append(bool(local["info"]["is_success"]))
    returns, lengths = evaluate_policy(envs.GeneratorPolicy.load(run_dir), Monitor(env), n_eval_episodes=cfg.n_test,
                                       deterministic=True, return_episode_rewards=True, callback=record)
    return outcomes, lengths


@pytest.mark.slow
@pytest.mark.parametrize("which", ["observable_run", "partial_run"])
def test_sb3_evaluate_policy_scores_a_generator_as_toil_does(which, request):
    run_dir = request.getfixturevalue(which)
    outcomes, lengths = _sb3_score(run_dir)
    saved = np.load(run_dir / "rollouts.npz")
    assert outcomes == saved["success"].tolist()  # instance by instance, the same verdict
    assert lengths == saved["n_steps"].tolist()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert np.mean(outcomes) == metrics["success_rate"]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["observable_run", "partial_run"])
def test_minari_dataset_of_the_oracle_plans_loads_back_equal_to_the_run(which, request, tmp_path, monkeypatch):
    import minari

    from toil.cli import build_domain
    from toil.envs.minari_export import export_oracle_dataset, oracle_plans
    from toil.learners.tvlqr import tvlqr_gains
    from toil.settings import feedback_param_indices

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    run_dir = request.getfixturevalue(which)
    export_oracle_dataset(run_dir, dataset_id="toil/test/oracle-v0")
    dataset = minari.load_dataset("toil/test/oracle-v0")
    cfg = saved_run_config(run_dir)
    domain = build_domain(cfg)
    plans = oracle_plans(run_dir)
    assert dataset.total_episodes == len(plans) >= 1
    dx = domain.state_dim
    for episode, (call, traj, event) in zip(dataset.iterate_episodes(), plans):
        n = len(episode.actions)
        assert 1 <= n <= len(traj.durations)
        np.testing.assert_array_equal(episode.actions[:, :-1], traj.controls[:n])  # the plan's own knots
        np.testing.assert_array_equal(episode.actions[:, -1], traj.durations[:n])
        np.testing.assert_array_equal(episode.observations[0, :dx], event["x0"])
        np.testing.assert_allclose(episode.observations[:, :dx], traj.states[:n + 1], rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(episode.observations[:, dx:], np.broadcast_to(traj.condition, (n + 1, len(traj.condition))))
        assert episode.terminations[-1] and not episode.terminations[:-1].any()  # a verified plan ends at the goal
        assert episode.rewards[-1] > 0.9  # ... with the goal bonus
        np.testing.assert_array_equal(episode.infos["alpha"], np.broadcast_to(event["params"], (n + 1, len(event["params"]))))
        gains = tvlqr_gains(domain, traj, feedback_param_indices(domain, cfg.setting.name))
        np.testing.assert_array_equal(episode.infos["gain"][:n], gains[:n])
        np.testing.assert_array_equal(episode.infos["knot"], np.arange(n + 1))


# -- algo=sb3 as a row ------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("agent", ["PPO", "SAC"])
def test_sb3_row_trains_evaluates_and_saves_its_curve(agent, tmp_path):
    small = (["+algo.hyperparameters.learning_starts=32", "+algo.hyperparameters.batch_size=32"] if agent == "SAC"
             else ["+algo.hyperparameters.n_steps=64", "+algo.hyperparameters.batch_size=32"])
    out = run_script("train.py", "algo=sb3", f"algo.agent={agent}", "algo.total_timesteps=128", "algo.curve_every=64",
                     *small, "n_test=3", f"hydra.run.dir={tmp_path}", timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["algo"] == "sb3" and metrics["oracle_calls"] == 0 and metrics["n_test"] == 3
    assert metrics["env_steps"] >= 128 and metrics["sb3_stopped_by"] == "steps"
    assert metrics["policy_path"] == f"sb3_{agent.lower()}" and metrics["sb3_hyperparameters_source"].startswith("rl-")
    curve = json.loads((tmp_path / "training_curve.json").read_text())["points"]
    assert [p["env_steps"] for p in curve][:2] == [64, 128] and all(p["episodes"] > 0 for p in curve)
    assert (tmp_path / "sb3_model.zip").is_file()
    saved = np.load(tmp_path / "rollouts.npz")  # the same test instances as every row
    from toil.cli import make_tasks, build_domain

    cfg = saved_run_config(tmp_path)
    tasks = make_tasks(build_domain(cfg), cfg)[2]
    np.testing.assert_array_equal(saved["params"], np.stack([t.params for t in tasks]))


@pytest.mark.slow
def test_sb3_row_refuses_an_unknown_agent_in_one_line(tmp_path):
    out = run_script("train.py", "algo=sb3", "algo.agent=PPO2", f"hydra.run.dir={tmp_path}", timeout=300)
    line = one_error_line(out)
    assert "algo.agent" in line and "PPO" in line and "SAC" in line
