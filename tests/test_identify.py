"""`detector.identify=plan`: commit to the first pick's plan, then use the member whose parameters
the observed transitions favour. Checked on hand-made plans against the airplane's own simulator
(no oracle), and in a tiny partial run end to end."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import run_script
from domains.airplane import dynamics
from domains.airplane.domain import AirplaneDomain
from toil.domain import Task
from toil.errors import ConfigError
from toil.generator import ControllerSpec, FeatureScaler, SelectionRule, TrajectoryGenerator, build_local_controller
from toil.rollout import generator_policy, rollout, rollout_batch
from toil.types import Trajectory

ROOT = Path(__file__).resolve().parent.parent
GAINS = (0.6, 1.0, 1.4)
IDENTIFY = SelectionRule(sticky=True, progress=True, identify="plan")


@pytest.fixture(scope="module")
def open_sky():
    return AirplaneDomain(obstacles=(), goal=(0.0, 400.0))  # no obstacle, far goal: rollouts run their steps


def plan(domain, controls, mass, gains=GAINS):
    """One shared control sequence simulated under each gain: a robust plan's local trajectories."""
    controls = np.asarray(controls, float)[:, None]
    durations = np.full(len(controls), 0.4)
    out = []
    for g in gains:
        _, knots = dynamics.simulate_path(domain.x0, controls, durations, 15.0, g, domain.max_substep)
        out.append(Trajectory(states=knots, controls=controls, durations=durations, params=np.array([15.0, g]),
                              condition=np.array([mass])))
    return out


def generator(domain, rule, sluggish=GAINS):
    """Two plans: one for mass 1.0 (gains GAINS), one for mass 1.6 (gains `sluggish`)."""
    trajs = plan(domain, [0.8, 0.4, -0.6, -0.5, 0.3, 0.2, 0.0, -0.1], 1.0) + \
        plan(domain, [-0.7, -0.2, 0.5, 0.4, -0.2, 0.0, 0.1, 0.0], 1.6, sluggish)
    scaler = FeatureScaler(4.0, 1).fit(np.vstack([domain.features(t.states, t.condition) for t in trajs]))
    spec = ControllerSpec("tvlqr", None, True)
    gen = TrajectoryGenerator(domain, scaler, 2.0, spec, (), rule=rule)
    for t in trajs:
        gen.add(build_local_controller(domain, t, scaler, spec, ()))
    return gen


def test_plans_are_the_controllers_sharing_a_control_sequence(open_sky):
    ref = generator(open_sky, IDENTIFY)._reference().selection
    assert [ref.plan_of(k).tolist() for k in range(6)] == [[0, 1, 2]] * 3 + [[3, 4, 5]] * 3


@pytest.mark.parametrize("true_member", [0, 1, 2])
@pytest.mark.slow
def test_the_member_whose_gain_the_state_shows_is_used_after_the_first_step(open_sky, true_member):
    gen = generator(open_sky, IDENTIFY)
    task = Task(params=np.array([15.0, GAINS[true_member]]), condition=np.array([1.0]))
    r = rollout(open_sky, generator_policy(gen), task, 8)
    assert gen.policy_path == "compiled"  # the prediction by the domain's TransitionKernel
    first = int(r.selected[0])
    assert first in (0, 1, 2)  # the observation's plan
    # step 1 has seen one transition under a nonzero control: the true gain's member from then on
    assert np.all(r.selected[1:r.n_steps] == true_member), r.selected[:r.n_steps]
    # it predicts every transition exactly, so its path is followed with no correction: the knots
    np.testing.assert_allclose(r.states[r.n_steps], gen.controllers[true_member].trajectory.states[r.n_steps],
                               atol=1e-9)


def test_prediction_errors_rank_the_members_by_their_gain(open_sky):
    gen = generator(open_sky, IDENTIFY)
    ref = gen._reference()
    memory = gen.new_memory()
    task_gain = 1.3  # between two members, nearer the largest
    x = open_sky.x0.copy()
    for step in range(3):
        u, dt, sel = ref.act(x, np.array([1.0]), memory=memory)
        x = open_sky.step(x, u, dt, np.array([15.0, task_gain])).next_state
    ref.selection.observe(memory, x)
    assert memory.plan.tolist() == [0, 1, 2]
    assert np.argsort(memory.errors).tolist() == [2, 1, 0] and memory.errors.min() > 0


@pytest.mark.parametrize("identify, plan_used", [("plan", (0, 1, 2)), ("library", (3, 4, 5))])
def test_a_gain_outside_the_first_plan_moves_library_identification_to_the_plan_that_has_it(
        open_sky, identify, plan_used):
    rule = SelectionRule(sticky=True, progress=True, identify=identify)
    gen = generator(open_sky, rule, sluggish=(0.25, 0.3, 0.35))
    task = Task(params=np.array([15.0, 0.3]), condition=np.array([1.0]))  # the mass-1.0 plan's prior, a sluggish gain
    r = rollout(open_sky, generator_policy(gen), task, 8)
    assert int(r.selected[0]) in (0, 1, 2)  # the observation's plan first
    used = set(r.selected[1:r.n_steps].tolist())
    assert used <= set(plan_used), r.selected[:r.n_steps]
    if identify == "plan":
        assert used == {0}  # the member nearest the true gain, within the committed plan
    else:
        assert int(r.selected[r.n_steps - 1]) == 4  # then the member with the true gain, in that plan


def test_without_a_memory_the_rule_is_the_papers_and_batches_equal_one_by_one(open_sky):
    gen = generator(open_sky, IDENTIFY)
    paper = generator(open_sky, SelectionRule())
    row = gen.feature_row(open_sky.x0, np.array([1.6]))
    assert gen.select(row)[:3] == paper.select(row)[:3]
    tasks = [Task(params=np.array([15.0, g]), condition=np.array([m])) for g, m in ((0.7, 1.0), (1.3, 1.6), (1.0, 1.2))]
    one = [rollout(open_sky, generator_policy(gen), t, 8) for t in tasks]
    many = rollout_batch(open_sky, gen, tasks, 8)
    for a, b in zip(one, many):
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_allclose(a.states, b.states, atol=1e-12)


@pytest.mark.parametrize("rule", [SelectionRule(sticky=True, progress=True), IDENTIFY,
                                  SelectionRule(sticky=True, progress=True, identify="library")])
def test_a_recording_replays_a_stateful_rule_with_its_memory(open_sky, rule):
    """log=rerun replays every rollout's choices (toil/recording.py); a stateful rule's depend on
    its memory, so the paper's stateless rule would differ from step 1 or 2 on."""
    from toil.recording import replay_decisions

    gen = generator(open_sky, rule)
    r = rollout(open_sky, generator_policy(gen), Task(params=np.array([15.0, 1.4]), condition=np.array([1.0])), 8)
    paper = [gen.select(gen.feature_row(r.states[t], r.condition)).index for t in range(r.n_steps)]
    assert paper != r.selected[:r.n_steps].tolist()  # the memory matters on this rollout
    d = replay_decisions(gen, r)
    np.testing.assert_array_equal(d.selected, r.selected[:r.n_steps])
    assert d.scores.shape == (r.n_steps, len(gen))
    tampered = dataclasses.replace(r, selected=np.concatenate([[(r.selected[0] + 1) % 6], r.selected[1:]]))
    with pytest.raises(RuntimeError, match="differs from the rollout at step 0"):
        replay_decisions(gen, tampered)


def test_bad_identify_is_a_config_error_and_save_load_keeps_it(open_sky, tmp_path):
    with pytest.raises(ConfigError, match="detector.identify"):
        SelectionRule.from_config({"identify": "bogus"})
    gen = generator(open_sky, IDENTIFY)
    gen.save(tmp_path / "g.npz")
    back = TrajectoryGenerator.load(tmp_path / "g.npz", open_sky)
    assert back.rule == IDENTIFY and back.policy_path == "compiled"
    # a reader that predates identify refuses the file rather than fly it with the paper's rule
    assert json.loads(str(np.load(tmp_path / "g.npz")["meta"]))["version"] == 3
    generator(open_sky, SelectionRule()).save(tmp_path / "plain.npz")
    assert json.loads(str(np.load(tmp_path / "plain.npz")["meta"]))["version"] == 2


def run(script, *args):
    return run_script(script, *args, timeout=900)


@pytest.mark.slow
def test_tiny_partial_run_with_identify_is_checked_from_outside_and_reloads(tmp_path):
    out = tmp_path / "run"
    res = run("train.py", f"hydra.run.dir={out}", "setting=partial", "n_train=3", "n_test=3", "n_val=3",
              "oracle.n_retries=0", "algo.max_passes=0", "detector.sticky=true", "detector.progress=true",
              "detector.identify=library")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["policy_path"] == "compiled" and m["n_test"] == 3
    check = run("check_rollouts.py", str(out))
    assert check.returncode == 0 and "3/3 verdicts agree" in check.stdout, check.stdout + check.stderr
    again = run("evaluate.py", f"run_dir={out}", f"out_dir={tmp_path / 'eval'}")
    assert again.returncode == 0, again.stderr[-2000:]
    a, b = np.load(out / "rollouts.npz"), np.load(tmp_path / "eval" / "rollouts.npz")
    for key in ("selected", "states", "success"):
        np.testing.assert_array_equal(a[key], b[key])
    bad = run("train.py", f"hydra.run.dir={tmp_path / 'bad'}", "setting=partial", "detector.identify=sample")
    assert bad.returncode == 2 and "detector.identify" in bad.stderr and "plan" in bad.stderr


@pytest.mark.parametrize("loop", [["algo.max_passes=5"], ["algo.coverage=adaptive"]])  # the rest: the truth table below
@pytest.mark.slow
def test_identify_with_a_coverage_loop_calling_mid_rollout_is_refused_before_any_oracle_call(tmp_path, loop):
    """The paper's loop (the partial airplane's default turns it off: algo.max_passes=0) and the adaptive loop calling from an
    uncovered state add plans that start mid-rollout, which a rollout's identification never
    flies: a clear refusal rather than oracle calls that repair nothing."""
    out = run("train.py", f"hydra.run.dir={tmp_path}", "setting=partial", "detector.identify=library", *loop)
    assert out.returncode == 2 and "detector.identify" in out.stderr, out.stderr
    assert "algo.max_passes=0" in out.stderr and "algo.call_from=x0" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert not list((tmp_path / "oracle").glob("*.npz"))


def test_which_coverage_loops_add_only_whole_plans():
    from toil.algorithms.toil import loop_adds_whole_plans
    from toil.coverage import AdaptiveOptions

    def adaptive(**kw):
        return AdaptiveOptions(target_success=0.9, max_oracle_calls=10, seed=0, setting=None, **kw)

    assert loop_adds_whole_plans("sequential", 0, None) and not loop_adds_whole_plans("sequential", 1, None)
    assert not loop_adds_whole_plans("batched", 2, None)
    assert loop_adds_whole_plans("adaptive", 5, adaptive(call_from="x0"))  # max_passes does not apply there
    assert not loop_adds_whole_plans("adaptive", 0, adaptive())  # first_uncovered
    assert not loop_adds_whole_plans("adaptive", 0, adaptive(call_from="before_failure"))
    assert not loop_adds_whole_plans("adaptive", 0, adaptive(call_from="x0", call_uncovered=True))


@pytest.mark.slow
def test_identify_with_the_adaptive_loop_from_x0_adds_whole_plans_and_certifies(tmp_path):
    """algo.coverage=adaptive algo.call_from=x0: every call plans a fresh task from its x0, so each
    added plan is one a later rollout's first step can pick and identify within."""
    out = tmp_path / "run"
    res = run("train.py", f"hydra.run.dir={out}", "setting=partial", "n_train=2", "n_test=3", "n_val=2",
              "oracle.n_retries=0", "setting.n_samples=3", "algo.coverage=adaptive", "algo.call_from=x0",
              "algo.target_success=0.5", "algo.max_oracle_calls=4", "algo.fresh_per_pass=2", "algo.n_certify=4",
              "detector.sticky=true", "detector.progress=true", "detector.identify=library")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["policy_path"] == "compiled" and m["oracle_calls"] <= 4
    assert m["certified_success_lcb"] is not None and m["adaptive_calls_uncovered"] == 0
    events = [json.loads(str(np.load(p)["meta"]))["event"] for p in sorted((out / "oracle").glob("*.npz"))]
    x0 = [0.0, 0.0, 0.0, 0.0]
    assert events and all(e["x0"] == x0 for e in events), events  # every plan starts where a rollout does


@pytest.mark.parametrize("identify", ["plan", "library"])
def test_identify_on_the_compiled_path_makes_the_reference_paths_rollouts(open_sky, identify):
    """Whole rollouts, one `SelectionMemory` each: the same picks, knots and controls as the
    reference path (the prediction by the domain's TransitionKernel, the errors in the kernel)."""
    rule = SelectionRule(sticky=True, progress=True, identify=identify)
    gen = generator(open_sky, rule, sluggish=(0.25, 0.3, 0.35))
    ref = gen.with_compiled(False)
    assert gen.policy_path == "compiled" and ref.policy_path == "reference"
    tasks = [Task(params=np.array([15.0, g]), condition=np.array([m]))
             for g, m in ((0.3, 1.0), (1.3, 1.6), (0.6, 1.0), (1.0, 1.2), (0.33, 1.6))]
    for task in tasks:
        a, b = rollout(open_sky, generator_policy(gen), task, 8), rollout(open_sky, generator_policy(ref), task, 8)
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.covered, b.covered)
        np.testing.assert_allclose(a.controls, b.controls, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.durations, b.durations, rtol=0, atol=1e-9)
    one = [rollout(open_sky, generator_policy(gen), t, 8) for t in tasks]
    for a, b in zip(one, rollout_batch(open_sky, gen, tasks, 8)):  # batched: one memory per instance
        np.testing.assert_array_equal(a.selected, b.selected)
        np.testing.assert_array_equal(a.controls, b.controls)


def test_the_compiled_transition_is_step_batchs_and_identify_without_one_runs_on_the_reference(open_sky):
    kernel = open_sky.transition_kernel()
    rng = np.random.default_rng(4)
    for dp in (2, 5):
        x, u, dt = rng.normal(0, 2, 4), rng.normal(0, 1, 1), 0.37
        params = rng.uniform(0.1, 20.0, (6, dp))
        out = np.empty((6, 4))
        kernel(x, u, dt, params, open_sky.n_substeps(dt), out)
        expected = open_sky.step_batch(np.repeat(x[None], 6, 0), np.repeat(u[None], 6, 0), np.full(6, dt), params,
                                       open_sky.n_substeps(dt))
        np.testing.assert_array_equal(out, expected)

    class NoKernel:  # the airplane without its compiled transition
        def __init__(self, base):
            self.base = base

        def __getattr__(self, name):
            if name == "transition_kernel":
                raise AttributeError(name)
            return getattr(self.base, name)

    gen = generator(NoKernel(open_sky), IDENTIFY)
    assert gen.policy_path == "reference" and "TransitionKernel" in gen.path.reason
