"""Start ratings (toil/start_rating.py, `algo.start_rating`): the options, the estimate and the
choice, the episode's start on both policy paths, the generator file, and phase 4 in a tiny run."""

import json

import numpy as np
import pytest
from omegaconf import OmegaConf

pytest.importorskip("mujoco")
pytest.importorskip("cma")

from conftest import one_error_line, replaying_generator, run_script  # noqa: E402
from domains.manip import plans  # noqa: E402
from domains.manip.domain import ManipDomain  # noqa: E402
from toil.domain import Task  # noqa: E402
from toil.errors import ConfigError  # noqa: E402
from toil.generator import SelectionRule, TrajectoryGenerator  # noqa: E402
from toil.policy_paths import ReferencePath  # noqa: E402
from toil.rollout import generator_policy, rollout, rollout_batch  # noqa: E402
from toil.start_rating import StartRating, StartRatingOptions, start_candidates  # noqa: E402
from toil.types import Trajectory  # noqa: E402

P = np.array([0.01, 0.0, 0.05, 0.035, 0.16])
RULE = SelectionRule(sticky=True, progress=True, knot_query=True, fallback="nearest_knot")


@pytest.fixture(scope="module")
def domain():
    return ManipDomain()


def rating(success, conditions, plan_conditions, candidates=None, neighbours=2):
    success = np.asarray(success, bool)
    return StartRating(candidates=np.arange(success.shape[1]) if candidates is None else np.asarray(candidates),
                       conditions=np.asarray(conditions, float), success=success,
                       plan_conditions=np.asarray(plan_conditions, float), neighbours=neighbours, level=0.0)


# -- options --------------------------------------------------------------------------------
@pytest.mark.parametrize("node, key", [({"tasks": -1}, "tasks"), ({"tasks": 2.5}, "tasks"), ({"level": -1}, "level"),
                                       ({"neighbours": 0}, "neighbours"), ({"commit": "yes"}, "commit"),
                                       ({"task": 3}, "task")])
def test_bad_start_rating_keys_are_named(node, key):
    cfg = OmegaConf.create({"algo": {"start_rating": node}, "seed": 0, "setting": {"name": "observable"}})
    with pytest.raises(ConfigError, match=rf"algo\.start_rating\.{key}"):
        StartRatingOptions.from_config(cfg)


def test_a_rating_needs_a_sticky_rule_and_disturbances_for_a_level(domain):
    from domains.quadrotor.domain import QuadrotorDomain

    StartRatingOptions(tasks=4, level=1.5).check_domain(domain, RULE)
    StartRatingOptions(tasks=0).check_domain(domain, SelectionRule())  # off: nothing asked
    with pytest.raises(ConfigError, match="sticky"):
        StartRatingOptions(tasks=4).check_domain(domain, SelectionRule(progress=True))
    with pytest.raises(ConfigError, match="identify=plan"):
        StartRatingOptions(tasks=4).check_domain(domain, SelectionRule(sticky=True, identify="plan"))
    with pytest.raises(ConfigError, match="no run-time disturbances"):
        StartRatingOptions(tasks=4, level=1.0).check_domain(QuadrotorDomain(), RULE)


def test_a_bad_start_rating_key_on_the_command_line_is_one_line_and_exit_2(tmp_path):
    out = run_script("train.py", "algo.start_rating.neighbours=0", f"hydra.run.dir={tmp_path}")
    assert "algo.start_rating.neighbours=0" in one_error_line(out)


# -- the estimate and the choice -------------------------------------------------------------
def test_the_estimate_is_the_success_fraction_over_the_nearest_rating_tasks():
    # plan 0 reaches the goal at low conditions, plan 1 at high ones
    conds = [[0.0], [0.1], [0.2], [0.8], [0.9], [1.0]]
    success = [[1, 0], [1, 0], [1, 1], [0, 1], [0, 1], [0, 1]]
    r = rating(success, conds, [[0.9], [0.1]], neighbours=3)  # each plan made for the other's end
    np.testing.assert_allclose(r.estimate([0.05]), [1.0, 1 / 3])
    np.testing.assert_allclose(r.estimate([0.95]), [0.0, 1.0])
    assert r.choose([0.05]) == 0 and r.choose([0.95]) == 1  # by measured success, not by plan condition


def test_ties_go_to_the_candidate_whose_plan_condition_is_nearest():
    r = rating([[1, 1], [1, 1]], [[0.0], [1.0]], [[0.0], [1.0]], candidates=[4, 7])
    assert r.choose([0.1]) == 4 and r.choose([0.9]) == 7  # candidate indices are controller indices


def test_the_cross_validated_success_chooses_each_task_from_the_others():
    # each task's nearest other task is its pair: a plan that succeeded there is chosen for it
    conds = [[0.0], [0.1], [5.0], [5.1]]
    r = rating([[1, 0], [1, 0], [0, 1], [0, 1]], conds, [[0.0], [5.0]], neighbours=1)
    np.testing.assert_array_equal(r.cross_validated(), [True] * 4)
    # in sample the best plan reaches the goal on half the tasks; chosen from the pair it never does
    r = rating([[1, 0], [0, 1], [1, 0], [0, 1]], conds, [[0.0], [5.0]], neighbours=1)
    assert r.success.mean(0).max() == 0.5
    np.testing.assert_array_equal(r.cross_validated(), [False] * 4)


def test_the_cross_validated_success_is_the_choice_of_a_rating_without_the_task():
    rng = np.random.default_rng(3)
    conds, success = rng.uniform(size=(30, 1)), rng.uniform(size=(30, 4)) < 0.6
    r = rating(success, conds, rng.uniform(size=(4, 1)), candidates=[2, 5, 6, 9], neighbours=5)
    # one column: standardizing the other 29 instead of all 30 orders distances the same way
    expected = [success[i, [2, 5, 6, 9].index(rating(np.delete(success, i, 0), np.delete(conds, i, 0),
                                                         r.plan_conditions, candidates=[2, 5, 6, 9],
                                                         neighbours=5).choose(conds[i]))]
                for i in range(30)]
    np.testing.assert_array_equal(r.cross_validated(), expected)


def test_a_rating_whose_shapes_disagree_is_refused():
    with pytest.raises(ValueError, match="shapes disagree"):
        rating([[1, 0]], [[0.0], [1.0]], [[0.0], [1.0]])
    with pytest.raises(ValueError, match="needs candidates and tasks"):
        rating(np.zeros((0, 2)), np.zeros((0, 1)), [[0.0], [1.0]])


# -- an episode starts on the rated plan -------------------------------------------------------
def push_plan(domain, knots, params=P):
    scene = domain.scene(params)
    z = plans.initial_guess("push", scene, params[None, :3], domain.hand.table_friction)
    targets, durations = plans.build_plan("push", domain.x0, scene, z)
    _, _, states = domain.judge_plan(domain.x0, targets[:knots], durations[:knots], params)
    n = len(states) - 1
    return Trajectory(states=states, controls=targets[:n], durations=durations[:n], params=params,
                      condition=params[:3])


@pytest.fixture(scope="module")
def two_plans(domain):
    """Two plans from x0 for two COMs, whose knots differ, so a rollout shows which one ran."""
    a = push_plan(domain, 8)
    b = push_plan(domain, 8, params=P + np.array([-0.02, 0.0, 0.02, 0.0, 0.0]))
    assert not np.allclose(a.controls[:5], b.controls[:5])
    return a, b


def generator_of(domain, trajectories, start_rating=None):
    return replaying_generator(domain, trajectories, RULE, start_rating=start_rating)


def test_start_candidates_are_the_whole_plans_once_each(domain, two_plans):
    a, b = two_plans
    mid = Trajectory(states=a.states[3:], controls=a.controls[3:], durations=a.durations[3:], params=a.params,
                     condition=a.condition)
    gen = generator_of(domain, [a, mid, b, a])
    np.testing.assert_array_equal(start_candidates(gen), [0, 2])  # not the mid-plan one, nor a's copy


@pytest.mark.parametrize("rated", [0, 1])
def test_an_episode_starts_on_the_rated_plan_on_either_path(domain, two_plans, rated):
    a, b = two_plans
    task = Task(params=P, condition=P[:3])
    plain = generator_of(domain, [a, b])
    chosen = plain.act(domain.x0, task.condition, memory=plain.new_memory())[2].index
    wins = np.zeros((1, 2), bool)
    wins[0, rated] = True
    gen = generator_of(domain, [a, b], start_rating=rating(wins, [task.condition], [a.condition, b.condition],
                                                           neighbours=1))
    run = rollout(domain, generator_policy(gen), task, 6)
    assert np.all(run.selected == rated)  # committed (the default): its knots in turn, whatever covers
    np.testing.assert_allclose(run.controls[:5], (a, b)[rated].controls[:5], atol=1e-9)
    batch = rollout_batch(domain, gen, [task], 6)[0]
    np.testing.assert_array_equal(batch.selected, run.selected)
    np.testing.assert_allclose(batch.controls, run.controls, atol=1e-12)
    assert gen.policy_path == "row_kernels"
    fast = gen.act_on(rated, domain.x0, task.condition, gen.new_memory())
    slow = ReferencePath(gen.controller_set, gen.rule).act_on(rated, domain.x0, task.condition, gen.new_memory())
    assert fast[2].index == slow[2].index == rated and fast[2].knot == slow[2].knot == 0
    assert fast[2].covered == slow[2].covered
    np.testing.assert_allclose(fast[0], slow[0], atol=1e-9)
    forced = rollout(domain, generator_policy(plain, start=rated, commit=True), task, 6)  # the rating phase's
    np.testing.assert_array_equal(forced.selected, run.selected)
    loose = rollout(domain, generator_policy(plain, start=rated, commit=False), task, 6)
    assert loose.selected[0] == rated  # not committed: from step 1 the rule's own picks
    loose_batch = rollout_batch(domain, plain, [task, task], 6, start=rated, commit=False)  # batched steps
    for b in loose_batch:
        np.testing.assert_array_equal(b.selected, loose.selected)
        np.testing.assert_allclose(b.controls, loose.controls, atol=1e-12)
    if chosen != rated:  # the rule's first pick differs: the start is the rating's all the same
        assert run.selected[0] != chosen


def test_a_start_rating_is_saved_with_the_generator(domain, two_plans, tmp_path):
    a, b = two_plans
    r = rating([[1, 0], [0, 1]], [P[:3], P[:3] + 0.01], [a.condition, b.condition], neighbours=1)
    generator_of(domain, [a, b], start_rating=r).save(tmp_path / "g.npz")
    back = TrajectoryGenerator.load(tmp_path / "g.npz", domain).start_rating
    for key, value in r.to_arrays().items():
        np.testing.assert_array_equal(back.to_arrays()[key], value)
    assert back.neighbours == 1 and back.level == 0.0 and back.commit
    meta = json.loads(str(np.load(tmp_path / "g.npz")["meta"]))
    assert meta["version"] == 5 and meta["start_rating"] == {"neighbours": 1, "level": 0.0, "commit": True}
    generator_of(domain, [a, b]).save(tmp_path / "plain.npz")
    assert TrajectoryGenerator.load(tmp_path / "plain.npz", domain).start_rating is None
    assert json.loads(str(np.load(tmp_path / "plain.npz")["meta"]))["version"] == 2


# -- phase 4 in a tiny run ---------------------------------------------------------------------
@pytest.mark.slow
def test_the_rating_phase_rates_every_whole_plan_and_test_episodes_start_on_its_choice(tmp_path):
    """Disturbed test episodes in the start's frame: each starts on the rating's choice for its
    condition as step 0 sees it (turned into the frame of its own start)."""
    out = run_script("train.py", "experiment=manip_ci", "algo.start_rating.tasks=4", "algo.start_rating.level=2.0",
                     "algo.start_rating.neighbours=2", "domain.register_start=true", "domain.disturbance.level=1.0",
                     f"hydra.run.dir={tmp_path}", timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    gen = TrajectoryGenerator.load(tmp_path / "generator.npz", ManipDomain())
    r = gen.start_rating
    assert metrics["start_rating_tasks"] == 4 and metrics["start_rating_plans"] == len(r.candidates) >= 1
    assert metrics["start_rating_rollouts"] == 4 * len(r.candidates) and metrics["start_rating_level"] == 2.0
    np.testing.assert_array_equal(r.candidates, start_candidates(gen))
    assert metrics["start_rating_mean_success"] == pytest.approx(r.success.mean())
    assert metrics["start_rating_cross_validated_success"] == pytest.approx(r.cross_validated().mean())
    lo, hi = metrics["start_rating_cross_validated_ci"]
    assert 0.0 <= lo <= metrics["start_rating_cross_validated_success"] <= hi <= 1.0
    runs = np.load(tmp_path / "rollouts.npz")
    domain = ManipDomain(register_start=True)
    for start, condition, selected in zip(runs["states"][:, 0], runs["condition"], runs["selected"]):
        assert not np.allclose(start, domain.x0)  # a disturbed start
        seen = domain.start_frame(start).plan_condition(condition)
        assert selected[0] == r.choose(seen)
