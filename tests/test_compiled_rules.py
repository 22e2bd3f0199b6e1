"""The hand's selection rule on the compiled path (toil/compiled_rules.py, `CompiledRowPath`): its
own compiled feature row, then the rule, the forest's feed-forward and the box clip in one call;
whole rollouts (one `SelectionMemory` each), a rated start (`act_on`, committed or not) and
batches equal the reference path's."""

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("cma")

from domains.manip import plans  # noqa: E402
from domains.manip.domain import ManipDomain  # noqa: E402
from toil.domain import Task  # noqa: E402
from toil.generator import (ControllerSpec, FeatureScaler, SelectionRule, TrajectoryGenerator,  # noqa: E402
                            build_local_controller)
from toil.learners.forest import RandomForest  # noqa: E402
from toil.rollout import generator_policy, rollout, rollout_batch  # noqa: E402
from toil.types import Trajectory  # noqa: E402

P = np.array([0.01, 0.0, 0.05, 0.035, 0.16])
HAND = SelectionRule(sticky=True, progress=True, knot_query=True, fallback="nearest_knot")  # the hand's default


@pytest.fixture(scope="module")
def domain():
    return ManipDomain()


def push_plan(domain, knots, params):
    scene = domain.scene(params)
    z = plans.initial_guess("push", scene, params[None, :3], domain.hand.table_friction)
    targets, durations = plans.build_plan("push", domain.x0, scene, z)
    _, _, states = domain.judge_plan(domain.x0, targets[:knots], durations[:knots], params)
    n = len(states) - 1
    return Trajectory(states=states, controls=targets[:n], durations=durations[:n], params=params,
                      condition=params[:3])


@pytest.fixture(scope="module")
def plans3(domain):
    return [push_plan(domain, 8, P + np.array([dx, 0.0, dz, 0.0, 0.0])) for dx, dz in
            ((0.0, 0.0), (-0.02, 0.02), (0.015, -0.01))]


def forest_generator(domain, trajectories, rule):
    spec = ControllerSpec("rf", RandomForest(5, bootstrap=False), False)
    feats = np.vstack([domain.features(t.states, t.condition) for t in trajectories])
    scaler = FeatureScaler(5.0, 3).fit(feats)
    gen = TrajectoryGenerator(domain, scaler, 0.5, spec, (), rule=rule)
    for t in trajectories:
        gen.add(build_local_controller(domain, t, scaler, spec, ()))
    return gen


@pytest.mark.parametrize("rule", [HAND, SelectionRule(sticky=True, progress=True),
                                  SelectionRule(fallback="nearest_knot")])
@pytest.mark.slow
def test_the_hands_rule_runs_compiled_as_on_the_reference(domain, plans3, rule):
    gen = forest_generator(domain, plans3, rule)
    ref = gen.with_compiled(False)
    assert gen.policy_path == "compiled" and ref.policy_path == "reference"
    tasks = [Task(params=P + np.array([d, 0.0, 0.0, 0.0, 0.0]), condition=(P + np.array([d, 0.0, 0.0, 0.0, 0.0]))[:3])
             for d in (0.0, -0.015, 0.01)]
    for task in tasks:
        a, b = rollout(domain, generator_policy(gen), task, 10), rollout(domain, generator_policy(ref), task, 10)
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.covered, b.covered)
        np.testing.assert_array_equal(a.controls, b.controls)  # the same floats: no feedback sum here
        np.testing.assert_array_equal(a.durations, b.durations)
        assert a.outcome == b.outcome
    for start, commit in ((1, True), (2, False)):  # a rated start (act_on), then the rule
        a = rollout(domain, generator_policy(gen, start=start, commit=commit), tasks[0], 10)
        b = rollout(domain, generator_policy(ref, start=start, commit=commit), tasks[0], 10)
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.controls, b.controls)
    one = [rollout(domain, generator_policy(gen), t, 10) for t in tasks]
    for a, b in zip(one, rollout_batch(domain, gen, tasks, 10)):  # one memory per instance
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.controls, b.controls)
