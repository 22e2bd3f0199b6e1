"""Recovery plans (toil/recovery.py, `algo.recovery`): the options, the hand's restart frame, the
policy at a plan's end, the generator file, and phase 4 in a tiny run."""

import json
import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("cma")

from conftest import one_error_line, replaying_generator, run_script  # noqa: E402
from domains.manip import plans  # noqa: E402
from domains.manip.domain import ManipDomain  # noqa: E402
from domains.manip.model import CTRL, OBJ_POS, OBJ_QUAT  # noqa: E402
from toil.domain import Task  # noqa: E402
from toil.errors import ConfigError  # noqa: E402
from toil.generator import SelectionRule, TrajectoryGenerator  # noqa: E402
from toil.recovery import RecoveryOptions, choose_recovery  # noqa: E402
from toil.rollout import generator_policy, rollout  # noqa: E402
from toil.types import Trajectory  # noqa: E402

P = np.array([0.01, 0.0, 0.05, 0.035, 0.16])
OBJ_XY = slice(OBJ_POS.start, OBJ_POS.start + 2)
RULE = SelectionRule(sticky=True, progress=True, knot_query=True, fallback="nearest_knot")


@pytest.fixture(scope="module")
def domain():
    return ManipDomain()


def cylinder_at(domain, xy, yaw=0.0):
    x = domain.x0.copy()
    x[OBJ_XY] = xy
    x[OBJ_QUAT] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return x


def verified_plan(domain, start, knots=None):
    """The quasi-static push guess from `start`, its first `knots` knots, as a verified Trajectory."""
    scene = domain.scene(P)
    z = plans.initial_guess("push", scene, P[None, :3], domain.hand.table_friction)
    targets, durations = plans.build_plan("push", start, scene, z)
    n = len(targets) if knots is None else knots
    _, _, states = domain.judge_plan(start, targets[:n], durations[:n], P)
    n = len(states) - 1
    return Trajectory(states=states, controls=targets[:n], durations=durations[:n], params=P, condition=P[:3])


def generator_of(domain, trajectories, recovery=()):
    return replaying_generator(domain, trajectories, RULE, recovery=recovery)


# -- options --------------------------------------------------------------------------------
@pytest.mark.parametrize("node, key", [({"draws": -1}, "draws"), ({"draws": 1.5}, "draws"), ({"level": 0}, "level"),
                                       ({"max_calls": 0}, "max_calls"), ({"drws": 2}, "drws")])
def test_bad_recovery_keys_are_named(node, key):
    from omegaconf import OmegaConf

    with pytest.raises(ConfigError, match=rf"algo\.recovery\.{key}"):
        RecoveryOptions.from_config(OmegaConf.create({"algo": {"recovery": node}}))


def test_recovery_needs_disturbances_restarts_and_progress(domain):
    from domains.airplane.domain import AirplaneDomain

    on = RecoveryOptions(draws=1)
    on.check_domain(domain, RULE)  # the hand has both capabilities
    with pytest.raises(ConfigError, match="RestartRegistration"):
        on.check_domain(AirplaneDomain(), RULE)
    with pytest.raises(ConfigError, match="progress"):
        on.check_domain(domain, SelectionRule(sticky=True))
    RecoveryOptions().check_domain(AirplaneDomain(), SelectionRule())  # off: nothing needed


@pytest.mark.slow
def test_a_bad_recovery_key_on_the_command_line_is_one_line_and_exit_2(tmp_path):
    out = run_script("train.py", "algo.recovery.draws=1", f"hydra.run.dir={tmp_path}")
    assert out.returncode == 2 and one_error_line(out) and "algo.recovery.draws=1" in out.stderr
    assert "RestartRegistration" in out.stderr


# -- the hand's restart frame ------------------------------------------------------------------
def test_the_restart_frame_puts_the_cylinder_where_the_start_has_it(domain):
    g = np.asarray(domain.goal)
    state = cylinder_at(domain, g + [0.004, 0.03], yaw=0.3)
    start = cylinder_at(domain, g + [-0.02, -0.01], yaw=-0.2)
    frame = domain.restart_frame(state, start)
    seen = frame.to_plan(state)
    np.testing.assert_allclose(seen[OBJ_XY], start[OBJ_XY], atol=1e-12)
    np.testing.assert_allclose(seen[OBJ_QUAT], start[OBJ_QUAT], atol=1e-12)  # the start's yaw
    np.testing.assert_allclose(frame.from_plan(seen[CTRL]), np.clip(state[CTRL], domain._ctrl_low, domain._ctrl_high),
                               atol=1e-12)  # its palm target, back in the world
    assert domain.restart_frame(cylinder_at(domain, g + [0.0005, 0.0]), start) is None  # at the goal: no direction
    same = domain.restart_frame(start, start)
    np.testing.assert_allclose(same.to_plan(start), start, atol=1e-12)


def test_a_plan_turned_about_the_goal_pushes_the_same_way(domain):
    """The restart frame's turn is a symmetry: a plan from `start`, run from `state` (the whole
    scene of start turned about the goal: hand, servo targets, cylinder) in the frame, moves the
    cylinder along the turned path. (Turned the other way, the push's palm yaw of about pi would
    pass the yaw hinge's range and saturate: the frame clips, so there it is not a symmetry.)"""
    from domains.manip.registration import CTRL_XY, CTRL_YAW, PALM_XY, PALM_YAW

    g = np.asarray(domain.goal)
    start = cylinder_at(domain, [-0.01, 0.02])
    plan = verified_plan(domain, start)
    angle = -0.4
    turn = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    state = start.copy()
    for xy in (PALM_XY, OBJ_XY, CTRL_XY):
        state[xy] = g + turn @ (start[xy] - g)
    state[PALM_YAW] += angle
    state[CTRL_YAW] += angle
    state[OBJ_QUAT] = [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]
    frame = domain.restart_frame(state, start)
    assert abs(frame.angle - angle) < 1e-12 and abs(frame.scale - 1.0) < 1e-12
    np.testing.assert_allclose(frame.to_plan(state), start, atol=1e-12)
    controls = np.array([frame.from_plan(u) for u in plan.controls])
    _, _, turned = domain.judge_plan(state, controls, plan.durations, P)
    n = min(len(turned), len(plan.states))
    expected = g + (plan.states[:n, OBJ_XY] - g) @ turn.T
    np.testing.assert_allclose(turned[:n, OBJ_XY], expected, atol=5e-4)  # m: contacts round differently


# -- the policy at a plan's end ----------------------------------------------------------------
@pytest.fixture(scope="module")
def short_library(domain):
    """A library whose one plan stops 6 knots into its push, and a recovery plan from where that
    plan has run out (after its knots and one step held at its last)."""
    first = verified_plan(domain, domain.x0, knots=6)
    held = rollout(domain, generator_policy(generator_of(domain, [first])), Task(params=P, condition=P[:3]), 20)
    recovery = verified_plan(domain, held.states[len(first.durations) + 1])
    return first, recovery


def test_where_the_kept_plan_runs_out_the_recovery_plan_runs(domain, short_library):
    first, recovery = short_library
    task = Task(params=P, condition=P[:3])
    held = rollout(domain, generator_policy(generator_of(domain, [first])), task, 20)
    assert not held.success and held.n_steps == 20  # without recovery: the last knot, held to the end
    ran_out = []
    gen = generator_of(domain, [first], recovery=(recovery,))
    run = rollout(domain, generator_policy(gen, ran_out=ran_out), task, 20)
    n = len(first.durations) + 1  # its knots, then one step at its final knot (the hold)
    np.testing.assert_array_equal(run.controls[:n], held.controls[:n])  # its own plan first, unchanged
    assert [s for s, _ in ran_out][:1] == [n] and np.array_equal(ran_out[0][1], run.states[n])
    k = min(run.n_steps - n, len(recovery.durations))
    np.testing.assert_allclose(run.controls[n:n + k], recovery.controls[:k], atol=1e-12)  # the same state: no turn
    assert np.all(run.selected[n:run.n_steps] == -1) and np.all(run.selected[:n] == 0)
    choice = choose_recovery(gen, run.states[n], task.condition)
    assert choice.index == 0 and choice.distance < 1e-9


def test_the_recovery_plan_nearest_in_its_frame_is_chosen(domain, short_library):
    first, recovery = short_library
    g = np.asarray(domain.goal)
    elsewhere = verified_plan(domain, cylinder_at(domain, g + [-0.03, 0.04]))
    gen = generator_of(domain, [first], recovery=(elsewhere, recovery))
    assert choose_recovery(gen, recovery.states[0], P[:3]).index == 1
    assert choose_recovery(gen, elsewhere.states[0], P[:3]).index == 0


def test_recovery_plans_are_saved_with_the_generator(domain, short_library, tmp_path):
    first, recovery = short_library
    gen = generator_of(domain, [first], recovery=(recovery,))
    gen.save(tmp_path / "g.npz")
    back = TrajectoryGenerator.load(tmp_path / "g.npz", domain)
    assert len(back.recovery) == 1
    for name in ("states", "controls", "durations", "params", "condition"):
        np.testing.assert_array_equal(getattr(back.recovery[0], name), getattr(recovery, name))
    meta = json.loads(str(np.load(tmp_path / "g.npz")["meta"]))
    assert meta["version"] == 4 and meta["recovery_plans"] == 1  # older readers refuse it
    generator_of(domain, [first]).save(tmp_path / "plain.npz")
    assert TrajectoryGenerator.load(tmp_path / "plain.npz", domain).recovery == ()
    assert json.loads(str(np.load(tmp_path / "plain.npz")["meta"]))["version"] == 2


# -- phase 4 in a tiny run ---------------------------------------------------------------------
@pytest.mark.slow
def test_the_recovery_phase_runs_disturbed_rollouts_and_keeps_its_plans(tmp_path):
    out = run_script("train.py", "experiment=manip_ci", "algo.recovery.draws=2", "algo.recovery.level=3.0",
                     "max_steps=20", f"hydra.run.dir={tmp_path}", timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["recovery_rollouts"] == 2 * 3  # 2 draws of the 3 training tasks
    assert metrics["recovery_oracle_calls"] >= 1  # at level 3 some of those plans run out short of the goal
    assert metrics["recovery_plans"] == metrics["recovery_oracle_calls"] - metrics["recovery_oracle_failures"]
    assert metrics["recovery_oracle_calls"] <= metrics["recovery_rollout_failures"]
    gen = TrajectoryGenerator.load(tmp_path / "generator.npz", ManipDomain())
    assert len(gen.recovery) == metrics["recovery_plans"]
    assert metrics["oracle_calls"] >= 3 + metrics["recovery_oracle_calls"]  # the initial ones and phase 4's


def test_a_nested_algo_override_reaches_the_algorithms_that_have_its_key():
    """The comparison scripts split `algo.*` overrides per algorithm: `algo.recovery.draws`
    belongs to TOIL (it has `recovery`), not to DAgger."""
    from omegaconf import OmegaConf

    from toil.benchmarking import split_algo_overrides

    toil_keys = OmegaConf.create({"max_passes": 5, "recovery": {"draws": 0, "max_calls": 50}})
    dagger_keys = OmegaConf.create({"iterations": 2})
    partly = OmegaConf.create({"recovery": {"draws": 3}})  # an experiment's keys merged into another algorithm
    given = ["algo.recovery.draws=10", "algo.iterations=3", "algo.max_passes=1", "algo.recovery.max_calls=80"]
    assert split_algo_overrides(given, toil_keys) == ["algo.recovery.draws=10", "algo.max_passes=1",
                                                      "algo.recovery.max_calls=80"]
    assert split_algo_overrides(given, dagger_keys) == ["algo.iterations=3"]
    assert split_algo_overrides(given, partly) == ["algo.recovery.draws=10"]
