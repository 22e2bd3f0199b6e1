"""The selection index (toil/selection_index.py, searched in toil/compiled.py) makes exactly the
brute-force selection's choices: the same controller, coverage flag and knot, ties included,
for both detectors, every rule variant, nothing covered, batches, and libraries of any size."""

import logging

import numpy as np
import pytest

import toil.compiled as compiled
from toil.compiled import RuleFlags, stacked_selection_tables
from toil.detectors.knn import StackedKNN
from toil.detectors.mmd import StackedMMD
from toil.generator import (ControllerSpec, FeatureScaler, LocalController, SelectionRule, TrajectoryGenerator,
                            build_local_controller)
from toil.learners.forest import RandomForest
from toil.policy_paths import check_selection_index
from toil.rollout import generator_policy, rollout, rollout_batch
from toil.selection_index import SelectionIndex, build_selection_index

RULES = [SelectionRule(), SelectionRule(sticky=True), SelectionRule(sticky=True, progress=True),
         SelectionRule(fallback="nearest_knot"), SelectionRule(sticky=True, progress=True, fallback="nearest_knot")]


def random_library(rng, K, d, n_range=(3, 9), duplicates=0, clusters=4):
    """K random plans (random walks around a few centres, so plans overlap), some copied exactly."""
    centres = rng.normal(0.0, 2.0, (clusters, d))
    plans = []
    for _ in range(K - duplicates):
        n = int(rng.integers(*n_range))
        start = centres[rng.integers(clusters)] + rng.normal(0.0, 0.3, d)
        plans.append(start + np.cumsum(rng.normal(0.0, 0.15, (n, d)), axis=0))
    for _ in range(duplicates):  # exact copies: equal scores, the lowest index must win
        plans.insert(int(rng.integers(len(plans) + 1)), plans[int(rng.integers(len(plans)))].copy())
    return plans


def queries(rng, plans, n):
    out = []
    for i in range(n):
        plan = plans[rng.integers(len(plans))]
        q = plan[rng.integers(len(plan))].copy()
        if i % 4 == 1:
            q += rng.normal(0.0, 0.05, q.shape)  # near a knot
        elif i % 4 == 2:
            other = plans[rng.integers(len(plans))]
            q = 0.5 * (q + other[rng.integers(len(other))])  # between plans
        elif i % 4 == 3:
            q += rng.normal(0.0, 3.0, q.shape)  # far: mostly nothing covers
        out.append(q)
    return out


def tables_and_index(plans, detector, leaf_size=4):
    d = plans[0].shape[1]
    selector = StackedMMD(plans, 0.3) if detector == "mmd" else StackedKNN(plans, int(detector[-1]))
    tables = stacked_selection_tables(selector, np.vstack([np.zeros(d), np.ones(d)]), d - 1)
    index = build_selection_index(tables.data, tables.sizes, tables.gram, tables.thresholds, 1e-12, leaf_size)
    return tuple(tables), tuple(index)


@pytest.mark.parametrize("detector", ["mmd", "knn1", "knn3"])
@pytest.mark.parametrize("K, d, duplicates, leaf_size", [(1, 2, 0, 4), (3, 3, 1, 1), (40, 3, 8, 4), (300, 5, 40, 4),
                                                         (300, 2, 0, 16)])
@pytest.mark.slow
def test_indexed_selection_equals_brute_force_on_random_libraries(detector, K, d, duplicates, leaf_size):
    rng = np.random.default_rng(K * 10 + d)
    plans = random_library(rng, K, d, duplicates=duplicates)
    sel, idx = tables_and_index(plans, detector, leaf_size)
    n_uncovered = 0
    for q in queries(rng, plans, 200):
        got, ref = compiled.select_row(q, sel, idx), compiled.select_row(q, sel, ())
        assert got == ref
        n_uncovered += not ref[1]
        assert compiled.nearest_controller(q, sel, idx) == compiled.nearest_controller(q, sel, ())
    assert 0 < n_uncovered < 200  # both of Algorithm 2's cases


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.slow
def test_indexed_rule_step_equals_brute_force(rule):
    rng = np.random.default_rng(5)
    plans = random_library(rng, 120, 3, duplicates=20)
    sel, idx = tables_and_index(plans, "mmd")
    flags = np.array(RuleFlags(int(rule.sticky), int(rule.progress), int(rule.knot_query),
                               int(rule.fallback == "nearest_knot")), np.int64)
    box = np.zeros((2, 0))
    for i, q in enumerate(queries(rng, plans, 200)):
        prev = int(rng.integers(len(plans))) if i % 3 else -1
        prev_knot = int(rng.integers(len(plans[prev]))) if prev >= 0 else -1
        got = compiled.rule_step(q, prev, prev_knot, flags, sel, (), 2, 1, box, idx)
        ref = compiled.rule_step(q, prev, prev_knot, flags, sel, (), 2, 1, box, ())
        assert got[:3] == ref[:3]


@pytest.mark.slow


def test_exact_ties_resolve_to_the_lowest_index():
    rng = np.random.default_rng(2)
    plan = np.cumsum(rng.normal(0.0, 0.2, (6, 2)), axis=0)
    plans = [plan + 5.0] + [plan.copy() for _ in range(30)]  # 30 identical plans after a far one
    sel, idx = tables_and_index(plans, "mmd", leaf_size=2)
    for q, first in [(plan[2], 1), (plan[2] + 0.01, 1), (plan[0] - 40.0, 0)]:
        got = compiled.select_row(q, sel, idx)
        assert got == compiled.select_row(q, sel, ())
        assert got[0] == first  # the first of the identical plans; far from all, every score is equal
    assert compiled.nearest_controller(plan[3], sel, idx) == (1, 3)


@pytest.mark.parametrize("detector", ["mmd", "knn3"])
def test_from_any_start_the_search_makes_the_brute_force_choice(detector):
    """The search starts at the leaf of the last choice (`SelectionIndex.state`): from none, one
    past the end or any controller's position, the choice is the brute force's, ties included,
    and its position is what the next search starts from."""
    rng = np.random.default_rng(11)
    plans = random_library(rng, 150, 3, duplicates=30)
    sel, idx = tables_and_index(plans, detector)
    state, order, K = idx[-1], idx[1], len(plans)
    n_uncovered = 0
    for q in queries(rng, plans, 60):
        ref = compiled.select_row(q, sel, ())
        n_uncovered += not ref[1]
        for start in [-1, K, *rng.integers(0, K, 8)]:
            state[0] = start
            assert compiled.select_row(q, sel, idx) == ref
            assert order[state[0]] == ref[0]
    assert 0 < n_uncovered < 60


def test_consecutive_steps_started_at_the_last_choice_match_the_brute_force():
    """Queries that walk along the plans (as a rollout's do), each search starting where the
    last ended, including on exact copies (ties) and off the plans (nothing covers)."""
    rng = np.random.default_rng(12)
    plans = random_library(rng, 300, 4, duplicates=60)
    sel, idx = tables_and_index(plans, "mmd")
    for walk in range(12):
        plan = plans[rng.integers(len(plans))]
        noise = (0.0, 0.02, 0.2, 2.0)[walk % 4]
        for t in np.linspace(0.0, len(plan) - 1.0, 25):
            i = int(t)
            q = plan[i] + (t - i) * (plan[min(i + 1, len(plan) - 1)] - plan[i]) + rng.normal(0.0, noise, plan.shape[1])
            assert compiled.select_row(q, sel, idx) == compiled.select_row(q, sel, ())


def test_the_float32_boxes_hold_every_knot_of_their_nodes():
    """Box corners are kept in float32, rounded outward: every knot of a node's controllers lies
    in its node's box at its position and in its node's hull, also for values float32 cannot
    represent exactly."""
    rng = np.random.default_rng(13)
    plans = [1e3 + p * 1e-3 for p in random_library(rng, 120, 3, n_range=(1, 7))]
    sel, idx = tables_and_index(plans, "mmd", leaf_size=3)
    index = SelectionIndex(*idx)
    assert index.boxes.dtype == np.float32
    for node, (start, end) in enumerate(index.nodes[:, :2]):
        for k in index.order[start:end]:
            n = len(plans[k])
            lo, hi = index.boxes[node, :, 0, :n].T.astype(float), index.boxes[node, :, 1, :n].T.astype(float)
            assert np.all(lo <= plans[k]) and np.all(plans[k] <= hi)
            # the hull (the search's cheap first bound) holds every knot, whatever its position
            assert np.all(index.hull[node, :, 0].astype(float) <= plans[k])
            assert np.all(plans[k] <= index.hull[node, :, 1].astype(float))
    assert index.hull.dtype == np.float32 and index.hull.shape == (len(index.nodes), 3, 2)


@pytest.mark.slow


def test_a_wrong_index_is_caught_on_probes_and_the_brute_force_kept(airplane, small_trajectories, monkeypatch, caplog):
    gen = airplane_library(airplane, small_trajectories, copies=3)
    monkeypatch.setattr(compiled, "INDEX_MIN_CONTROLLERS", 1)
    policy = compiled.CompiledPolicy(gen.controller_set, airplane.hot_path_spec())
    assert policy.selection_method == "indexed"
    brute = policy.with_index(False)
    assert check_selection_index(policy, brute, SelectionRule()) is None
    broken = policy.with_index(True)  # boxes shrunk to their centres: the bound is no longer a bound
    centres = policy.index.boxes.mean(axis=2, keepdims=True).repeat(2, axis=2)
    broken.index = policy.index._replace(boxes=np.ascontiguousarray(centres, dtype=np.float32))
    broken._idx = tuple(broken.index)
    assert check_selection_index(broken, brute, SelectionRule()) is not None
    from toil.policy_paths import _checked_index

    monkeypatch.setattr(compiled, "build_selection_index", lambda *a, **k: broken.index)
    with caplog.at_level(logging.WARNING):
        kept = _checked_index(compiled.CompiledPolicy(gen.controller_set, airplane.hot_path_spec()), SelectionRule())
    assert kept.selection_method == "brute_force" and "disagrees with the brute-force" in caplog.text


# -- real libraries: airplane plans, each with exact copies and copies with moved knots ----------
def airplane_library(domain, trajectories, copies=4, spec=None, rule=SelectionRule(), seed=0):
    """The plans' controllers, then for each `copies` more: every other one an exact copy (a tie),
    the others with knots moved (their selection features) by up to a few bandwidths."""
    rng = np.random.default_rng(seed)
    trajs = [t for t in trajectories if t]
    spec = spec or ControllerSpec("tvlqr", None, True)
    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajs]))
    gen = TrajectoryGenerator(domain, scaler, 0.1, spec, (0,), rule=rule)
    base = [build_local_controller(domain, t, scaler, spec, (0,)) for t in trajs]
    for c in base:
        gen.add(c)
    for i in range(copies * len(base)):
        c = base[i % len(base)]
        moved = c.features if i % 2 == 0 else c.features + rng.normal(0.0, 0.05 * (1 + i % 3), c.features.shape)
        gen.add(LocalController(trajectory=c.trajectory, features=moved, gains=c.gains, regressor=c.regressor,
                                feedback_params=c.feedback_params))
    return gen


def probe_states(gen, n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = gen.controllers[rng.integers(len(gen))].trajectory
        state, cond = t.states[rng.integers(t.n_knots)].copy(), t.condition.copy()
        scale = (0.0, 0.01, 0.1, 3.0)[i % 4]  # on a knot, near one, off the plans, far from all
        state += rng.normal(0.0, [0.3, 0.3, 0.1, 0.1]) * scale
        cond += rng.normal(0.0, 0.5 * scale, 1)
        out.append((state, cond))
    return out


@pytest.mark.slow
def test_compiled_path_with_the_index_acts_exactly_as_brute_force_and_reference(airplane, small_trajectories,
                                                                                 monkeypatch):
    monkeypatch.setattr(compiled, "INDEX_MIN_CONTROLLERS", 20)
    gen = airplane_library(airplane, small_trajectories)
    assert len(gen) >= 20 and gen.policy_path == "compiled" and gen.path.selection_method == "indexed"
    brute = gen.compiled_policy.with_index(False)
    probes = probe_states(gen, 80)
    n_uncovered = 0
    for state, cond in probes:
        u, dt, sel = gen.act(state, cond)
        u_b, dt_b, k_b, cov_b, knot_b = brute.act(state, cond)
        assert (sel.index, sel.covered, sel.knot) == (k_b, cov_b, knot_b)
        np.testing.assert_array_equal(u, u_b)
        assert dt == dt_b
        ref = gen.select_reference(gen.feature_row(state, cond))
        assert (sel.index, sel.covered, sel.knot) == (ref.index, ref.covered, ref.knot)
        n_uncovered += not sel.covered
    assert 0 < n_uncovered < len(probes)
    X, C = np.array([p[0] for p in probes]), np.array([p[1] for p in probes])
    U, DT, bsel = gen.act_batch(X, C)  # the batch kernel with the index, row by row as single steps
    U_b, DT_b, index_b, covered_b, knots_b = brute.act_batch(X, C)
    np.testing.assert_array_equal(U, U_b)
    np.testing.assert_array_equal(DT, DT_b)
    np.testing.assert_array_equal(bsel.index, index_b)
    np.testing.assert_array_equal(bsel.covered, covered_b)
    np.testing.assert_array_equal(bsel.knot, knots_b)


def test_the_index_is_used_from_the_crossover_on(airplane, small_trajectories, monkeypatch):
    gen = airplane_library(airplane, small_trajectories, copies=1)
    monkeypatch.setattr(compiled, "INDEX_MIN_CONTROLLERS", len(gen) + 1)
    assert gen.path.selection_method == "brute_force"
    monkeypatch.setattr(compiled, "INDEX_MIN_CONTROLLERS", len(gen))
    assert gen.with_compiled(True).path.selection_method == "indexed"


@pytest.mark.parametrize("rule", [SelectionRule(sticky=True, progress=True, knot_query=True),
                                  SelectionRule(fallback="nearest_knot")])
@pytest.mark.slow
def test_stateful_rules_with_the_index_roll_out_as_the_reference(airplane, small_trajectories, monkeypatch, rule):
    monkeypatch.setattr(compiled, "INDEX_MIN_CONTROLLERS", 20)
    spec = ControllerSpec("rf", RandomForest(3, bootstrap=False), True)
    gen = airplane_library(airplane, small_trajectories, copies=3, spec=spec, rule=rule)
    assert gen.policy_path == "compiled" and gen.path.selection_method == "indexed"
    ref = gen.with_compiled(False)
    tasks = airplane.sample_tasks(3, np.random.default_rng(7))
    for task in tasks:
        a, b = rollout(airplane, generator_policy(gen), task, 40), rollout(airplane, generator_policy(ref), task, 40)
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.covered, b.covered)
        np.testing.assert_allclose(a.controls, b.controls, rtol=0, atol=1e-9)
    batch = rollout_batch(airplane, gen, tasks, 40)  # one memory per instance, the index inside
    for task, r in zip(tasks, batch):
        np.testing.assert_array_equal(r.selected, rollout(airplane, generator_policy(gen), task, 40).selected)


def test_a_jump_to_a_far_region_restarts_at_the_root_and_still_makes_the_brute_force_choice():
    """The last choice's leaf may be far from every query of a new task (its kernel-mean bound
    at the far constant); the search then starts at the root: the same choices, ties included,
    covered or not, and the next search starts at the new choice."""
    rng = np.random.default_rng(21)
    near, far = random_library(rng, 120, 3, duplicates=20, clusters=2), random_library(rng, 80, 3, clusters=1)
    plans = near + [p + 40.0 for p in far]  # a second region of plans, kernel-far from the first
    sel, idx = tables_and_index(plans, "mmd")
    state, order = idx[-1], idx[1]
    far_positions = [p for p in range(len(plans)) if order[p] >= len(near)]
    n_uncovered = 0
    for q in queries(rng, near, 40):
        ref = compiled.select_row(q, sel, ())
        n_uncovered += not ref[1]
        state[0] = far_positions[int(rng.integers(len(far_positions)))]
        assert compiled.select_row(q, sel, idx) == ref
        assert order[state[0]] == ref[0]
    assert 0 < n_uncovered < 40
