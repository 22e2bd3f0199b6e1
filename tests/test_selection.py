"""Selection variants (SelectionRule: sticky, progress, knot_query; condition_weight; bandwidth
candidates as multiples of the median): the paper's rule stays the default, the variants keep
the reference and batched paths identical and reset per rollout."""

import numpy as np
import pytest

from toil.algorithms.toil import bandwidth_candidate, selection_config
from toil.errors import ConfigError
from toil.generator import (ControllerSpec, FeatureScaler, LocalController, SelectionMemory, SelectionRule,
                            TrajectoryGenerator, build_local_controller)
from toil.learners.forest import RandomForest
from toil.rollout import generator_policy, rollout, rollout_batch

STICKY = SelectionRule(sticky=True, progress=True)


def airplane_generator(domain, trajectories, spec, rule=SelectionRule(), condition_weight=1.0, bandwidth=0.1):
    trajs = [t for t in trajectories if t]
    feats = np.vstack([domain.features(t.states, t.condition) for t in trajs])
    scaler = FeatureScaler(condition_weight, len(trajs[0].condition)).fit(feats)
    fb = (0,) if spec.feedback else ()
    gen = TrajectoryGenerator(domain, scaler, bandwidth, spec, fb, rule=rule)
    for t in trajs:
        gen.add(build_local_controller(domain, t, scaler, spec, fb))
    return gen


def synthetic_generator(rule):
    """Three hand-made controllers on a line: a narrow one (knots 0, 0.1, 0.2), a wide one around it
    (-0.4, 0.1, 0.6) and a far one (3.0, 3.1, 3.2)."""
    gen = TrajectoryGenerator(None, FeatureScaler(), 0.3, ControllerSpec(), rule=rule)
    for knots in ([0.0, 0.1, 0.2], [-0.4, 0.1, 0.6], [3.0, 3.1, 3.2]):
        gen.add(LocalController(trajectory=None, features=np.array(knots)[:, None]))
    return gen


def memory_at(index, knot):
    m = SelectionMemory()
    m.index, m.knot = index, knot
    return m


def test_sticky_keeps_a_covering_controller_the_paper_rule_would_leave():
    paper, sticky = synthetic_generator(SelectionRule()), synthetic_generator(SelectionRule(sticky=True))
    row = np.array([0.1])
    s = paper.select_reference(row, with_scores=True).scores
    assert np.all(s[:2] <= paper.selector.thresholds[:2]) and s[0] < s[1]  # both cover, 0 scores less
    assert paper.select_reference(row, memory=memory_at(1, 0)).index == 0  # the paper's rule ignores memory
    kept = sticky.select_reference(row, memory=memory_at(1, 0))
    assert (kept.index, kept.covered) == (1, True)
    assert sticky.select_reference(row, memory=SelectionMemory()).index == 0  # a fresh rollout: the paper's pick


def test_sticky_keeps_the_current_controller_when_none_covers():
    paper, sticky = synthetic_generator(SelectionRule()), synthetic_generator(SelectionRule(sticky=True))
    row = np.array([-3.0])  # covered by none, least score: the wide controller
    fallback = paper.select_reference(row)
    assert (fallback.index, fallback.covered) == (1, False)
    kept = sticky.select_reference(row, memory=memory_at(2, 2))
    assert (kept.index, kept.covered) == (2, False)
    # the current one no longer covers but others do: the least-score covering one, at its nearest knot
    switched = sticky.select_reference(np.array([0.05]), memory=memory_at(2, 2))
    assert (switched.index, switched.covered, switched.knot) == (0, True, 0)


def test_nearest_knot_fallback_takes_the_nearest_plan_where_least_score_takes_the_widest():
    row = np.array([2.0])  # covered by none; nearest knot: 3.0 of the far controller
    paper = synthetic_generator(SelectionRule()).select_reference(row)
    assert (paper.index, paper.covered) == (1, False)  # least MMD: the widest plan, however far
    near = synthetic_generator(SelectionRule(fallback="nearest_knot")).select_reference(row, memory=SelectionMemory())
    assert (near.index, near.covered, near.knot) == (2, False, 0)
    kept = synthetic_generator(SelectionRule(sticky=True, fallback="nearest_knot")).select_reference(
        row, memory=memory_at(0, 1))
    assert (kept.index, kept.covered) == (0, False)  # sticky keeps the current one first
    with pytest.raises(ConfigError, match="detector.fallback"):
        SelectionRule.from_config({"fallback": "nearest"})


def test_progress_advances_the_knot_of_a_kept_controller_and_stops_at_its_last():
    gen = synthetic_generator(SelectionRule(sticky=True, progress=True))
    row = np.array([3.0])  # nearest knot 0 of controller 2
    assert gen.select_reference(row, memory=memory_at(2, 0)).knot == 1
    assert gen.select_reference(row, memory=memory_at(2, 1)).knot == 2
    assert gen.select_reference(row, memory=memory_at(2, 2)).knot == 2
    assert gen.select_reference(row, memory=SelectionMemory()).knot == 0  # newly selected: nearest knot
    no_progress = synthetic_generator(SelectionRule(sticky=True))
    assert no_progress.select_reference(row, memory=memory_at(2, 1)).knot == 0


def test_select_does_not_update_memory_and_act_commits(airplane, small_trajectories):
    gen = airplane_generator(airplane, small_trajectories, ControllerSpec("tvlqr", None, True), STICKY)
    m = SelectionMemory()
    x, c = airplane.x0, small_trajectories[0].condition
    gen.select(gen.feature_row(x, c), memory=m)
    assert (m.index, m.knot) == (-1, -1)
    _, _, sel = gen.act(x, c, memory=m)
    assert (m.index, m.knot) == (sel.index, sel.knot)


def test_default_rule_is_the_papers_and_keeps_the_compiled_path(airplane, small_trajectories):
    spec = ControllerSpec("tvlqr", None, True)
    gen = airplane_generator(airplane, small_trajectories, spec)
    assert not gen.rule.stateful and gen.compiled_policy is not None
    assert selection_config({}, airplane) == {"condition_weight": 1.0, "sticky": False, "progress": False,
                                              "knot_query": False, "fallback": "least_score", "identify": "none"}
    task = airplane.sample_tasks(1, np.random.default_rng(3))[0]
    a = rollout(airplane, generator_policy(gen), task, 40)
    b = rollout(airplane, generator_policy(gen.with_compiled(False)), task, 40)
    np.testing.assert_array_equal(a.selected, b.selected)
    np.testing.assert_allclose(a.controls, b.controls, rtol=0, atol=1e-9)


@pytest.mark.parametrize("learner", ["tvlqr", "rf"])
@pytest.mark.parametrize("rule", [SelectionRule(sticky=True, progress=True, knot_query=True),
                                  SelectionRule(sticky=True, progress=True), SelectionRule(fallback="nearest_knot"),
                                  SelectionRule(sticky=True, fallback="nearest_knot")])
def test_stateful_rule_runs_on_the_compiled_path_as_on_the_reference(airplane, small_trajectories, learner, rule):
    spec = {"tvlqr": ControllerSpec("tvlqr", None, True),
            "rf": ControllerSpec("rf", RandomForest(5, bootstrap=False), True)}[learner]
    gen = airplane_generator(airplane, small_trajectories, spec, rule, condition_weight=3.0)
    ref = gen.with_compiled(False)
    assert gen.policy_path == "compiled" and ref.policy_path == "reference"
    tasks = airplane.sample_tasks(3, np.random.default_rng(5))
    for task in tasks:
        a, b = rollout(airplane, generator_policy(gen), task, 40), rollout(airplane, generator_policy(ref), task, 40)
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.covered, b.covered)
        # the feedback's sum in another order than numpy's matrix product: the last bit may differ
        np.testing.assert_allclose(a.controls, b.controls, rtol=0, atol=1e-9)
        assert a.outcome == b.outcome
    # a start on a given plan (a start rating's `act_on`), then the rule, committed or not
    for start, commit in ((2, True), (4, False)):
        a = rollout(airplane, generator_policy(gen, start=start, commit=commit), tasks[0], 40)
        b = rollout(airplane, generator_policy(ref, start=start, commit=commit), tasks[0], 40)
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_allclose(a.controls, b.controls, rtol=0, atol=1e-9)


def test_selection_state_is_reset_per_rollout_and_batches_equal_one_by_one(airplane, small_trajectories):
    gen = airplane_generator(airplane, small_trajectories, ControllerSpec("tvlqr", None, True), STICKY,
                             condition_weight=3.0)
    tasks = airplane.sample_tasks(3, np.random.default_rng(7))
    policy = generator_policy(gen)  # one policy reused across rollouts, as evaluate_generator does
    reused = [rollout(airplane, policy, t, 40) for t in tasks]
    fresh = [rollout(airplane, generator_policy(gen), t, 40) for t in tasks]
    batched = rollout_batch(airplane, gen, tasks, 40)
    for r, f, b in zip(reused, fresh, batched):
        np.testing.assert_array_equal(r.selected, f.selected)
        np.testing.assert_array_equal(r.controls, f.controls)
        np.testing.assert_array_equal(b.selected, f.selected)
        np.testing.assert_array_equal(b.controls, f.controls)
        assert b.outcome == f.outcome


def test_condition_weight_scales_the_condition_columns_and_compiled_agrees(airplane, small_trajectories):
    spec = ControllerSpec("tvlqr", None, True)
    plain = airplane_generator(airplane, small_trajectories, spec)
    heavy = airplane_generator(airplane, small_trajectories, spec, condition_weight=4.0)
    n_c = len(small_trajectories[0].condition)
    np.testing.assert_allclose(heavy.scaler.scale_[-n_c:] * 4.0, plain.scaler.scale_[-n_c:])
    np.testing.assert_array_equal(heavy.scaler.scale_[:-n_c], plain.scaler.scale_[:-n_c])
    assert heavy.compiled_policy is not None  # the weight lives in the scaler: the kernels need nothing else
    rng = np.random.default_rng(0)
    for _ in range(30):
        t = small_trajectories[int(rng.integers(len(small_trajectories)))]
        x = t.states[int(rng.integers(t.n_knots))] + rng.normal(0, 0.2, t.states.shape[1])
        c = t.condition + rng.normal(0, 0.3, n_c)
        u, dt, sel = heavy.act(x, c)
        u_ref, dt_ref, ref = heavy.act_reference(x, c)
        assert (sel.index, sel.covered, sel.knot) == (ref.index, ref.covered, ref.knot)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-9)
    with pytest.raises(ConfigError):
        FeatureScaler(0.0)


def test_bandwidth_candidates_as_multiples_of_the_median_and_config_precedence(airplane):
    assert bandwidth_candidate("median", 2.0) == 2.0
    assert bandwidth_candidate("0.5*median", 2.0) == 1.0
    assert bandwidth_candidate("median*3", 2.0) == 6.0
    assert bandwidth_candidate(0.2, 2.0) == 0.2
    for bad in ("twice", "-1*median", 0):
        with pytest.raises(ConfigError):
            bandwidth_candidate(bad, 2.0)

    class WithDefaults:
        def selection_defaults(self):
            return {"condition_weight": 5.0, "sticky": True}

    got = selection_config({"sticky": False, "progress": None}, WithDefaults())
    assert got == {"condition_weight": 5.0, "sticky": False, "progress": False, "knot_query": False,
                   "fallback": "least_score", "identify": "none"}
    with pytest.raises(ConfigError):
        SelectionRule.from_config({"sticky": "yes"})


def test_save_load_keeps_the_rule(airplane, small_trajectories, tmp_path):
    rule = SelectionRule(sticky=True, progress=True, fallback="nearest_knot")
    gen = airplane_generator(airplane, small_trajectories, ControllerSpec("tvlqr", None, True), rule,
                             condition_weight=2.0)
    gen.save(tmp_path / "g.npz")
    back = TrajectoryGenerator.load(tmp_path / "g.npz", airplane)
    assert back.rule == gen.rule
    np.testing.assert_array_equal(back.scaler.scale_, gen.scaler.scale_)


class _ExtraFeature:
    """The airplane with one extra feature column (not [state, condition]): no full compiled
    policy, so its steps run on the compiled row kernels."""

    def __init__(self, base):
        self.base = base

    def __getattr__(self, name):
        return getattr(self.base, name)

    def features(self, states, condition):
        f = self.base.features(states, condition)
        return np.concatenate([f[:, :1] + f[:, 1:2], f], axis=1)


@pytest.mark.parametrize("rule", [SelectionRule(), SelectionRule(sticky=True, progress=True, knot_query=True),
                                  SelectionRule(fallback="nearest_knot"),
                                  SelectionRule(sticky=True, progress=True, knot_query=True, fallback="nearest_knot")])
def test_row_kernels_serve_a_domain_with_its_own_features_exactly(airplane, small_trajectories, rule):
    domain = _ExtraFeature(airplane)
    gen = airplane_generator(domain, small_trajectories, ControllerSpec("rf", RandomForest(5, bootstrap=False), True),
                             rule, condition_weight=3.0)
    assert gen.compiled_policy is None and gen.row_kernels is not None
    ref = gen.with_compiled(False)
    assert ref.row_kernels is None
    for task in airplane.sample_tasks(3, np.random.default_rng(7)):
        a, b = rollout(domain, generator_policy(gen), task, 40), rollout(domain, generator_policy(ref), task, 40)
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.covered, b.covered)
        np.testing.assert_array_equal(a.controls, b.controls)
        assert a.outcome == b.outcome
