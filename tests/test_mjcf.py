"""domain=mjcf: task files, the model's fields, pytorch-kinematics against MuJoCo, the oracle, a
user's own model from docs/mjcf.md trained end to end, and every shipped task's conformance."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml

import test_domain_conformance as conformance
from conftest import ROOT, check, run_script
from domains.mjcf.domain import MjcfDomain
from domains.mjcf.oracle import MjcfOracle
from domains.mjcf.task import TASK_DIR
from toil.domain import DOMAIN_CAPABILITIES, Task
from toil.errors import ConfigError

TASKS = sorted(p.stem for p in TASK_DIR.glob("*.yaml"))
SLED = ROOT / "tests" / "data" / "sled.xml"


def task_file(name: str) -> dict:
    return yaml.safe_load((TASK_DIR / f"{name}.yaml").read_text())


def sled_task(**changes) -> dict:
    """The docs/mjcf.md walk-through's task over a model no task ships (tests/data/sled.xml)."""
    task = {"name": "sled", "model": {"path": str(SLED)}, "knot_duration": 0.1, "horizon": 20,
            "goal": [{"term": "site_pos", "site": "centre", "target": "goal", "axes": [0, 1], "tolerance": 0.05,
                      "weight": 10.0},
                     {"term": "joint_vel", "joint": "x", "target": 0.0, "tolerance": 0.5, "weight": 0.1},
                     {"term": "joint_vel", "joint": "y", "target": 0.0, "tolerance": 0.5, "weight": 0.1},
                     {"term": "ctrl", "weight": 0.01}],
            "goal_range": {"center": [0.6, 0.0, 0.05], "box": [[-0.2, 0.2], [-0.3, 0.3], [0.0, 0.0]]},
            "failure": {"contacts": [["puck", "post"]], "joint_limits": {"x": [-1.0, 1.5], "y": [-1.0, 1.0]}},
            "params": {"puck_mass": {"field": "body_mass", "element": "puck", "range": [0.5, 2.0]},
                       "x_damping": {"field": "dof_damping", "element": "x", "range": [0.1, 1.0]}},
            "partial": {"observed": {"puck_mass": 0.05}, "prior": {"x_damping": [0.45, 0.55]}}}
    task.update(changes)
    return task


_DOMAINS = {}


def domain_of(name: str) -> MjcfDomain:
    if name not in _DOMAINS:
        _DOMAINS[name] = MjcfDomain(task_file(name))
    return _DOMAINS[name]


# -- every shipped task keeps the seam's promises (conf/domain/mjcf.yaml checks only its default) --
@pytest.mark.parametrize("name", TASKS)
def test_every_shipped_task_keeps_every_promise(name):
    domain = domain_of(name)
    for capability in DOMAIN_CAPABILITIES:
        if isinstance(domain, capability):
            getattr(conformance, f"check_{capability.__name__}")(domain)


# -- the task file -------------------------------------------------------------------------------
@pytest.mark.parametrize("change, key", [
    ({"horizon": 1}, "domain.task.horizon"),
    ({"colour": "red"}, "domain.task.colour"),
    ({"model": {"package": "dm_control", "file": "suite/no_such.xml"}}, "domain.task.model.file"),
    ({"model": {"path": "no/such/model.xml"}}, "domain.task.model.path"),
    ({"goal": [{"term": "site_pos", "site": "nowhere", "target": "goal", "tolerance": 0.1}]},
     "domain.task.goal[0].site"),
    ({"goal": [{"term": "ctrl", "weight": 1.0}]}, "domain.task.goal"),
    ({"params": {"puck_mass": {"field": "body_colour", "element": "puck", "range": [1, 2]}}}, "domain.task.params.puck_mass.field"),
    ({"params": {"puck_mass": {"field": "body_mass", "element": "nobody", "range": [1, 2]}}}, "domain.task.params.puck_mass.element"),
    ({"params": {"puck_mass": {"field": "body_mass", "element": "puck", "range": [2, 1]}}}, "domain.task.params.puck_mass.range"),
    ({"partial": {"observed": {"volume": 0.1}}}, "domain.task.partial.volume"),
    ({"failure": {"contacts": [["puck", "wall"]]}}, "domain.task.failure.contacts[0]"),
])
def test_a_bad_task_key_is_one_error_naming_it(change, key):
    with pytest.raises(ConfigError) as info:
        MjcfDomain(sled_task(**({"partial": None, **change} if "params" in change else change)))
    assert info.value.key == key, str(info.value)


def test_a_start_inside_the_goal_is_refused():
    with pytest.raises(ConfigError, match="already 'goal'"):
        MjcfDomain(sled_task(goal_range={"center": [0.0, 0.0, 0.05], "box": [[0, 0.1], [0, 0.1], [0, 0]]}))


def test_params_write_the_named_model_fields():
    domain = domain_of("cartpole_swingup")
    sim, model = domain.sim, domain.sim.work
    sim.apply(model, np.array([0.25, 0.7]))
    pole = model.body("pole_1").id
    assert model.body_mass[pole] == 0.25
    np.testing.assert_allclose(model.body_inertia[pole], sim.model.body_inertia[pole] * 0.25 / 0.1)
    assert model.dof_damping[model.joint("slider").dofadr[0]] == 0.7


def test_a_heavier_pole_changes_the_motion():
    """alpha matters: one held control from the start differs between the range's ends."""
    domain = domain_of("cartpole_swingup")
    x0 = domain.x0 + np.array([0.0, 0.3, 0.0, 0.0])
    light, heavy = (domain.step(x0, np.array([1.0]), 0.5, np.array([m, 0.0])).next_state for m in (0.05, 0.3))
    assert abs(light[1] - heavy[1]) > 0.05


# -- pytorch-kinematics against MuJoCo ---------------------------------------------------------------
def test_kinematic_features_equal_mujocos_own_positions():
    domain = domain_of("reacher")
    kin = domain._kinematics
    rng = np.random.default_rng(0)
    q = rng.uniform(-2.7, 2.7, size=(16, 2))
    model, data = domain.sim.model, mujoco.MjData(domain.sim.model)
    want = []
    for row in q:
        data.qpos[:] = row
        mujoco.mj_kinematics(model, data)
        want.append(data.xpos[model.body("finger").id].copy())
    np.testing.assert_allclose(kin.positions(q)[:, 0], want, atol=1e-6)  # pk parses offsets as float32
    np.testing.assert_allclose(kin.positions_torch(q).numpy()[:, 0], want, atol=1e-6)
    task = domain.sample_tasks(1, rng)[0]
    feats = domain.features(np.column_stack([q, np.zeros((16, 2))]), task.condition)
    np.testing.assert_allclose(feats[:, 4:6], np.array(want)[:, :2] - task.params[-2:], atol=1e-6)


def test_a_task_with_kinematic_features_says_no_hot_path_and_offers_a_row_kernel():
    domain = domain_of("reacher")
    assert domain.hot_path_spec() is None
    rng = np.random.default_rng(1)
    task = domain.sample_tasks(1, rng)[0]
    x = domain.x0 + 0.1 * rng.normal(size=domain.state_dim)
    f = domain.features(x[None], task.condition)[0]
    np.testing.assert_allclose(domain.feature_row_kernel()(x, task.condition, f * 0.0, f * 0.0 + 2.0), f / 2.0)


# -- the oracle --------------------------------------------------------------------------------------
def test_the_oracle_plans_reach_the_goal_and_fail_for_a_far_alpha():
    domain = MjcfDomain(sled_task())
    oracle = MjcfOracle(domain)
    task = Task(params=np.array([2.0, 0.1, 0.75, 0.25]), condition=np.array([2.0, 0.1, 0.75, 0.25]))
    plan = oracle.solve(domain.x0, task, np.random.default_rng(0))
    assert plan, plan.reason
    status, _, knots = domain.judge_plan(domain.x0, plan.controls, plan.durations, task.params)
    assert status == "goal" and len(knots) == plan.n_knots
    np.testing.assert_allclose(knots, plan.states, atol=1e-9)
    light = np.array([0.5, 1.0, 0.75, 0.25])  # the other corner of alpha, the same target
    assert domain.judge_plan(domain.x0, plan.controls, plan.durations, light)[0] != "goal"


def test_the_robust_oracle_plans_for_every_posterior_sample():
    domain = MjcfDomain(sled_task())
    oracle = MjcfOracle(domain)
    rng = np.random.default_rng(2)
    o = domain.sample_observation(rng)
    samples = domain.sample_posterior(o, 3, rng)
    np.testing.assert_allclose(samples[:, 2:], np.broadcast_to(o[-2:], (3, 2)))  # the goal is seen exactly
    task = Task(params=samples[0], condition=o, posterior_samples=samples)
    plan = oracle.solve(domain.x0, task, np.random.default_rng(0))
    assert plan, plan.reason
    assert plan.info["sample_states"].shape == (3, plan.n_knots, domain.state_dim)
    for p in samples:
        assert domain.judge_plan(domain.x0, plan.controls, plan.durations, p)[0] == "goal"


def test_feedback_gains_move_the_aim_with_the_goal():
    """TVLQR from the knot maps' linearization: with the goal's coordinates fed back, the gain on
    them is not zero (the plan's aim follows a shifted target)."""
    domain = MjcfDomain(sled_task())
    traj = conformance._trajectory(domain, np.random.default_rng(6), n=5)
    K = domain.feedback_gains(traj, domain.observed_param_indices)
    assert np.abs(K[:, :2, -2:]).max() > 1e-3
    assert not K[:, -1].any()  # knots keep their duration


# -- a user's own model, from docs/mjcf.md alone --------------------------------------------------------
@pytest.mark.slow
def test_a_task_file_for_an_unshipped_model_trains_and_evaluates(tmp_path):
    """The walk-through's task file in a folder of the user's own (hydra.searchpath), nothing else."""
    conf = tmp_path / "conf" / "task"
    conf.mkdir(parents=True)
    task = sled_task()
    del task["partial"]
    (conf / "sled.yaml").write_text(yaml.safe_dump(task))
    run_dir = tmp_path / "run"
    out = run_script("train.py", "domain=mjcf", "task=sled", f"hydra.searchpath=[file://{tmp_path / 'conf'}]",
                     "n_train=3", "n_val=3", "n_test=4", "max_steps=25", "algo.max_passes=0",
                     f"hydra.run.dir={run_dir}", timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = yaml.safe_load((run_dir / "metrics.json").read_text())
    assert metrics["n_test"] == 4 and 0.0 <= metrics["success_rate"] <= 1.0
    # the outside checker (imports nothing of ours) replays it with plain mj_step and the task file's judge
    out = check(run_dir)
    assert out.returncode == 0 and "4/4 verdicts agree" in out.stdout, out.stdout + out.stderr
    assert "max knot state difference 0.00e+00" in out.stdout, out.stdout
    data = dict(np.load(run_dir / "rollouts.npz", allow_pickle=False))
    data["success"] = ~data["success"]  # a stored verdict it cannot reproduce: exit 1
    np.savez_compressed(run_dir / "rollouts.npz", **data)
    assert check(run_dir).returncode == 1
