"""The hand's start registration (domain.register_start) and its disturbance-robust oracle
(oracle.disturbance_draws): the goal frame, its symmetry, the policy seam, validation."""

import math
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("cma")

from conftest import one_error_line, run_script  # noqa: E402
from domains.manip import plans  # noqa: E402
from domains.manip.domain import ManipDomain  # noqa: E402
from domains.manip.model import N_HAND, OBJ_POS, OBJ_QUAT  # noqa: E402
from domains.manip.oracle import ManipCMAOracle  # noqa: E402
from toil.domain import Disturbance, StartRegistration, Task  # noqa: E402
from toil.errors import ConfigError  # noqa: E402
from toil.rollout import generator_policy, in_start_frame, plan_policy, registers_start, rollout  # noqa: E402

P = np.array([0.01, 0.0, 0.05, 0.035, 0.16])


@pytest.fixture(scope="module")
def domain():
    return ManipDomain(register_start=True)


def guess_push(domain):
    scene = domain.scene(P)
    z = plans.initial_guess("push", scene, P[None, :3], domain.hand.table_friction)
    return plans.build_plan("push", domain.x0, scene, z)


def start_at(domain, xy, yaw=0.0):
    x = domain.x0.copy()
    x[OBJ_POS.start:OBJ_POS.start + 2] = xy
    x[OBJ_QUAT] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return x


def on_circle(domain, angle):
    """A start on the circle about the goal through home, turned by `angle` about the goal."""
    g = np.asarray(domain.goal)
    c, s = math.cos(angle), math.sin(angle)
    return g + np.array([[c, -s], [s, c]]) @ (domain.x0[OBJ_POS][:2] - g)


def test_the_hand_offers_registration_and_it_is_off_by_default():
    plain = ManipDomain()
    assert isinstance(plain, StartRegistration) and not registers_start(plain)
    assert registers_start(ManipDomain(register_start=True))


@pytest.mark.parametrize("bad", ["yes", 1, None])
def test_register_start_must_be_a_boolean(bad):
    with pytest.raises(ConfigError, match=r"domain\.register_start"):
        ManipDomain(register_start=bad)


def test_bad_register_start_on_the_command_line_is_one_line_and_exit_2(tmp_path):
    out = run_script("train.py", "domain=manip", "domain.register_start=maybe", f"hydra.run.dir={tmp_path}/run",
                     "n_train=1", "n_test=1")
    assert "domain.register_start" in one_error_line(out)


def test_home_and_mid_episode_states_get_no_frame(domain):
    assert domain.start_frame(domain.x0) is None
    moved = start_at(domain, [0.01, 0.0])
    moved[0] += 0.02  # the palm has left home: a coverage-loop state, not an episode start
    assert domain.start_frame(moved) is None
    tipped = start_at(domain, [0.01, 0.0])
    tipped[OBJ_QUAT] = [math.cos(0.1), math.sin(0.1), 0.0, 0.0]
    assert domain.start_frame(tipped) is None
    assert domain.start_frame(start_at(domain, [0.0, 0.0], yaw=0.2)) is not None  # only turned: a frame too


def test_the_frame_maps_the_cylinders_start_onto_home(domain):
    x = start_at(domain, [-0.012, 0.017], yaw=0.3)
    frame = domain.start_frame(x)
    seen = frame.to_plan(x)
    np.testing.assert_allclose(seen[OBJ_POS][:2], domain.x0[OBJ_POS][:2], atol=1e-12)
    assert seen[OBJ_POS][2] == x[OBJ_POS][2]
    np.testing.assert_allclose(np.linalg.norm(seen[OBJ_QUAT]), 1.0)
    np.testing.assert_allclose(seen[OBJ_QUAT], [1.0, 0.0, 0.0, 0.0], atol=1e-12)  # relabelled to yaw 0
    assert frame.body_turn == pytest.approx(0.3 - frame.angle)
    # the COM turns with the body axes (observable condition); radius and length do not
    com = np.array([0.02, 0.0, 0.05])
    turned = frame.plan_condition(com)
    np.testing.assert_allclose(turned, [0.02 * math.cos(frame.body_turn), 0.02 * math.sin(frame.body_turn), 0.05])
    np.testing.assert_array_equal(frame.plan_condition([0.035, 0.16]), [0.035, 0.16])
    # a plan-frame control maps back onto the world and stays within the servo ranges
    u = domain.x0[-N_HAND:].copy()
    world = frame.from_plan(u)
    assert np.all(world >= domain._ctrl_low) and np.all(world <= domain._ctrl_high)
    assert world[3] == pytest.approx(u[3] + frame.angle)
    np.testing.assert_allclose(frame.to_plan(np.r_[domain.x0[:-N_HAND], world])[-N_HAND:], u, atol=1e-12)


def test_a_turn_about_the_goal_is_a_symmetry_of_the_scene(domain):
    """A push from home and the same push from a start turned 0.1 rad about the goal, run in its
    frame: the plan-frame paths agree (the turn is exact; only the radial scale approximates)."""
    targets, durations = guess_push(domain)
    task = Task(params=P, condition=P[:3])
    home = rollout(domain, plan_policy(targets, durations), task, len(durations))
    x = start_at(domain, on_circle(domain, 0.1), yaw=0.1)  # the whole scene turned: cylinder and COM too
    frame = domain.start_frame(x)
    assert frame.scale == pytest.approx(1.0) and frame.angle == pytest.approx(0.1)
    assert frame.body_turn == pytest.approx(0.0, abs=1e-12)
    turned = rollout(domain, in_start_frame(domain, plan_policy(targets, durations)), task, len(durations), x0=x)
    assert home.outcome == turned.outcome and home.n_steps == turned.n_steps
    seen = np.stack([frame.to_plan(s) for s in turned.states[:turned.n_steps + 1]])
    ref = home.states[:home.n_steps + 1]
    assert np.abs(seen[:, OBJ_POS] - ref[:, OBJ_POS]).max() < 1e-5  # m: the cylinder's path, in the plan frame
    # only the hand's start differs (home is not turned); its servo has caught up by the end
    assert np.abs(seen[-1, :N_HAND] - ref[-1, :N_HAND]).max() < 1e-3
    # the rollout records what the world executed: the plan's controls turned back
    np.testing.assert_allclose(turned.controls[0], frame.from_plan(targets[0]))


def test_a_registered_plan_reaches_the_goal_from_a_displaced_start(domain):
    targets, durations = guess_push(domain)
    task = Task(params=P, condition=P[:3])
    assert rollout(domain, plan_policy(targets, durations), task, len(durations)).success
    x = start_at(domain, [-0.02, 0.025])
    plain = rollout(domain, plan_policy(targets, durations), task, len(durations), x0=x)
    framed = rollout(domain, in_start_frame(domain, plan_policy(targets, durations)), task, len(durations), x0=x)
    assert framed.success and not plain.success, (plain.outcome, framed.outcome)


def test_registration_changes_nothing_from_home(domain):
    targets, durations = guess_push(domain)
    task = Task(params=P, condition=P[:3])
    a = rollout(domain, plan_policy(targets, durations), task, len(durations))
    b = rollout(domain, in_start_frame(domain, plan_policy(targets, durations)), task, len(durations))
    assert np.array_equal(a.states, b.states) and np.array_equal(a.controls, b.controls)


def test_a_domain_without_registration_is_refused(airplane):
    with pytest.raises(TypeError, match="cannot register starts"):
        in_start_frame(airplane, plan_policy(np.zeros((1, 2)), np.ones(1)))


def test_generator_policy_registers_only_where_the_domain_says(domain):
    class OnePlan:  # the smallest generator: replays one plan, stateless
        class rule:
            stateful = False

        recovery = ()  # no recovery plans (toil/recovery.py)

        def __init__(self, dom, targets, durations):
            self.domain, self.targets, self.durations = dom, targets, durations
            self.seen = []

        def prepare(self):
            pass

        def act(self, state, condition):
            self.seen.append(np.array(state))
            k = len(self.seen) - 1
            return self.targets[min(k, len(self.targets) - 1)], float(self.durations[min(k, len(self.durations) - 1)]), None

    targets, durations = guess_push(domain)
    x = start_at(domain, [0.012, -0.01])
    for dom, framed in ((domain, True), (ManipDomain(), False)):
        gen = OnePlan(dom, targets, durations)
        policy = generator_policy(gen)
        u, _, _ = policy(x, P[:3], 0)
        frame = domain.start_frame(x)
        if framed:
            np.testing.assert_allclose(gen.seen[0], frame.to_plan(x))
            np.testing.assert_allclose(u, frame.from_plan(targets[0]))
        else:
            assert np.array_equal(gen.seen[0], x) and np.array_equal(u, targets[0])


# -- the oracle's disturbance draws -----------------------------------------------------------
@pytest.mark.parametrize("key, bad", [("disturbance_draws", -1), ("disturbance_draws", 1.5),
                                      ("disturbance_level", 0), ("disturbance_level", "high"),
                                      ("disturbance_pass", 1.5), ("disturbance_start", "no")])
def test_bad_disturbance_draw_options_are_config_errors(domain, key, bad):
    with pytest.raises(ConfigError, match=rf"oracle\.{key}"):
        ManipCMAOracle(domain, **{key: bad})


def test_draws_are_reproducible_and_keep_the_start_when_asked(domain):
    samples = P[None]
    oracle = ManipCMAOracle(domain, disturbance_draws=3, disturbance_level=1.5)
    a = oracle.draws_for(domain.x0, samples, np.random.default_rng(4))
    b = oracle.draws_for(domain.x0, samples, np.random.default_rng(4))
    assert len(a) == 3 and all(np.array_equal(x.shocks, y.shocks) and np.array_equal(x.start, y.start) for x, y in zip(a, b))
    assert all(x.shocks.shape == (plans.N_KNOTS, domain.shock_dim) and x.shocks.any() for x in a)
    assert all(not np.array_equal(x.start[OBJ_POS], domain.x0[OBJ_POS]) for x in a)
    kept = ManipCMAOracle(domain, disturbance_draws=3, disturbance_level=1.5, disturbance_start=False)
    assert all(np.array_equal(x.start, domain.x0) for x in kept.draws_for(domain.x0, samples, np.random.default_rng(4)))
    assert ManipCMAOracle(domain).draws_for(domain.x0, samples, np.random.default_rng(4)) == []


def test_a_draws_verdict_is_the_disturbed_rollouts(domain):
    """What the oracle counts as a draw passed is what a run-time disturbed rollout of the same
    plan under the same realisation gives."""
    oracle = ManipCMAOracle(domain, disturbance_draws=6, disturbance_level=2.0)
    samples = P[None]
    draws = oracle.draws_for(domain.x0, samples, np.random.default_rng(9))
    z = plans.initial_guess("push", domain.scene(P), P[None, :3], domain.hand.table_friction)
    _, success, _, passed = oracle._score(domain.x0, "push", z[None], samples, draws)
    targets, durations = plans.build_plan("push", domain.x0, domain.scene(P), z)
    shaken = domain.at_disturbance_level(2.0)
    verdicts = []
    for d in draws:
        task = Task(params=P, condition=P[:3], disturbance=Disturbance(start=d.start, shocks=d.shocks))
        verdicts.append(rollout(shaken, plan_policy(targets, durations), task, plans.N_KNOTS).success)
    assert success[0]  # undisturbed, the guess succeeds
    assert passed[0] == sum(verdicts) and 0 < sum(verdicts) < len(draws), verdicts
    # under no draws the score is the undisturbed one alone
    alone = oracle._score(domain.x0, "push", z[None], samples)
    assert alone[3][0] == 0 and alone[1][0]


def test_rollout_batch_equals_one_by_one_in_start_frames():
    """The batched rollout gives every instance its own start frame, as a rollout alone does."""
    from toil.controllers import ControllerSpec
    from toil.generator import FeatureScaler, TrajectoryGenerator, build_local_controller
    from toil.rollout import rollout_batch
    from toil.types import Trajectory

    dom = ManipDomain(register_start=True, disturbance={"level": 1.0})
    trajs = []
    for com in ([0.01, 0.0, 0.05], [-0.01, 0.01, 0.04]):
        p = np.array([*com, 0.035, 0.16])
        scene = dom.scene(p)
        z = plans.initial_guess("push", scene, p[None, :3], dom.hand.table_friction)
        targets, durations = plans.build_plan("push", dom.x0, scene, z)
        _, _, knots = dom.judge_plan(dom.x0, targets, durations, p)
        n = len(knots) - 1
        trajs.append(Trajectory(states=knots, controls=targets[:n], durations=durations[:n], params=p, condition=p[:3]))
    spec = ControllerSpec("plain", None, False)
    scaler = FeatureScaler().fit(np.vstack([dom.features(t.states, t.condition) for t in trajs]))
    gen = TrajectoryGenerator(dom, scaler, 0.5, spec, (0,))
    for t in trajs:
        gen.add(build_local_controller(dom, t, scaler, spec, (0,)))
    moved = Disturbance(start=start_at(dom, [-0.02, 0.025], 0.2), shocks=np.zeros((12, dom.shock_dim)))
    tasks = [Task(params=trajs[0].params, condition=trajs[0].condition, disturbance=moved),
             Task(params=trajs[1].params, condition=trajs[1].condition)]
    alone = [rollout(dom, generator_policy(gen), t, 12) for t in tasks]
    batched = rollout_batch(dom, gen, tasks, 12)
    for a, b in zip(alone, batched):
        assert a.outcome == b.outcome and np.array_equal(a.states, b.states) and np.array_equal(a.controls, b.controls)
    frame = dom.start_frame(moved.start)
    # the moved start ran in its frame: the generator saw the plan-frame state and condition
    u, _, _ = gen.act(frame.to_plan(moved.start), frame.plan_condition(tasks[0].condition))
    np.testing.assert_array_equal(alone[0].controls[0], frame.from_plan(u))
    assert not np.allclose(frame.from_plan(u), u)
    home, _, _ = gen.act(dom.x0, tasks[1].condition)  # home: no frame
    np.testing.assert_array_equal(alone[1].controls[0], home)


def test_oracle_draw_options_on_the_command_line_are_one_line_and_exit_2(tmp_path):
    out = run_script("train.py", "domain=manip", "+oracle.disturbance_draws=-2", f"hydra.run.dir={tmp_path}/run",
                     "n_train=1", "n_test=1")
    assert "oracle.disturbance_draws" in one_error_line(out)


@pytest.mark.slow
def test_robustness_refuses_a_registered_table_where_the_domain_cannot_register(tmp_path):
    out = run_script("robustness.py", "robustness.methods=[toil,nearest_registered]", "n_train=1", "n_test=1",
                     f"hydra.run.dir={tmp_path}/run")
    assert "nearest_registered" in one_error_line(out)


@pytest.mark.parametrize("setting, rating, recovery", [("observable", 400, 30), ("partial", 200, 0)])
def test_the_disturbance_switch_builds_a_registering_domain_and_a_drawing_oracle(setting, rating, recovery):
    """domain.disturbance.level > 0 alone turns on what the hand declares for disturbances
    (conf/tuned/): the start's frame, lift-first plans scored under noise draws, the start rating,
    the observable hand's recovery plans; a key the user sets still wins."""
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR, build_domain, instantiate_checked

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["domain=manip", f"setting={setting}", "domain.disturbance.level=1.5"])
        plain = compose("config", overrides=["domain=manip", f"setting={setting}"])
        mine = compose("config", overrides=["domain=manip", f"setting={setting}", "domain.disturbance.level=1",
                                            "oracle.disturbance_draws=3", "algo.start_rating.tasks=50"])
    dom = build_domain(cfg)
    assert registers_start(dom) and dom.disturbance_level == 1.5
    oracle = instantiate_checked(cfg.oracle, domain=dom)
    assert (oracle.disturbance_draws, oracle.disturbance_level, oracle.disturbance_pass, oracle.disturbance_start,
            oracle.min_generations, oracle.families) == (8, 1.5, 0.75, False, 3, ["lift", "push"])
    assert (cfg.algo.start_rating.tasks, cfg.algo.start_rating.level, cfg.algo.recovery.draws) == (rating, 1.5, recovery)
    assert plain.oracle.disturbance_draws == 0 and not plain.domain.register_start
    assert (plain.algo.start_rating.tasks, plain.algo.recovery.draws) == (0, 0)
    assert (mine.oracle.disturbance_draws, mine.algo.start_rating.tasks, mine.domain.register_start) == (3, 50, True)
