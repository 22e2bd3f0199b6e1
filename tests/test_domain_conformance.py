"""Every domain keeps every promise it makes (dm_control-style conformance).

The domains are the ones a user can pick: every conf/domain/*.yaml, built from its config (a
new domain is picked up when its config appears). For each one, the required `Domain` protocol
is checked, then every capability of toil/domain.py the domain offers is checked against its
docstring's contract, and a domain that has only some of a capability's members fails (a typo
would otherwise silently turn a capability off). Each domain's default oracle is checked
against the oracle capabilities it offers. Nothing here is skipped: a domain that cannot be
built (e.g. a simulator missing) is a failure.
"""

import inspect
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from toil import domain as seam
from toil.cli import CONF_DIR, build_domain, instantiate_checked
from toil.domain import (DOMAIN_CAPABILITIES, ORACLE_CAPABILITIES, Domain, Oracle, StepResult, Task,
                         bandwidth_candidate, capability_members)
from toil.types import HotPathSpec, Trajectory

DOMAIN_NAMES = sorted(p.stem for p in (Path(CONF_DIR) / "domain").glob("*.yaml"))
_CACHE = {}


def composed(name: str):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=[f"domain={name}"])


def built(name: str):
    if name not in _CACHE:
        cfg = composed(name)
        _CACHE[name] = (cfg, build_domain(cfg))
    return _CACHE[name][1]


def all_domains() -> list:
    """Every domain a user can pick, built from its conf/domain/*.yaml (other tests reuse this)."""
    return [built(n) for n in DOMAIN_NAMES]


def offered(capabilities):
    """(domain name, capability) for every capability each domain offers."""
    return [pytest.param(n, c, id=f"{n}-{c.__name__}") for n in DOMAIN_NAMES for c in capabilities
            if isinstance(built(n), c)]


def probe_control(domain, rng):
    """A control and duration the domain accepts (its own clip of a random proposal)."""
    if isinstance(domain, seam.ControlBox):
        low, high = domain.control_box()
        proposal = rng.uniform(low, high)
        u, dt = proposal[:-1], float(np.clip(0.2, low[-1], high[-1]))
    else:
        u, dt = rng.normal(size=domain.control_dim), 0.2
    return domain.clip_control(u, dt, dt)


def short_plan(domain, task, rng, n=3):
    controls, durations = zip(*(probe_control(domain, rng) for _ in range(n)))
    return np.array(controls, float).reshape(n, domain.control_dim), np.array(durations, float)


def stepped(domain, x0, controls, durations, params):
    """Knot states and final status of a plan executed with `step`, ending where the episode ends."""
    states, status = [np.asarray(x0, float)], None
    for u, dt in zip(controls, durations):
        result = domain.step(states[-1], u, dt, params)
        states.append(np.asarray(result.next_state, float))
        status = result.status
        if status is not None:
            break
    return np.array(states), status


# -- the required protocol -------------------------------------------------------------------
@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_domain_conforms(name):
    domain = built(name)
    assert isinstance(domain, Domain), f"{name} lacks members of toil.domain.Domain"
    dx, du, dp = domain.state_dim, domain.control_dim, len(domain.param_names)
    assert isinstance(domain.name, str) and domain.name, f"{name}: `name` must be a non-empty string"
    assert np.asarray(domain.x0).shape == (dx,) and np.all(np.isfinite(domain.x0)), (
        f"{name}: x0 must be {dx} finite numbers (state_dim), got shape {np.shape(domain.x0)}")
    idx = tuple(domain.observed_param_indices)
    assert idx and all(isinstance(i, int) and 0 <= i < dp for i in idx) and len(set(idx)) == len(idx), (
        f"{name}: observed_param_indices {idx} must be distinct ints indexing param_names ({dp})")

    tasks = domain.sample_tasks(3, np.random.default_rng(0))
    assert len(tasks) == 3 and all(isinstance(t, Task) for t in tasks), f"{name}: sample_tasks(3) must give 3 Tasks"
    again = domain.sample_tasks(3, np.random.default_rng(0))
    for t, a in zip(tasks, again):  # randomness is passed in
        np.testing.assert_array_equal(t.params, a.params)
        assert t.params.shape == (dp,) and np.all(np.isfinite(t.params)), f"{name}: a task's params must be {dp} finite numbers"
        np.testing.assert_array_equal(t.condition, t.params[list(idx)],
                                      err_msg=f"{name}: observable, the condition must be params[observed_param_indices]")

    rng = np.random.default_rng(1)
    states = domain.x0 + 1e-3 * rng.normal(size=(4, dx))
    feats = domain.features(states, tasks[0].condition)
    dc = len(tasks[0].condition)
    assert feats.ndim == 2 and feats.shape[0] == 4 and np.all(np.isfinite(feats)), (
        f"{name}: features of 4 states must be (4, d) finite, got {feats.shape}")
    np.testing.assert_array_equal(feats[:, -dc:], np.broadcast_to(tasks[0].condition, (4, dc)),
                                  err_msg=f"{name}: the last dc feature columns must be the condition")
    assert domain.features(states[:1], tasks[1].condition).shape == (1, feats.shape[1]), (
        f"{name}: features must have the same width for every call")
    diff = domain.state_difference(states, domain.x0)
    assert diff.shape == (4, dx), f"{name}: state_difference of (4, dx) states must be (4, dx), got {diff.shape}"
    np.testing.assert_allclose(domain.state_difference(domain.x0[None], domain.x0), 0.0, atol=1e-12,
                               err_msg=f"{name}: a state minus itself must be 0")

    assert all(isinstance(domain.n_substeps(dt), int) and domain.n_substeps(dt) >= 1 for dt in (0.01, 0.2, 1.0)), (
        f"{name}: n_substeps must be an int >= 1")
    for _ in range(3):
        u, dt = probe_control(domain, rng)
        assert np.asarray(u).shape == (du,) and isinstance(dt, float) and dt > 0, (
            f"{name}: clip_control must return (u ({du},), a float dt > 0)")
        u2, dt2 = domain.clip_control(u, dt, dt)  # idempotent
        np.testing.assert_array_equal(u2, u, err_msg=f"{name}: clip_control must be idempotent")
        assert dt2 == dt, f"{name}: clip_control must be idempotent in the duration ({dt} -> {dt2})"
        result = domain.step(domain.x0, u, dt, tasks[0].params)
        assert isinstance(result, StepResult) and result.status != "invalid", (
            f"{name}: step must accept a control clip_control returned (got {getattr(result, 'status', result)})")
        assert result.next_state.shape == (dx,) and np.all(np.isfinite(result.next_state)), (
            f"{name}: step's next_state must be {dx} finite numbers")
        assert result.status is None or isinstance(result.status, str), f"{name}: a status is None or a string"
        batch = domain.step_batch(np.stack([domain.x0] * 2), np.stack([u] * 2), np.array([dt, dt]),
                                  np.stack([tasks[0].params] * 2), domain.n_substeps(dt))
        assert batch.shape == (2, dx), f"{name}: step_batch of 2 rows must be (2, dx), got {batch.shape}"
        np.testing.assert_allclose(batch[0], result.next_state, rtol=1e-9, atol=1e-9,
                                   err_msg=f"{name}: step_batch at n_substeps(dt) must equal step's next_state")
    bad = domain.step(domain.x0, np.full(du, np.nan), 0.2, tasks[0].params)
    assert bad.status == "invalid", f"{name}: a NaN control must be the verdict 'invalid', got {bad.status!r}"

    w = domain.lqr_weights()
    assert np.shape(w["Q"]) == (dx,) and np.shape(w["R"]) == (du + 1,) and np.shape(w["Qf"]) == (dx,), (
        f"{name}: lqr_weights must be Q ({dx},), R ({du + 1},), Qf ({dx},)")
    assert all(np.all(np.asarray(w[k]) >= 0) for k in ("Q", "R", "Qf")), f"{name}: LQR weights must be >= 0"


@pytest.mark.parametrize("name", DOMAIN_NAMES)
@pytest.mark.parametrize("capability", DOMAIN_CAPABILITIES, ids=lambda c: c.__name__)
def test_a_capability_is_offered_whole_or_not_at_all(name, capability):
    domain = built(name)
    inherited = {m for base in capability.__bases__ if base in DOMAIN_CAPABILITIES for m in capability_members(base)}
    members = [m for m in capability_members(capability) if m not in inherited]  # its own (Draws2D: not judge_plan)
    present = [m for m in members if hasattr(domain, m)]
    assert present in ([], list(members)) or isinstance(domain, capability), (
        f"{name} has {present} of {capability.__name__}'s {list(members)}: the capability is off")


def test_every_capability_is_checked_here():
    checked = {c for c in DOMAIN_CAPABILITIES + ORACLE_CAPABILITIES if f"check_{c.__name__}" in globals()}
    assert checked == set(DOMAIN_CAPABILITIES + ORACLE_CAPABILITIES)
    declared = {obj for _, obj in inspect.getmembers(seam, inspect.isclass)
                if getattr(obj, "_is_runtime_protocol", False) and obj not in (Domain, Oracle)}
    assert declared == set(DOMAIN_CAPABILITIES + ORACLE_CAPABILITIES)  # none declared and left unlisted


# -- the optional capabilities, each against its contract --------------------------------------
def check_PartiallyObservableDomain(domain):
    from toil.settings import sample_partial_tasks

    rng = np.random.default_rng(2)
    o = np.atleast_1d(domain.sample_observation(rng))
    assert o.ndim == 1 and np.all(np.isfinite(o))
    samples = np.asarray(domain.sample_posterior(o, 5, rng))
    assert samples.shape == (5, len(domain.param_names)) and np.all(np.isfinite(samples))
    task = sample_partial_tasks(domain, 1, 4, rng)[0]
    assert any(np.array_equal(task.params, s) for s in task.posterior_samples)  # simulated with one of them
    result = domain.step(domain.x0, *probe_control(domain, rng), task.params)
    assert np.all(np.isfinite(result.next_state))


def judged_like_stepped(domain, x0, controls, durations, params, what="a probe plan"):
    """`judge_plan` and stepping the same controls with `step` agree: status, where it ends, knots."""
    status, fine, knots = domain.judge_plan(x0, controls, durations, params)
    assert status is None or isinstance(status, str), f"judge_plan's status must be None or a string, got {status!r}"
    assert fine.ndim == 2 and fine.shape[1] == domain.state_dim, f"judge_plan's fine path must be (T, dx), got {fine.shape}"
    assert knots.ndim == 2 and knots.shape[1] == domain.state_dim and 1 <= len(knots) <= len(controls) + 1, (
        f"judge_plan's knots must be (m <= n + 1, dx), got {knots.shape} for {len(controls)} controls")
    np.testing.assert_array_equal(knots[0], x0, err_msg="judge_plan's knots[0] must be x0")
    states, final = stepped(domain, x0, controls, durations, params)
    assert status == final, f"on {what}, judge_plan says {status!r}, stepping says {final!r}"
    assert len(knots) == len(states), (f"on {what}, judge_plan ends after {len(knots) - 1} controls, stepping after "
                                       f"{len(states) - 1}: it must end where step ends")
    np.testing.assert_allclose(knots, states, rtol=1e-7, atol=1e-7,
                               err_msg=f"on {what}, judge_plan's knots differ from stepping's")
    return status


def check_JudgesPlans(domain):
    rng = np.random.default_rng(3)
    task = domain.sample_tasks(1, rng)[0]
    for _ in range(2):
        controls, durations = short_plan(domain, task, rng)
        judged_like_stepped(domain, domain.x0, controls, durations, task.params)
    # long plans that swing between the control bounds, so an episode may end (goal, collision, bounds)
    # before the plan does; the oracle-plan test below checks a plan that surely reaches the goal
    for _ in range(2):
        controls, durations = short_plan(domain, task, rng, n=30)
        judged_like_stepped(domain, domain.x0, controls, durations, task.params, "a long probe plan")


def check_BatchedStep(domain):
    rng = np.random.default_rng(4)
    tasks = domain.sample_tasks(3, rng)
    # a distinct duration per row (where the domain takes more than one), so a batched step that used
    # one row's duration for all would differ
    wanted = (0.1, 0.2, 0.35)
    rows = [probe_control(domain, rng) for _ in wanted]
    rows = [domain.clip_control(u, dt, dt) for (u, _), dt in zip(rows, wanted)]
    controls = np.array([u for u, _ in rows], float).reshape(3, domain.control_dim)
    durations = np.array([dt for _, dt in rows], float)
    states = np.stack([domain.x0] * 3)
    results = domain.step_many(states, controls, durations, [t.params for t in tasks])
    assert len(results) == 3, f"step_many of 3 rows must give 3 results, got {len(results)}"
    for i, r in enumerate(results):
        one = domain.step(states[i], controls[i], durations[i], tasks[i].params)
        assert isinstance(r, StepResult) and r.status == one.status, (
            f"step_many's row {i} (dt {durations[i]:g}) says {getattr(r, 'status', r)!r}, step says {one.status!r}")
        np.testing.assert_allclose(r.next_state, one.next_state, rtol=1e-12, atol=1e-12,
                                   err_msg=f"step_many's row {i} (dt {durations[i]:g}) differs from step")


def check_HotPath(domain):
    spec = domain.hot_path_spec()
    if spec is None:  # "not for this configuration": the reference path serves
        return
    assert isinstance(spec, HotPathSpec), f"hot_path_spec() must be a HotPathSpec or None, got {type(spec).__name__}"
    du, dx = domain.control_dim, domain.state_dim
    assert len(spec.control_low) == len(spec.control_high) == du, f"the spec's control box must have {du} entries"
    assert all(0 <= c < dx for c in spec.wrap_columns), f"wrap_columns {spec.wrap_columns} must index the state ({dx})"
    rng = np.random.default_rng(5)
    cond = domain.sample_tasks(1, rng)[0].condition
    x = domain.x0 + rng.normal(size=(6, dx))
    np.testing.assert_array_equal(domain.features(x, cond), np.hstack([x, np.broadcast_to(cond, (6, len(cond)))]),
                                  err_msg="HotPath promises features(x, c) == [x, c]")
    ref = domain.x0 + 4.0 * rng.normal(size=dx)
    want = x - ref
    for c in spec.wrap_columns:
        want[:, c] = (want[:, c] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(domain.state_difference(x, ref), want, atol=1e-12,
                               err_msg="HotPath promises state_difference = x - r with wrap_columns wrapped")
    low, high = np.array(spec.control_low), np.array(spec.control_high)
    # probe magnitudes from the finite bounds (a pure norm ball has an infinite box)
    bound = np.where(np.isfinite(high), np.abs(high), spec.control_norm_bound or 1.0)
    for nominal in (0.1, 0.7):
        for _ in range(4):
            u, dt = 3 * rng.normal(size=du) * np.maximum(bound, 1.0), nominal * rng.uniform(0.1, 3.0)
            got_u, got_dt = domain.clip_control(u, dt, nominal)
            want_u = np.clip(u, low, high)
            if spec.control_norm_bound is not None:
                want_u = want_u * min(1.0, spec.control_norm_bound / max(np.linalg.norm(want_u), 1e-300))
            np.testing.assert_allclose(got_u, want_u, atol=1e-12,
                                       err_msg="HotPath promises clip_control clips u to the spec's box (and ball)")
            assert got_dt == pytest.approx(np.clip(dt, spec.duration_clip[0] * nominal, spec.duration_clip[1] * nominal)), (
                f"HotPath promises dt clipped to {spec.duration_clip} x the nominal {nominal}")


def _trajectory(domain, rng, n=3) -> Trajectory:
    """A short plan's states from the domain's own step map (no judging: a gain needs no verdict)."""
    task = domain.sample_tasks(1, rng)[0]
    controls, durations = short_plan(domain, task, rng, n)
    states = [np.asarray(domain.x0, float)]
    for u, dt in zip(controls, durations):
        states.append(domain.step_batch(states[-1][None], u[None], np.array([dt]), task.params,
                                        domain.n_substeps(dt))[0])
    return Trajectory(states=np.array(states), controls=controls, durations=durations, params=task.params,
                      condition=task.condition)


def check_FeedbackLaw(domain):
    traj = _trajectory(domain, np.random.default_rng(6))
    for fb in ((), tuple(domain.observed_param_indices)):
        K = np.asarray(domain.feedback_gains(traj, fb))
        assert K.shape == (traj.horizon, domain.control_dim + 1, domain.state_dim + len(fb))
        assert np.all(np.isfinite(K))


def check_SelectionDefaults(domain):
    own = domain.selection_defaults()
    assert isinstance(own, dict)
    assert set(own) <= {"condition_weight", "sticky", "progress", "knot_query", "fallback"}
    for key in ("sticky", "progress", "knot_query"):
        assert isinstance(own.get(key, False), bool)
    assert own.get("fallback", "least_score") in ("least_score", "nearest_knot")
    weight = own.get("condition_weight", 1.0)
    weights = list(weight) if isinstance(weight, (list, tuple)) else [weight]
    assert weights and all(isinstance(w, (int, float)) and not isinstance(w, bool) and w > 0 for w in weights)
    if isinstance(weight, (list, tuple)):  # one per condition column (observable setting: the observed params)
        assert len(weight) == len(domain.observed_param_indices)


def check_BandwidthCandidates(domain):
    listed = domain.bandwidth_candidates
    assert listed is None or (isinstance(listed, list) and listed)
    for c in listed or ():
        assert bandwidth_candidate(c, 2.0) > 0


def check_ControlBox(domain):
    box = np.asarray(domain.control_box(), float)
    du = domain.control_dim
    assert box.shape == (2, du + 1) and np.all(box[0] <= box[1]) and np.all(box[0, -1] > 0)
    rng = np.random.default_rng(7)
    span = box[1] - box[0]
    for nominal in (0.05, 0.3, 2.0):  # whatever the nominal duration
        for _ in range(4):
            w = box[0] + span * rng.uniform(-0.5, 1.5, size=du + 1)
            u, dt = domain.clip_control(w[:-1], float(w[-1]), nominal)
            np.testing.assert_array_equal(u, np.clip(w[:-1], box[0, :-1], box[1, :-1]))
            assert dt == np.clip(w[-1], box[0, -1], box[1, -1])


def check_ActionBox(domain):
    box = np.asarray(domain.action_box(), float)
    du = domain.control_dim
    assert box.shape == (2, du + 1) and np.all(np.isfinite(box)) and np.all(box[0] <= box[1]) and box[0, -1] > 0
    rng = np.random.default_rng(9)
    task = domain.sample_tasks(1, rng)[0]
    for w in [box[0], box[1], *rng.uniform(box[0], box[1], size=(4, du + 1))]:  # corners and inside: accepted
        assert domain.step(domain.x0, w[:-1], float(w[-1]), task.params).status != "invalid"


def check_GoalDistance(domain):
    rng = np.random.default_rng(10)
    d0 = domain.goal_distance(domain.x0)
    assert isinstance(d0, float) and np.isfinite(d0) and d0 > 0  # no episode starts at its goal
    task = domain.sample_tasks(1, rng)[0]
    u, dt = probe_control(domain, rng)
    after = domain.goal_distance(domain.step(domain.x0, u, dt, task.params).next_state)
    assert isinstance(after, float) and np.isfinite(after) and after >= 0


def check_FeatureRowKernel(domain):
    kernel = domain.feature_row_kernel()
    assert kernel is None or callable(kernel)
    if kernel is None:
        return
    rng = np.random.default_rng(8)
    tasks = domain.sample_tasks(3, rng)
    for t in tasks:
        x = domain.x0 + 1e-2 * rng.normal(size=domain.state_dim)
        f = domain.features(x[None], t.condition)[0]
        mean, scale = rng.normal(size=f.shape), rng.uniform(0.5, 2.0, size=f.shape)
        np.testing.assert_allclose(kernel(x, t.condition, mean, scale), (f - mean) / scale, rtol=1e-12, atol=1e-12)


def check_TransitionKernel(domain):
    kernel = domain.transition_kernel()
    assert kernel is None or callable(kernel)
    if kernel is None:
        return
    rng = np.random.default_rng(9)
    tasks = domain.sample_tasks(4, rng)
    params = np.stack([np.asarray(t.params, float) for t in tasks])
    x = domain.x0 + 1e-2 * rng.normal(size=domain.state_dim)
    for dt in (0.05, 0.4):
        u = rng.normal(0.0, 0.3, domain.control_dim)
        out = np.empty((len(params), domain.state_dim))
        kernel(x, u, dt, params, domain.n_substeps(dt), out)
        expected = domain.step_batch(np.repeat(x[None], len(params), 0), np.repeat(u[None], len(params), 0),
                                     np.full(len(params), dt), params, domain.n_substeps(dt))
        np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12)


def check_NamedStates(domain):
    names = tuple(domain.state_names)
    assert len(names) == domain.state_dim and len(set(names)) == len(names)
    assert all(isinstance(n, str) and n for n in names)


def _rerun_accepts(prim, fields):
    import rerun as rr

    getattr(rr, prim["type"]).from_fields(**fields)


def check_Draws2D(domain):
    world = domain.world_2d()
    assert isinstance(world, dict) and world
    for name, prim in world.items():
        assert prim["type"] in ("Points2D", "LineStrips2D"), name
        fixed = prim["fixed"]
        key = "positions" if prim["type"] == "Points2D" else "strips"
        assert np.asarray(fixed[key], float).shape[-1] == 2
        _rerun_accepts(prim, fixed)
    rng = np.random.default_rng(9)
    states = domain.x0 + rng.normal(size=(5, domain.state_dim))
    xy = np.asarray(domain.positions_2d(states))
    assert xy.shape == (5, 2) and np.all(np.isfinite(xy))
    check_JudgesPlans(domain)


def check_Draws3D(domain):
    rng = np.random.default_rng(10)
    task = domain.sample_tasks(1, rng)[0]
    states = np.stack([domain.x0] * 3)
    scene = domain.scene_3d(states, task.params)
    assert isinstance(scene, dict) and domain.scene_3d_trace in scene
    for name, prim in scene.items():
        frames = {k: np.asarray(v) for k, v in prim["frames"].items()}
        assert frames and all(v.shape[0] == 3 for v in frames.values()), name
        _rerun_accepts(prim, {**prim.get("fixed", {}), **{k: v[0] for k, v in frames.items()}})
    trace = scene[domain.scene_3d_trace]["frames"]
    assert np.asarray(trace.get("centers", trace.get("positions"))).shape[-1] == 3
    world = domain.world_3d()
    assert isinstance(world, dict) and world
    for prim in world.values():
        _rerun_accepts(prim, prim["fixed"])
    check_JudgesPlans(domain)


def check_RunTimeDisturbances(domain):
    level = domain.disturbance_level
    assert isinstance(level, float) and level >= 0
    assert isinstance(domain.shock_dim, int) and domain.shock_dim >= 0
    same = domain.at_disturbance_level(level)
    assert type(same) is type(domain) and same.disturbance_level == level
    rng = np.random.default_rng(12)
    task = domain.sample_tasks(1, rng)[0]
    zero = domain.at_disturbance_level(0.0)
    one = domain.at_disturbance_level(1.0)
    assert type(one) is type(domain) and one.disturbance_level == 1.0 and domain.disturbance_level == level
    quiet = zero.draw_disturbance(np.random.default_rng(5), 6)
    assert isinstance(quiet, seam.Disturbance) and quiet.shocks.shape == (6, domain.shock_dim)
    np.testing.assert_array_equal(quiet.start, domain.x0)
    assert not quiet.shocks.any()  # level 0: the zero (no-op) shock
    drawn = one.draw_disturbance(np.random.default_rng(5), 6)
    again = one.draw_disturbance(np.random.default_rng(5), 6)  # the generator's state alone decides
    np.testing.assert_array_equal(drawn.shocks, again.shocks)
    np.testing.assert_array_equal(drawn.start, again.start)
    assert drawn.start.shape == (domain.state_dim,) and np.all(np.isfinite(drawn.shocks))
    for _ in range(2):
        u, dt = probe_control(domain, rng)
        plain = domain.step(domain.x0, u, dt, task.params)
        calm = zero.step_disturbed(domain.x0, u, dt, task.params, quiet.shocks[0])  # bit for bit
        assert calm.status == plain.status and np.array_equal(calm.next_state, plain.next_state)
        shaken = one.step_disturbed(drawn.start, u, dt, task.params, drawn.shocks[0])
        assert isinstance(shaken, StepResult) and shaken.status != "invalid"  # an accepted control stays so
        assert np.all(np.isfinite(shaken.next_state))


def check_StartRegistration(domain):
    assert isinstance(domain.registers_start, bool)
    assert domain.start_frame(domain.x0) is None  # x0 is every plan's own start
    if not isinstance(domain, seam.RunTimeDisturbances):
        return
    rng = np.random.default_rng(3)
    task = domain.sample_tasks(1, rng)[0]
    start = domain.at_disturbance_level(1.0).draw_disturbance(np.random.default_rng(7), 2).start
    check_frame(domain, domain.start_frame(start), start, task, rng)


def check_frame(domain, frame, state, task, rng):
    """A plan frame (`start_frame`'s, `restart_frame`'s) or None: it maps the state and the
    condition to arrays of their shapes, and its controls are ones the domain accepts."""
    if frame is None:
        return
    seen = frame.to_plan(state)
    assert seen.shape == state.shape and np.all(np.isfinite(seen))
    condition = np.asarray(task.condition, float)
    assert np.shape(frame.plan_condition(condition)) == condition.shape
    u, dt = probe_control(domain, rng)
    executed = frame.from_plan(u)
    assert executed.shape == u.shape and domain.step(state, executed, dt, task.params).status != "invalid"


def check_RestartRegistration(domain):
    if not isinstance(domain, seam.RunTimeDisturbances):
        return
    rng = np.random.default_rng(4)
    task = domain.sample_tasks(1, rng)[0]
    one = domain.at_disturbance_level(1.0)
    state, start = (one.draw_disturbance(np.random.default_rng(s), 2).start for s in (8, 9))
    assert domain.restart_frame(state, state) is None or np.allclose(
        domain.restart_frame(state, state).to_plan(state), state, atol=1e-9)  # a state is its own start
    check_frame(domain, domain.restart_frame(state, start), state, task, rng)


@pytest.mark.parametrize("name, capability", offered(DOMAIN_CAPABILITIES))
def test_capability_keeps_its_promise(name, capability):
    globals()[f"check_{capability.__name__}"](built(name))


# -- each domain's default oracle --------------------------------------------------------------
_ORACLES = {}


def default_oracle(name: str):
    if name not in _ORACLES:
        cfg = composed(name)
        _ORACLES[name] = (cfg, instantiate_checked(cfg.oracle, domain=built(name)))
    return _ORACLES[name]


def check_ServesDomains(name, cfg, oracle):
    assert isinstance(built(name), type(oracle).domain_type)


def check_AnswerNeutralKeys(name, cfg, oracle):
    keys = type(oracle).answer_neutral_keys  # a class attribute: read before any oracle is built
    assert isinstance(keys, frozenset)
    for key in keys:
        group, _, rest = key.partition(".")
        assert group in ("domain", "oracle", "setting") and rest, key
        assert OmegaConf.select(cfg, key, default="<absent>") != "<absent>", f"{key} is not a config key"


def check_KnotBudget(name, cfg, oracle):
    assert isinstance(oracle.n_knots, int) and oracle.n_knots >= 2
    fewer = oracle.with_knots(oracle.n_knots - 2)
    assert isinstance(fewer, Oracle) and fewer.n_knots == oracle.n_knots - 2 and type(fewer) is type(oracle)
    assert oracle.with_knots(oracle.n_knots).n_knots == oracle.n_knots


def check_ReportsBuildTime(name, cfg, oracle):
    assert isinstance(oracle.build_time_s, float) and oracle.build_time_s >= 0
    assert oracle.robust_build_time_s is None or oracle.robust_build_time_s >= 0


@pytest.mark.parametrize("name", DOMAIN_NAMES)
def test_default_oracle_keeps_its_promises(name):
    cfg, oracle = default_oracle(name)
    assert isinstance(oracle, Oracle), f"{name}'s default oracle has no solve(x0, task, rng)"
    for capability in ORACLE_CAPABILITIES:  # ServesDomains too is optional; what is offered keeps its promise
        if isinstance(oracle, capability):
            globals()[f"check_{capability.__name__}"](name, cfg, oracle)


@pytest.mark.parametrize("name", DOMAIN_NAMES)
@pytest.mark.parametrize("capability", ORACLE_CAPABILITIES, ids=lambda c: c.__name__)
def test_an_oracle_capability_is_offered_whole_or_not_at_all(name, capability):
    _, oracle = default_oracle(name)
    members = capability_members(capability)
    present = [m for m in members if hasattr(oracle, m)]
    assert present in ([], list(members)) or isinstance(oracle, capability), (
        f"{name}'s oracle has {present} of {capability.__name__}'s {list(members)}: the capability is off")


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in DOMAIN_NAMES if isinstance(built(n), seam.JudgesPlans)])
def test_an_oracle_plan_is_judged_as_stepping_it(name):
    """The JudgesPlans promise on a plan that reaches the goal (random probes rarely end an
    episode): the default oracle's plan for one task, judged and stepped, ends in "goal" at the
    same knot both ways."""
    domain = built(name)
    _, oracle = default_oracle(name)
    task = domain.sample_tasks(1, np.random.default_rng(11))[0]
    plan = oracle.solve(domain.x0, task, np.random.default_rng(0))
    assert plan, f"{name}'s oracle found no plan for the probe task: {getattr(plan, 'reason', plan)}"
    status = judged_like_stepped(domain, domain.x0, plan.controls, plan.durations, task.params, "the oracle's plan")
    assert status == "goal", f"{name}'s oracle plan, judged, ends {status!r}, not 'goal'"
