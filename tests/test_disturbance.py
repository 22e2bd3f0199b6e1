"""Run-time disturbances (`domain.disturbance`, docs/robustness.md): drawing, level 0, validation,
the rollout plumbing every algorithm goes through, the outside checker's replay, robustness.py.

The airplane carries most tests (cheap); the hand gets the drawing, the bit-for-bit level 0, a
disturbed step and the checker's replay of a short disturbed rollout.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import ROOT, check, needs_hand, run_script
from toil.controllers import ControllerSpec
from toil.domain import Disturbance, RunTimeDisturbances
from toil.errors import ConfigError
from toil.evaluation import save_rollouts
from toil.generator import FeatureScaler, TrajectoryGenerator, build_local_controller
from toil.streams import Stream
from toil.rollout import disturb_tasks, generator_policy, plan_policy, rollout, rollout_batch

def tvlqr_generator(domain, trajectories):
    spec = ControllerSpec("tvlqr", None, True)
    trajs = [t for t in trajectories if t]
    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajs]))
    gen = TrajectoryGenerator(domain, scaler, 0.5, spec, (0,))
    for t in trajs:
        gen.add(build_local_controller(domain, t, scaler, spec, (0,)))
    return gen


@pytest.fixture(scope="module")
def gusty(airplane):
    return airplane.at_disturbance_level(1.0)


def same_rollout(a, b):
    for key in ("states", "controls", "durations", "selected", "covered"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert (a.outcome, a.n_steps, a.success) == (b.outcome, b.n_steps, b.success)


# -- drawing ----------------------------------------------------------------------------------
def test_same_seed_same_realisation_and_instances_differ(gusty):
    tasks = gusty.sample_tasks(3, np.random.default_rng(0))
    a, b = disturb_tasks(gusty, tasks, 1, 20), disturb_tasks(gusty, tasks, 1, 20)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.disturbance.shocks, y.disturbance.shocks)
    assert not np.array_equal(a[0].disturbance.shocks, a[1].disturbance.shocks)
    other_seed = disturb_tasks(gusty, tasks, 2, 20)
    assert not np.array_equal(a[0].disturbance.shocks, other_seed[0].disturbance.shocks)
    # instance i's own stream, whatever else was drawn before: [seed, Stream.TEST_DISTURBANCE, i]
    own = gusty.draw_disturbance(np.random.default_rng([1, Stream.TEST_DISTURBANCE, 2]), 20)
    np.testing.assert_array_equal(own.shocks, a[2].disturbance.shocks)
    assert a[0].disturbance.shocks.shape == (20, gusty.shock_dim)


def test_levels_share_their_random_numbers(airplane):
    rng = lambda: np.random.default_rng([1, Stream.TEST_DISTURBANCE, 0])  # noqa: E731
    one = airplane.at_disturbance_level(1.0).draw_disturbance(rng(), 10).shocks
    half = airplane.at_disturbance_level(0.5).draw_disturbance(rng(), 10).shocks
    np.testing.assert_allclose(half, 0.5 * one, rtol=1e-12, atol=1e-15)


def test_every_algorithm_meets_the_same_shocks(gusty, small_trajectories):
    """Two different policies on the same disturbed task: the rows they both ran are the task's."""
    task = disturb_tasks(gusty, gusty.sample_tasks(1, np.random.default_rng(5)), 1, 30)[0]
    plan = small_trajectories[0]
    open_loop = rollout(gusty, plan_policy(plan.controls, plan.durations), task, 30)
    closed = rollout(gusty, generator_policy(tvlqr_generator(gusty, small_trajectories)), task, 30)
    for r in (open_loop, closed):
        n = r.n_steps
        np.testing.assert_array_equal(r.shocks[:n], task.disturbance.shocks[:n])
        assert not r.shocks[n:].any()
        np.testing.assert_array_equal(r.states[0], task.disturbance.start)


# -- level 0 is the undisturbed run, bit for bit ------------------------------------------------
def test_level_zero_draws_nothing(airplane):
    tasks = airplane.sample_tasks(2, np.random.default_rng(0))
    assert airplane.disturbance_level == 0.0
    assert all(t.disturbance is None for t in disturb_tasks(airplane, tasks, 1, 10))


def test_a_zero_level_realisation_gives_the_undisturbed_rollout_bit_for_bit(airplane, small_trajectories):
    zero = airplane.at_disturbance_level(0.0)
    gen = tvlqr_generator(airplane, small_trajectories)
    for task in airplane.sample_tasks(3, np.random.default_rng(4)):
        d = zero.draw_disturbance(np.random.default_rng(7), 40)
        assert not d.shocks.any() and np.array_equal(d.start, airplane.x0)
        disturbed = type(task)(params=task.params, condition=task.condition, disturbance=d)
        plan = small_trajectories[1]
        same_rollout(rollout(airplane, plan_policy(plan.controls, plan.durations), task, 40),
                     rollout(zero, plan_policy(plan.controls, plan.durations), disturbed, 40))
        same_rollout(rollout(airplane, generator_policy(gen), task, 40),
                     rollout(zero, generator_policy(gen), disturbed, 40))


@needs_hand
def test_hand_level_zero_is_bit_for_bit_and_level_one_disturbs():
    from domains.manip.domain import ManipDomain
    from domains.manip.model import OBJ_POS

    hand = ManipDomain()
    task = hand.sample_tasks(1, np.random.default_rng(3))[0]
    zero = hand.draw_disturbance(np.random.default_rng(1), 5)
    assert np.array_equal(zero.start, hand.x0) and not zero.shocks.any()
    u, dt = hand.clip_control(hand.x0[-14:] + 0.05, 0.3, 0.3)
    a, b = hand.step(hand.x0, u, dt, task.params), hand.step_disturbed(hand.x0, u, dt, task.params, zero.shocks[0])
    assert np.array_equal(a.next_state, b.next_state) and a.status == b.status
    one = hand.at_disturbance_level(1.0)
    d = one.draw_disturbance(np.random.default_rng(1), 5)
    assert np.abs(d.start[OBJ_POS][:2]).max() > 0 and np.all(d.shocks[:, -2:] == d.shocks[0, -2:])
    c = one.step_disturbed(d.start, u, dt, task.params, d.shocks[0])
    assert c.status != "invalid" and not np.array_equal(c.next_state, a.next_state)
    # a target on its limit plus noise saturates instead of becoming invalid
    low = hand.control_box()[0, :-1]
    assert one.step_disturbed(hand.x0, low, dt, task.params, -np.abs(d.shocks[0])).status != "invalid"


# -- config validation --------------------------------------------------------------------------
@pytest.mark.parametrize("node, key", [({"level": -1.0}, "level"), ({"level": "high"}, "level"),
                                       ({"level": float("nan")}, "level"), ({"wind_std": -0.1}, "wind_std"),
                                       ({"gust_correlation": 1.0}, "gust_correlation"), ({"gust": 1.0}, "gust"),
                                       ({"level": True}, "level")])
def test_bad_airplane_disturbance_is_a_config_error(node, key):
    from domains.airplane.domain import AirplaneDomain

    with pytest.raises(ConfigError, match=f"domain.disturbance.{key}"):
        AirplaneDomain(disturbance=node)


@needs_hand
@pytest.mark.parametrize("node, key", [({"level": -0.5}, "level"), ({"pose_std": 0.5}, "pose_std"),
                                       ({"friction_log_std": "x"}, "friction_log_std"), ({"wind": 1}, "wind")])
def test_bad_hand_disturbance_is_a_config_error(node, key):
    from domains.manip.domain import ManipDomain

    with pytest.raises(ConfigError, match=f"domain.disturbance.{key}"):
        ManipDomain(disturbance=node)


def test_bad_level_on_the_command_line_is_one_line_and_exit_2(tmp_path):
    out = run_script("train.py", "domain.disturbance.level=-2", f"hydra.run.dir={tmp_path / 'run'}", timeout=120)
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "domain.disturbance.level" in lines[0] and "-2" in lines[0], out.stderr


def test_bad_robustness_option_is_one_line_and_exit_2():
    out = run_script("robustness.py", "robustness.levels=[-1]", timeout=60)
    assert out.returncode == 2 and "robustness.levels" in out.stderr and len(out.stderr.strip().splitlines()) == 1


# -- the rollout plumbing -------------------------------------------------------------------------
def test_disturbed_rollout_starts_at_its_start_and_steps_with_its_shocks(gusty, small_trajectories):
    task = gusty.sample_tasks(1, np.random.default_rng(6))[0]
    start = gusty.x0 + np.array([0.5, 0.0, 0.0, 0.0])
    shocks = gusty.draw_disturbance(np.random.default_rng(2), 30).shocks
    disturbed = type(task)(params=task.params, condition=task.condition,
                           disturbance=Disturbance(start=start, shocks=shocks))
    plan = small_trajectories[2]
    r = rollout(gusty, plan_policy(plan.controls, plan.durations), disturbed, 30)
    np.testing.assert_array_equal(r.states[0], start)
    x = start
    for t in range(r.n_steps):  # each step is step_disturbed with that step's row
        x = gusty.step_disturbed(x, r.controls[t], r.durations[t], task.params, shocks[t]).next_state
        np.testing.assert_array_equal(x, r.states[t + 1])
    plain = rollout(gusty, plan_policy(plan.controls, plan.durations), task, 30)
    assert not np.array_equal(plain.states, r.states) and plain.shocks is None
    with pytest.raises(ValueError, match="shock rows"):
        rollout(gusty, plan_policy(plan.controls, plan.durations), disturbed, 31)


def test_rollout_batch_equals_one_by_one_under_disturbances(gusty, small_trajectories):
    gen = tvlqr_generator(gusty, small_trajectories)
    tasks = disturb_tasks(gusty, gusty.sample_tasks(4, np.random.default_rng(9)), 1, 30)
    single = [rollout(gusty, generator_policy(gen), t, 30) for t in tasks]
    for a, b in zip(single, rollout_batch(gusty, gen, tasks, 30)):
        same_rollout(a, b)
        np.testing.assert_array_equal(a.shocks, b.shocks)


def test_test_tasks_carry_disturbances_and_training_tasks_never(tmp_path):
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR, build_domain, make_tasks

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["domain.disturbance.level=0.5", "n_train=2", "n_val=2", "n_test=3"])
    domain = build_domain(cfg)
    assert isinstance(domain, RunTimeDisturbances) and domain.disturbance_level == 0.5
    train, val, test = make_tasks(domain, cfg)
    assert all(t.disturbance is None for t in train + val)
    assert all(t.disturbance is not None and len(t.disturbance.shocks) == cfg.max_steps for t in test)


def test_trajopt_plans_from_the_disturbed_start(gusty, oracle):
    from toil.algorithms.trajopt import run_trajopt
    from toil.oracle_store import OracleLedger

    task = gusty.sample_tasks(1, np.random.default_rng(2))[0]
    start = gusty.x0 + np.array([1.0, 0.0, 0.0, 0.0])
    shocks = np.zeros((40, gusty.shock_dim))
    disturbed = type(task)(params=task.params, condition=task.condition,
                           disturbance=Disturbance(start=start, shocks=shocks))
    ledger = OracleLedger(oracle=oracle)
    r = run_trajopt(gusty, ledger, [disturbed], 40)[0]
    np.testing.assert_array_equal(r.states[0], start)
    assert r.success  # a plan from the start it met, with no shock, succeeds


def test_oracle_answers_may_be_reused_across_levels(tmp_path):
    """A run at another disturbance level asked the same oracle questions: `reuse_oracle_from`
    accepts it (no oracle answer depends on domain.disturbance)."""
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR, check_same_oracle

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        mine = compose("config", overrides=["domain.disturbance.level=1.0"])
        theirs = compose("config", overrides=["domain.disturbance.level=0.0"])
        other_domain = compose("config", overrides=["domain.goal_radius=3.0"])
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "config.yaml").write_text(yaml.safe_dump(dict(
        __import__("omegaconf").OmegaConf.to_container(theirs, resolve=True))))
    check_same_oracle(mine, tmp_path / "a")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "config.yaml").write_text(yaml.safe_dump(dict(
        __import__("omegaconf").OmegaConf.to_container(other_domain, resolve=True))))
    with pytest.raises(ConfigError, match="goal_radius"):
        check_same_oracle(mine, tmp_path / "b")


# -- the outside checker replays a disturbed rollout ----------------------------------------------
def write_run(path: Path, domain_cfg: dict, domain, rollouts):
    path.mkdir(parents=True)
    (path / "config.yaml").write_text(yaml.safe_dump({"domain": domain_cfg, "setting": {"name": "observable"}}))
    save_rollouts(path / "rollouts.npz", domain, rollouts)


def tampered(src: Path, dst: Path, key: str, change) -> Path:
    import shutil

    shutil.copytree(src, dst)
    data = dict(np.load(src / "rollouts.npz", allow_pickle=False))
    data[key] = change(data[key].copy())
    np.savez_compressed(dst / "rollouts.npz", **data)
    return dst


def airplane_cfg(level):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from toil.cli import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"domain.disturbance.level={level}"])
    return OmegaConf.to_container(cfg.domain, resolve=True)


def test_checker_replays_disturbed_airplane_rollouts(tmp_path, small_trajectories):
    from toil.cli import instantiate_checked

    cfg = airplane_cfg(2.0)
    domain = instantiate_checked(__import__("omegaconf").OmegaConf.create(cfg))
    tasks = disturb_tasks(domain, domain.sample_tasks(6, np.random.default_rng(11)), 1, 40)
    gen = tvlqr_generator(domain, small_trajectories)
    runs = [rollout(domain, generator_policy(gen), t, 40) for t in tasks]
    assert any(r.success for r in runs)  # a disturbed success is re-checked, not only failures
    write_run(tmp_path / "run", cfg, domain, runs)
    out = check(tmp_path / "run")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "6/6 verdicts agree (run-time disturbances replayed)" in out.stdout
    # without the shocks the replay is the undisturbed flight, which ends elsewhere
    calm = tampered(tmp_path / "run", tmp_path / "calm", "shocks", lambda s: 0 * s)
    out = check(calm)
    assert out.returncode == 1 or "max knot position difference 0" not in out.stdout
    diff = float(out.stdout.split("max knot position difference ")[1].split()[0])
    assert diff > 1e-2


def test_checker_keeps_undisturbed_runs_as_they_were(tmp_path, airplane, small_trajectories):
    gen = tvlqr_generator(airplane, small_trajectories)
    runs = [rollout(airplane, generator_policy(gen), t, 40) for t in airplane.sample_tasks(3, np.random.default_rng(1))]
    write_run(tmp_path / "run", airplane_cfg(0.0), airplane, runs)
    assert "shocks" not in np.load(tmp_path / "run" / "rollouts.npz").files
    out = check(tmp_path / "run")
    assert out.returncode == 0 and "3/3 verdicts agree (outside" in out.stdout, out.stdout + out.stderr


@needs_hand
def test_checker_replays_a_disturbed_hand_rollout(tmp_path):
    from omegaconf import OmegaConf

    from domains.manip.domain import ManipDomain
    from toil.oracle_store import OracleLedger  # noqa: F401 (the oracle is too slow here: a fixed plan instead)

    with open(ROOT / "conf" / "domain" / "manip.yaml") as f:
        cfg = yaml.safe_load(f)
    cfg["disturbance"]["level"] = 1.0
    cfg["hold_s"] = 0.2
    domain = ManipDomain(**{k: v for k, v in cfg.items() if k != "_target_"})
    task = domain.sample_tasks(1, np.random.default_rng(0))[0]
    tasks = disturb_tasks(domain, [task, task], 1, 4)
    home = domain.x0[-14:]
    controls = np.array([home + d for d in (0.02, 0.04, 0.01)])
    controls = np.array([domain.clip_control(u, 0.3, 0.3)[0] for u in controls])
    runs = [rollout(domain, plan_policy(controls, np.full(3, 0.3)), t, 4) for t in tasks]
    write_run(tmp_path / "run", {**cfg, "disturbance": dict(cfg["disturbance"])}, domain, runs)
    out = check(tmp_path / "run")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2/2 verdicts agree" in out.stdout and "max knot state difference 0.00e+00" in out.stdout
    # the replay uses the stored target noise: remove it and the knot states differ
    calm = tampered(tmp_path / "run", tmp_path / "calm", "shocks", lambda s: 0 * s)
    assert "max knot state difference 0.00e+00" not in check(calm).stdout
    del OmegaConf


# -- robustness.py end to end ---------------------------------------------------------------------
@pytest.mark.slow
def test_robustness_end_to_end_tiny(tmp_path):
    run = tmp_path / "rob"
    out = run_script("robustness.py", "n_train=2", "n_test=3", "n_val=2", "algo.max_passes=0", "robustness.levels=[0,1]",
                     "robustness.n_online=1", "robustness.replan_every=10", f"hydra.run.dir={run}", timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    rows = json.loads((run / "robustness.json").read_text())
    assert [(r["level"], r["method"]) for r in rows] == [(lv, m) for lv in (0.0, 1.0)
                                                          for m in ("toil", "nearest", "trajopt", "mpc")]
    for r in rows:
        for key in ("domain", "setting", "test_seed", "level", "method", "n_test", "n_success", "success_ci",
                    "command"):
            assert key in r
        assert r["n_test"] == (1 if r["method"] in ("trajopt", "mpc") else 3)
        assert r["success_ci"][0] <= r["n_success"] / r["n_test"] <= r["success_ci"][1]
        assert (r["p_vs_toil"] is None) == (r["method"] == "toil")
    assert (run / "robustness.png").is_file() and "| 1 | mpc |" in (run / "robustness.md").read_text()
    # the level-1 rows were re-checked from the outside
    for method in ("toil", "nearest", "mpc"):
        out = check(run / "level1" / method)
        assert out.returncode == 0 and "run-time disturbances replayed" in out.stdout, out.stdout + out.stderr
    # an online row's generation time is its solves: MPC solved at least once per episode
    mpc = next(r for r in rows if r["level"] == 1.0 and r["method"] == "mpc")
    assert mpc["online_solves"] >= 1 and mpc["generation_time_s"] >= mpc["solve_time_s"] * 0.5


def test_training_meets_disturbances_only_when_asked(tmp_path):
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR, build_domain, make_tasks

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["train_disturbance_level=2.0", "n_train=2", "n_val=2", "n_test=2"])
    domain = build_domain(cfg)
    assert domain.disturbance_level == 0.0
    train, val, test = make_tasks(domain, cfg)
    assert all(t.disturbance is None for t in test)  # the test level is domain.disturbance.level
    trained = domain.at_disturbance_level(2.0)
    for tasks, stream, seed in ((train, Stream.TRAIN_DISTURBANCE, cfg.seed), (val, Stream.VAL_DISTURBANCE, cfg.seed)):
        for i, t in enumerate(tasks):
            own = trained.draw_disturbance(np.random.default_rng([seed, stream, i]), cfg.max_steps)
            np.testing.assert_array_equal(t.disturbance.shocks, own.shocks)
    from toil.config_schema import validate_run_config

    for bad in (-1.0, "x", True):
        with pytest.raises(ConfigError, match="train_disturbance_level"):
            validate_run_config({"train_disturbance_level": bad})


def test_initial_plans_start_where_a_disturbed_training_task_starts(airplane, oracle):
    from types import SimpleNamespace

    from toil.algorithms.supervised import initial_trajectories
    from toil.oracle_store import OracleLedger

    task = airplane.sample_tasks(1, np.random.default_rng(3))[0]
    start = airplane.x0 + np.array([0.8, 0.0, 0.0, 0.0])
    moved = type(task)(params=task.params, condition=task.condition,
                       disturbance=Disturbance(start=start, shocks=np.zeros((40, airplane.shock_dim))))
    trajs = initial_trajectories(SimpleNamespace(ledger=OracleLedger(oracle=oracle), domain=airplane, train_tasks=[moved]))
    np.testing.assert_array_equal(trajs[0].states[0], start)
