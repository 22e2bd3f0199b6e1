"""The hand-and-cylinder domain (domains/manip): model, physics, judge, oracle, CLI."""

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("cma")

from conftest import run_script  # noqa: E402
from domains.manip import judge as judging  # noqa: E402
from domains.manip import plans  # noqa: E402
from domains.manip.domain import ManipDomain  # noqa: E402
from domains.manip.model import CTRL, N_HAND, OBJ_POS, OBJ_QUAT, STATE_DIM  # noqa: E402
from toil.errors import ConfigError  # noqa: E402


@pytest.fixture(scope="module")
def domain():
    return ManipDomain()


def params(com, r=0.035, l=0.16):
    return np.array([*com, r, l])


def push(domain, p, **overrides):
    """The push family's quasi-static initial guess (with overrides), as a knot plan."""
    scene = domain.scene(p)
    z = plans.initial_guess("push", scene, p[None, :3], domain.hand.table_friction)
    values = {**plans.PUSH.physical(z), **overrides}
    return plans.push_plan(domain.x0, scene, values)


def test_mjcf_compiles_with_the_papers_hand(domain):
    model = domain.model_for(params([0.01, -0.005, 0.05]))
    assert (model.nq, model.nv, model.nu) == (21, 20, 14)  # 6 palm + 8 finger joints + free cylinder
    finger = [model.joint(i).name for i in range(model.njnt) if model.joint(i).name.startswith("f")]
    assert len(finger) == 8
    np.testing.assert_allclose(model.body("object").ipos, [0.01, -0.005, 0.05])
    assert model.body("object").mass[0] == pytest.approx(0.4)
    hand = [g for g in range(model.ngeom) if model.geom_contype[g] == 2]
    assert hand and all(model.geom_conaffinity[g] & 2 == 0 for g in hand)  # no hand self-collision
    assert domain.x0.shape == (STATE_DIM,) and np.all(domain.ranges[:, 0] < domain.ranges[:, 1])


def test_com_offset_changes_the_dynamics(domain):
    """The same push is safe for a low COM and tips a high one offset towards the push.

    Guards the 'simple body' trap: a COM that silently stays at the body frame would give
    both the same outcome."""
    low, high = params([0.02, 0.0, 0.01]), params([0.02, 0.0, 0.155])
    targets, durations = push(domain, low, height_frac=0.35, push_time=0.8, decel=0.5)
    verdict_low, fine_low, _ = domain.judge_plan(domain.x0, targets, durations, low)
    verdict_high, fine_high, _ = domain.judge_plan(domain.x0, targets, durations, high)
    assert verdict_low != verdict_high
    assert judging.tilt_deg(fine_high).max() > judging.tilt_deg(fine_low).max() + 5


def test_tall_push_tips_and_low_slow_push_succeeds(domain):
    p = params([0.01, 0.0, 0.08])
    assert domain.judge_plan(domain.x0, *push(domain, p), p)[0] == "goal"
    assert domain.judge_plan(domain.x0, *push(domain, p, height_frac=0.95), p)[0] == "tipped"


def _resting_at(domain, xy, tilt_deg=0.0):
    x = domain.x0.copy()
    x[OBJ_POS] = [xy[0], xy[1], 0.0]
    half = np.radians(tilt_deg) / 2
    x[OBJ_QUAT] = [np.cos(half), 0.0, np.sin(half), 0.0]
    return x


def test_judge_on_hand_made_cases(domain):
    tol = domain.tol
    assert judging.at_goal(_resting_at(domain, domain.goal + [0.01, 0.0]), domain.goal, tol)
    assert not judging.at_goal(_resting_at(domain, domain.goal + [0.03, 0.0]), domain.goal, tol)
    assert not judging.at_goal(_resting_at(domain, domain.goal, tilt_deg=15), domain.goal, tol)
    moving = _resting_at(domain, domain.goal)
    moving[21 + 14] = 0.2  # cylinder still sliding at 20 cm/s
    assert not judging.at_goal(moving, domain.goal, tol)
    path = np.stack([_resting_at(domain, (0, 0))] * 5)
    quiet = np.zeros((5, 12))
    assert judging.first_violation(path, quiet, tol, 0.5) == (None, -1)
    tipped = path.copy()
    tipped[3] = _resting_at(domain, (0, 0), tilt_deg=30)
    assert judging.first_violation(tipped, quiet, tol, 0.5) == ("tipped", 3)
    deep = quiet.copy()
    deep[2, judging.SENS_MIN_DIST] = -0.01
    assert judging.first_violation(path, deep, tol, 0.5) == ("collision", 2)
    pressing = quiet.copy()
    pressing[1, judging.SENS_TABLE_FORCE] = [0.0, 0.0, 40.0]
    assert judging.first_violation(path, pressing, tol, 0.5) == ("collision", 1)
    nan = path.copy()
    nan[4, 0] = np.nan
    assert judging.first_violation(nan, quiet, tol, 0.5) == ("invalid", 4)


def test_targets_outside_joint_limits_are_invalid(domain):
    p = params([0.0, 0.0, 0.08])
    bad = domain.x0[CTRL].copy()
    bad[7] = 3.0  # f1 proximal beyond its 2.4 rad limit
    assert domain.step(domain.x0, bad, 0.2, p).status == "invalid"
    u, dt = domain.clip_control(bad, 5.0, 0.5)
    assert domain.targets_valid(u) and dt == domain.dt_range[1]


def test_knot_by_knot_equals_one_run(domain):
    """Warm-starting is off, so (qpos, qvel, ctrl) is the whole state: replaying stored
    controls from stored states reproduces the path exactly."""
    p = params([0.01, 0.01, 0.1])
    targets, durations = push(domain, p)
    verdict, _, knots = domain.judge_plan(domain.x0, targets, durations, p)
    x = domain.x0
    for k in range(len(knots) - 1):
        result = domain.step(x, targets[k], durations[k], p)
        x = result.next_state
        np.testing.assert_array_equal(x, knots[k + 1])
    assert result.status == verdict == "goal"


def test_oracle_plan_succeeds_when_replayed_in_a_fresh_model():
    from domains.manip.oracle import ManipCMAOracle

    domain = ManipDomain()
    task = domain.sample_tasks(1, np.random.default_rng(3))[0]
    plan = ManipCMAOracle(domain, max_generations=3).solve(domain.x0, task)
    assert plan, plan
    fresh = ManipDomain()  # new compiled models from the stored parameters
    verdict, _, knots = fresh.judge_plan(fresh.x0, plan.controls, plan.durations, task.params)
    assert verdict == "goal"
    np.testing.assert_array_equal(knots, plan.states)
    assert plan.info["family"] in ("push", "lift")



@pytest.mark.parametrize("bad, valid", [(-0.001, "a non-negative number"), (0.035, r"\[0, 0\.035\)"),
                                        ("far", "a non-negative number"), (True, "a non-negative number")])
def test_com_margin_out_of_range_is_a_config_error(domain, bad, valid):
    """Its record says a distance (non-negative); below the cylinder's radius, the oracle with its domain."""
    from domains.manip.oracle import ManipCMAOracle

    with pytest.raises(ConfigError, match=rf"oracle\.com_margin.*{valid}"):
        ManipCMAOracle(domain, com_margin=bad)


def test_com_margin_exits_2_with_one_line(tmp_path):
    out = run_script("train.py", "domain=manip", "oracle.com_margin=-0.01", f"hydra.run.dir={tmp_path}/run",
                     timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: invalid oracle.com_margin=-0.01"), lines


def test_com_margin_neighbours_are_further_out_and_higher_within_the_clip(domain):
    from domains.manip.oracle import ManipCMAOracle
    from toil.domain import Task

    oracle = ManipCMAOracle(domain, com_margin=0.005)
    out, up = oracle.harder_neighbours(params([0.006, -0.008, 0.05]))
    np.testing.assert_allclose(out, params([0.009, -0.012, 0.05]))  # 1 cm from the axis -> 1.5 cm, same direction
    np.testing.assert_allclose(up, params([0.006, -0.008, 0.055]))
    rim, top = oracle.harder_neighbours(params([0.0, 0.032, 0.158]))
    np.testing.assert_allclose(rim[:2], [0.0, domain.com_clip * 0.035])  # never beyond the COMs tasks are drawn from
    assert top[2] == 0.16  # nor above the top
    beyond, _ = oracle.harder_neighbours(params([0.034, 0.0, 0.05]))  # a fixed COM outside the clip
    np.testing.assert_allclose(beyond[:2], [0.034, 0.0])  # is never moved inward
    axis, _ = oracle.harder_neighbours(params([0.0, 0.0, 0.08]))
    np.testing.assert_allclose(axis[:2], [0.005, 0.0])  # on the axis: towards the goal
    task = Task(params=params([0.006, -0.008, 0.05]), condition=np.array([0.006, -0.008, 0.05]))
    assert ManipCMAOracle(domain).samples_for(task).shape == (1, 5)  # the default: the task's own COM
    samples = oracle.samples_for(task)
    assert samples.shape == (3, 5) and np.array_equal(samples[0], task.params)


@pytest.mark.slow
def test_com_margin_plan_holds_for_its_neighbours_and_keeps_the_true_states(domain):
    """A plan solved with com_margin reaches the goal under the harder neighbours too; its knot
    states, params and condition are the true alpha's (the controller tracks the true path)."""
    from domains.manip.oracle import ManipCMAOracle

    task = domain.sample_tasks(1, np.random.default_rng(3))[0]
    oracle = ManipCMAOracle(domain, max_generations=4, com_margin=0.004)
    plan = oracle.solve(domain.x0, task)
    assert plan, plan
    assert plan.info["n_samples"] == 3 and not plan.info["robust"]
    for sample in oracle.samples_for(task):
        assert domain.judge_plan(domain.x0, plan.controls, plan.durations, sample)[0] == "goal"
    _, _, knots = domain.judge_plan(domain.x0, plan.controls, plan.durations, task.params)
    np.testing.assert_array_equal(knots, plan.states)
    assert np.array_equal(plan.params, task.params) and np.array_equal(plan.condition, task.condition)


def test_the_hands_default_is_the_adaptive_loop_with_a_margin_oracle():
    """`domain=manip` alone is the observable hand's tuned default (conf/tuned/manip_observable.yaml):
    the adaptive loop with oracle.com_margin, and the oracle it builds uses it; the partial hand's
    default oracle has no margin, and every key stays the user's to override."""
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR, build_domain, instantiate_checked

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["domain=manip"])
        partial = compose("config", overrides=["domain=manip", "setting=partial"])
        mine = compose("config", overrides=["domain=manip", "oracle.com_margin=0.0", "n_train=30", "learner=tvlqr"])
    assert (cfg.algo.coverage, cfg.algo.target_success, cfg.algo.max_oracle_calls, cfg.algo.call_from,
            cfg.n_train, cfg.learner.name) == ("adaptive", 0.97, 60, "x0", 10, "rf")
    oracle = instantiate_checked(cfg.oracle, domain=build_domain(cfg))
    assert oracle.com_margin == 0.005
    assert "com_margin" not in partial.oracle and partial.algo.coverage == "sequential"
    assert (mine.oracle.com_margin, mine.n_train, mine.learner.name) == (0.0, 30, "tvlqr")

def test_partial_observation_and_posterior(domain):
    rng = np.random.default_rng(0)
    o = domain.sample_observation(rng)
    assert domain.radius_range[0] <= o[0] <= domain.radius_range[1]
    assert domain.length_range[0] <= o[1] <= domain.length_range[1]
    s = domain.sample_posterior(o, 4000, rng)
    assert s.shape == (4000, 5) and np.all(s[:, 3:] == o)
    assert np.all(np.hypot(s[:, 0], s[:, 1]) <= domain.posterior_clip * o[0] + 1e-12)
    assert np.all((s[:, 2] >= 0) & (s[:, 2] <= o[1]))
    assert abs(np.median(s[:, 2]) - o[1] / 2) < 0.01 and abs(s[:, 0].mean()) < 0.002


def test_observable_com_is_uniform_over_the_volume(domain):
    coms = np.stack([t.condition for t in domain.sample_tasks(3000, np.random.default_rng(1))])
    rho = np.hypot(coms[:, 0], coms[:, 1])
    inner = domain.com_clip * domain.radius
    assert rho.max() <= inner and rho.max() > 0.98 * inner
    assert np.all((coms[:, 2] >= 0) & (coms[:, 2] <= domain.length))
    assert np.mean(rho < inner / np.sqrt(2)) == pytest.approx(0.5, abs=0.04)  # half the area


@pytest.mark.parametrize("fraction, stands", [(0.95, True), (1.0, False)])
def test_an_untouched_cylinder_stands_within_com_clip_and_tips_at_the_rim(domain, fraction, stands):
    """Why observable COMs stop at com_clip x r: on the rim (and at most angles from 0.985 r) MuJoCo's
    resting cylinder falls over by itself."""
    hold = np.repeat(domain.x0[None, :N_HAND], 3, axis=0)  # the hand stays home, far from the cylinder
    for phi in (0.0, 2.0, 4.0):
        p = params([fraction * 0.035 * np.cos(phi), fraction * 0.035 * np.sin(phi), 0.02])
        status, fine, _ = domain.judge_plan(domain.x0, hold, [1.0, 1.0, 1.0], p)
        assert (judging.tilt_deg(fine).max() < 2.0) == stands and (status != "tipped") == stands


@pytest.mark.parametrize("kwargs, key", [({"fixed_com": [0.05, 0.0, 0.05]}, "domain.fixed_com"),
                                         ({"fixed_com": [0.0, 0.0, 0.2]}, "domain.fixed_com"),
                                         ({"radius": 0.0}, "domain.radius"),
                                         ({"goal": [0.9, 0.0]}, "domain.goal"),
                                         ({"length_range": [0.1, 0.05]}, "domain.length_range"),
                                         ({"bandwidth_candidates": ["wide"]}, "domain.bandwidth_candidates"),
                                         ({"bandwidth_candidates": [-0.5]}, "domain.bandwidth_candidates")])
def test_bad_input_is_a_config_error(kwargs, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        ManipDomain(**kwargs)


@pytest.mark.parametrize("override", ["domain.radius=-0.01", "domain.goal=[2.0,0.0]",
                                      "domain.fixed_com=[0.1,0,0.05]"])
def test_bad_input_exits_2_with_one_line(override, tmp_path):
    out = run_script("train.py", "domain=manip", override, f"hydra.run.dir={tmp_path}/run", timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: invalid domain.")


@pytest.mark.slow
def test_tiny_train_run_end_to_end(tmp_path):
    run_dir = tmp_path / "run"
    out = run_script("train.py", "experiment=manip_ci", f"hydra.run.dir={run_dir}", timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    rollouts = np.load(run_dir / "rollouts.npz")
    domain = ManipDomain()
    for i in range(len(rollouts["success"])):  # every verdict replays in a fresh model
        n = int(rollouts["n_steps"][i])
        verdict, _, _ = domain.judge_plan(domain.x0, rollouts["controls"][i, :n], rollouts["durations"][i, :n],
                                          rollouts["params"][i])
        assert (verdict == "goal") == bool(rollouts["success"][i])
    assert (run_dir / "generator.npz").is_file() and (run_dir / "metrics.json").is_file()
    # the push/lift report and the generation-vs-oracle benchmark on that run
    out = run_script("push_lift.py", str(run_dir), timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    (row,) = __import__("json").loads((run_dir / "push_lift.json").read_text())
    assert row["n"] == len(rollouts["success"]) and row["success"] == int(rollouts["success"].sum())
    assert 0 <= row["lifted"] <= row["n"] and row["pushed_and_succeeded"] + row["lifted_and_succeeded"] == row["success"]
    out = run_script("bench_generation.py", str(run_dir), "--instances", "2", "--passes", "1", timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    bench = __import__("json").loads((run_dir / "bench_generation.json").read_text())
    assert bench["fast_equals_reference"] and bench["success"] == int(rollouts["success"][:2].sum())
    assert bench["oracle_mean_s"] > bench["generation_fast_mean_s"] > 0
    assert bench["n_instances"] == 2 and bench["passes"] == 1 and bench["lookup_mean_s"] > 0
    assert bench["cpu_model"] and bench["logical_cpus"] >= 1  # the machine the timings are from


def test_oracle_plan_does_not_depend_on_earlier_solves():
    """The same call gives the same plan in a fresh worker as after other calls (parallel=...)."""
    from domains.manip.oracle import ManipCMAOracle

    domain = ManipDomain()
    first, second = domain.sample_tasks(2, np.random.default_rng(4))
    busy = ManipCMAOracle(domain, max_generations=2, popsize=6)
    busy.solve(domain.x0, first)
    after = busy.solve(domain.x0, second)
    fresh = ManipCMAOracle(domain, max_generations=2, popsize=6).solve(domain.x0, second)
    assert bool(after) == bool(fresh)
    if after:
        np.testing.assert_array_equal(after.controls, fresh.controls)
        np.testing.assert_array_equal(after.durations, fresh.durations)


def test_bandwidth_candidates_come_from_the_config_else_the_domain():
    from types import SimpleNamespace

    from toil.algorithms.toil import DEFAULT_CANDIDATES, list_bandwidth_candidates

    hand = SimpleNamespace(bandwidth_candidates=["0.5*median", "median"])
    assert list_bandwidth_candidates({"candidates": None}, hand, 2.0) == [1.0, 2.0]
    assert list_bandwidth_candidates({"candidates": [0.3]}, hand, 2.0) == [0.3]  # the config wins
    assert list_bandwidth_candidates({"candidates": None}, SimpleNamespace(), 2.0) == sorted(
        {2.0 if c == "median" else c for c in DEFAULT_CANDIDATES})


@pytest.mark.slow
def test_robust_plan_carries_its_states_under_every_sample_and_toil_fits_one_controller_each(domain):
    """A robust plan's rollout under the task's true COM follows one of its local controllers exactly."""
    from domains.manip.oracle import ManipCMAOracle
    from toil.settings import local_trajectories, sample_partial_tasks

    task = sample_partial_tasks(domain, 1, 2, np.random.default_rng(3))[0]
    plan = ManipCMAOracle(domain, robust_samples=3, max_generations=4).solve(domain.x0, task)
    assert plan, plan
    parts = local_trajectories(plan)
    assert len(parts) == 3 and all(np.array_equal(p.controls, plan.controls) for p in parts)
    np.testing.assert_array_equal(np.stack([p.params for p in parts])[:2], task.posterior_samples)
    for p in parts:  # each sample's knot states are the plan executed under that sample
        np.testing.assert_array_equal(p.states, domain.knot_states(domain.x0, plan.controls, plan.durations, p.params))
        assert np.array_equal(p.condition, task.condition)


def test_compiled_feature_row_equals_features_and_scaling(domain):
    from toil.generator import FeatureScaler

    rng = np.random.default_rng(4)
    states = domain.x0 + rng.normal(0.0, 0.2, (50, STATE_DIM))
    cond = rng.normal(0.0, 0.02, 3)
    scaler = FeatureScaler(5.0, 3).fit(domain.features(states, cond))
    fast = domain.feature_row_kernel()
    for s in states:
        np.testing.assert_array_equal(fast(s, cond, scaler.mean_, scaler.scale_),
                                      scaler.transform(domain.features(s[None], cond))[0])
    assert ManipDomain(fingertip_features=True).feature_row_kernel() is None
