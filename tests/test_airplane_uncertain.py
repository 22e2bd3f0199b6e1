"""The airplane with more uncertain parameters (`domain.uncertain`): speed, gain, wind, drag.

Dynamics with a steady wind and turn-rate damping against closed forms, the params vector and
condition of every subset, the default [speed] unchanged, the oracle's model including wind and
drag, validation (one line, exit 2), and a tiny end-to-end run the outside checker agrees with.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import run_script
from domains.airplane import dynamics
from domains.airplane.domain import UNCERTAIN_NAMES, AirplaneDomain
from toil.domain import Task
from toil.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
ALL = ["speed", "gain", "wind_x", "wind_y", "drag"]
OBSTACLES = [[1.5, 20.0, 4.0], [-4.0, 42.0, 4.0], [3.5, 62.0, 4.0], [-2.0, 82.0, 3.0]]


def test_wind_drifts_a_straight_flight_by_wind_times_time():
    x0 = np.array([1.0, 2.0, 0.3, 0.0])
    wind = np.array([0.7, -0.4])
    _, knots = dynamics.simulate_path(x0, np.zeros((2, 1)), np.array([0.8, 1.1]), v=12.0, gain=1.0,
                                      max_substep=0.05, wind=wind, drag=0.2)
    t = 1.9
    expected = x0[:2] + t * (12.0 * np.array([-np.sin(0.3), np.cos(0.3)]) + wind)
    np.testing.assert_allclose(knots[-1, :2], expected, atol=1e-10)
    np.testing.assert_allclose(knots[:, 2:], [[0.3, 0.0]] * 3, atol=1e-12)  # no turn: drag has nothing to damp


def test_drag_damps_the_turn_rate_to_gain_u_over_drag():
    # thetadot' = g u - c thetadot: thetadot(t) = a + (w0 - a) e^{-ct}, a = g u / c,
    # theta(t) = theta0 + a t + (w0 - a)(1 - e^{-ct}) / c
    g, u, c, w0, th0, t = 1.3, 0.8, 0.4, 0.5, 0.1, 2.0
    _, knots = dynamics.simulate_path(np.array([0.0, 0.0, th0, w0]), np.array([[u]]), np.array([t]), v=10.0,
                                      gain=g, max_substep=0.05, drag=c)
    a = g * u / c
    assert knots[-1, 3] == pytest.approx(a + (w0 - a) * math.exp(-c * t), abs=1e-7)  # RK4 error only
    assert knots[-1, 2] == pytest.approx(th0 + a * t + (w0 - a) * (1 - math.exp(-c * t)) / c, abs=1e-7)


def test_zero_wind_and_drag_are_the_paper_model_bit_for_bit():
    x = np.array([[0.0, 0.0, 0.2, 0.3], [1.0, 5.0, -0.4, -0.1]])
    plain = dynamics.integrate(x, np.array([0.5, -1.0]), 0.7, np.array([9.0, 20.0]), 1.0, 14)
    zero = dynamics.integrate(x, np.array([0.5, -1.0]), 0.7, np.array([9.0, 20.0]), 1.0, 14,
                              wind=np.zeros(2), drag=0.0)
    np.testing.assert_array_equal(plain, zero)


def test_default_uncertain_is_todays_airplane():
    d = AirplaneDomain(obstacles=OBSTACLES)
    assert d.uncertain == ("speed",) and d.param_names == ("speed", "gain") and d.observed_param_indices == (0,)
    tasks = d.sample_tasks(5, np.random.default_rng(3))
    speeds = np.random.default_rng(3).uniform(5.0, 30.0, size=5)
    for t, v in zip(tasks, speeds):
        np.testing.assert_array_equal(t.params, [v, 1.0])
        np.testing.assert_array_equal(t.condition, [v])


@pytest.mark.parametrize("uncertain", [ALL, ["drag", "speed"], ["wind_y"], ["gain", "wind_x", "wind_y"]])
def test_every_subset_is_observed_in_the_order_listed(uncertain):
    d = AirplaneDomain(obstacles=OBSTACLES, uncertain=uncertain)
    assert d.param_names == tuple(UNCERTAIN_NAMES)
    assert d.observed_param_indices == tuple(UNCERTAIN_NAMES.index(n) for n in uncertain)
    tasks = d.sample_tasks(20, np.random.default_rng(0))
    P = np.stack([t.params for t in tasks])
    for t in tasks:
        np.testing.assert_array_equal(t.condition, t.params[list(d.observed_param_indices)])
    ranges = {"speed": d.speed_range, "gain": d.gain_range, "wind_x": d.wind_range, "wind_y": d.wind_range,
              "drag": d.drag_range}
    nominal = {"speed": d.partial_speed, "gain": d.gain, "wind_x": 0.0, "wind_y": 0.0, "drag": 0.0}
    for i, name in enumerate(UNCERTAIN_NAMES):
        if name in uncertain:
            assert np.all((P[:, i] >= ranges[name][0]) & (P[:, i] <= ranges[name][1])) and np.ptp(P[:, i]) > 0
        else:
            np.testing.assert_array_equal(P[:, i], nominal[name])


def test_the_feedback_law_covers_every_observed_parameter():
    from toil.learners.tvlqr import tvlqr_gains
    from toil.types import Trajectory

    d = AirplaneDomain(obstacles=OBSTACLES, uncertain=ALL)
    task = d.sample_tasks(1, np.random.default_rng(1))[0]
    controls, durations = np.array([[0.3], [-0.2], [0.1]]), np.array([0.5, 0.5, 0.5])
    _, knots = dynamics.simulate_path(d.x0, controls, durations, task.params[0], task.params[1], d.max_substep,
                                      *d.wind_and_drag(task.params))
    traj = Trajectory(states=knots, controls=controls, durations=durations, params=task.params,
                      condition=task.condition)
    K = tvlqr_gains(d, traj, d.observed_param_indices)
    assert K.shape == (3, 2, 4 + 5) and np.all(np.isfinite(K))
    assert np.all(np.abs(K[0, :, 4:]).max(axis=0) > 0)  # a deviation in any one of them moves the controls


def test_the_oracle_plans_with_the_wind_and_drag_the_simulator_applies():
    from domains.airplane.oracle import AirplaneOracle

    d = AirplaneDomain(obstacles=OBSTACLES, uncertain=ALL)
    o = AirplaneOracle(d, n_retries=2)
    params = np.array([10.0, 0.9, 1.0, -1.0, 0.2])  # a 1.4 m/s wind over a ~10 s flight
    traj = o.solve(d.x0, Task(params=params, condition=params))
    assert traj, traj
    T, X, U = o._unpack(_resolve(o, d, params))
    durations = np.full(o.n_intervals, T / o.n_intervals)
    _, true_knots = dynamics.simulate_path(d.x0, U[:, None], durations, 10.0, 0.9, d.max_substep,
                                           params[2:4], params[4])
    _, calm_knots = dynamics.simulate_path(d.x0, U[:, None], durations, 10.0, 0.9, d.max_substep)
    assert np.max(np.abs(X[:, :2] - true_knots[:, :2])) < 0.05  # the NLP's model is the simulator's
    assert np.max(np.abs(X[:, :2] - calm_knots[:, :2])) > 1.0  # and the wind is in it
    status, _, _ = d.judge_plan(d.x0, traj.controls, traj.durations, params)
    assert status == "goal"


def _resolve(o, d, params):
    """The raw NLP solution of one straight-guess solve (states as the NLP's own model predicts)."""
    T_range = o._time_range(d.x0, float(params[0]), o.wind_speed(params))
    lbx, ubx = o._bounds(d.x0, T_range)
    for bulge in o._bulges():
        _, sol = o._solve_nominal_nlp(d.x0, params, T_range, lbx, ubx, bulge)
        if sol is not None:
            return np.asarray(sol["x"]).ravel()
    raise AssertionError("no NLP solution")


def test_a_disturbance_gust_adds_to_the_steady_wind():
    d = AirplaneDomain(obstacles=[], uncertain=ALL)
    params = np.array([10.0, 1.0, 0.5, -0.3, 0.1])
    x = np.array([0.0, 0.0, 0.0, 0.0])
    gusty = d.step_disturbed(x, np.array([0.0]), 1.0, params, np.array([0.2, 0.1, 0.0]))
    calm = d.step(x, np.array([0.0]), 1.0, np.array([10.0, 1.0, 0.7, -0.2, 0.1]))
    np.testing.assert_allclose(gusty.next_state, calm.next_state, atol=1e-12)
    np.testing.assert_allclose(gusty.next_state[:2], [0.7, 10.0 - 0.2], atol=1e-12)


@pytest.mark.parametrize("kwargs, key, needle", [
    ({"uncertain": ["speed", "mass"]}, "domain.uncertain", "'mass'"),
    ({"uncertain": ["speed", "speed"]}, "domain.uncertain", "twice"),
    ({"uncertain": []}, "domain.uncertain", "non-empty"),
    ({"uncertain": "speed"}, "domain.uncertain", "list"),
    ({"gain_range": [1.2, 0.8]}, "domain.gain_range", "lo < hi"),
    ({"gain_range": [0.0, 1.0]}, "domain.gain_range", "0 < lo"),
    ({"wind_range": [1.0, 1.0]}, "domain.wind_range", "lo < hi"),
    ({"drag_range": [-0.1, 0.2]}, "domain.drag_range", "0 <= lo"),
    ({"uncertain": ["speed", "wind_x"], "wind_range": [-4.0, 4.0]}, "domain.wind_range", "slower"),
    ({"uncertain_weight": 0.0}, "domain.uncertain_weight", "positive"),
    ({"uncertain_fallback": "sideways"}, "domain.uncertain_fallback", "nearest_knot"),
])
def test_bad_uncertain_input_is_a_config_error_naming_it(kwargs, key, needle):
    with pytest.raises(ConfigError) as exc:
        AirplaneDomain(obstacles=OBSTACLES, **kwargs)
    assert exc.value.key == key and needle in str(exc.value) and "\n" not in str(exc.value)
    if key == "domain.uncertain":
        assert all(n in str(exc.value) for n in UNCERTAIN_NAMES)  # the valid names are listed


def test_partial_refuses_more_uncertain_parameters():
    d = AirplaneDomain(obstacles=OBSTACLES, uncertain=["speed", "gain"])
    with pytest.raises(ConfigError, match="setting=partial"):
        d.sample_observation(np.random.default_rng(0))


# -- end to end -------------------------------------------------------------------------------------
def run(script, *args):
    return run_script(script, *args, timeout=900)


@pytest.mark.parametrize("override, needle", [
    ("domain.uncertain=[speed,mass]", "mass"),
    ("domain.uncertain=[]", "non-empty"),
    ("domain.uncertain=[gain,gain]", "twice"),
    ("domain.drag_range=[0.5,0.1]", "domain.drag_range"),
])
def test_bad_uncertain_override_is_one_line_and_exit_2(tmp_path, override, needle):
    res = run("train.py", f"hydra.run.dir={tmp_path}", override)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "oracle").exists()


@pytest.mark.slow
def test_partial_with_more_uncertain_parameters_is_one_line_and_exit_2(tmp_path):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "setting=partial", "domain.uncertain=[speed,gain]")
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "domain.uncertain" in lines[0] and "setting=partial" in lines[0]
    assert not (tmp_path / "oracle").exists()


@pytest.mark.slow
def test_tiny_five_parameter_run_passes_the_outside_check(tmp_path):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "domain.uncertain=[speed,gain,wind_x,wind_y,drag]",
              "n_train=3", "n_test=3", "n_val=3", "oracle.n_retries=0")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["n_test"] == 3 and m["oracle_calls"] >= 3
    z = np.load(tmp_path / "rollouts.npz", allow_pickle=False)
    assert z["params"].shape == (3, 5) and z["condition"].shape == (3, 5)
    for i, name in enumerate(UNCERTAIN_NAMES):
        np.testing.assert_array_equal(z[name], z["params"][:, i])
    assert np.all(np.abs(z["wind_x"]) > 0) and np.all(z["drag"] > 0)
    check = run("check_rollouts.py", str(tmp_path))
    assert check.returncode == 0 and "3/3 verdicts agree" in check.stdout, check.stdout + check.stderr


def test_conformance_holds_with_every_parameter_uncertain():
    import test_domain_conformance as conf
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR, build_domain

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["domain=airplane", f"domain.uncertain=[{','.join(ALL)}]"])
    domain = build_domain(cfg)
    assert domain.param_names == tuple(UNCERTAIN_NAMES)
    conf._CACHE["airplane_k5"] = (cfg, domain)
    conf.test_domain_conforms("airplane_k5")
    from toil.domain import DOMAIN_CAPABILITIES
    for capability in DOMAIN_CAPABILITIES:
        conf.test_a_capability_is_offered_whole_or_not_at_all("airplane_k5", capability)
        check = vars(conf)[f"check_{capability.__name__}"]
        if isinstance(domain, capability) and capability.__name__ != "PartiallyObservableDomain":
            check(domain)  # partial is refused with more uncertain parameters (test above)


# -- selection and plans with more uncertain parameters ---------------------------------------------
def test_selection_defaults_let_the_speed_pick_the_plan_only_beyond_the_default():
    from toil.algorithms.toil import selection_config
    from toil.domain import SelectionDefaults

    default = AirplaneDomain(obstacles=OBSTACLES)
    assert isinstance(default, SelectionDefaults) and default.selection_defaults() == {}  # the paper's rule
    assert selection_config({}, default) == selection_config({}, object())
    k5 = AirplaneDomain(obstacles=OBSTACLES, uncertain=ALL, uncertain_weight=0.2)
    assert k5.selection_defaults() == {"condition_weight": [1.0, 0.2, 0.2, 0.2, 0.2], "fallback": "nearest_knot"}
    reordered = AirplaneDomain(obstacles=OBSTACLES, uncertain=["drag", "speed"], uncertain_fallback="least_score")
    assert reordered.selection_defaults() == {"condition_weight": [0.1, 1.0], "fallback": "least_score"}
    assert selection_config({"fallback": "least_score"}, k5)["fallback"] == "least_score"  # the command line wins


def test_a_weight_per_condition_column_scales_each_one():
    from toil.controllers import FeatureScaler

    X = np.random.default_rng(0).normal(size=(50, 6)) * [1, 2, 3, 4, 5, 6]
    plain = FeatureScaler(1.0, 3).fit(X)
    weighted = FeatureScaler([1.0, 0.5, 0.1], 3).fit(X)
    np.testing.assert_array_equal(weighted.scale_[:4], plain.scale_[:4])
    np.testing.assert_allclose(weighted.scale_[3:], plain.scale_[3:] / [1.0, 0.5, 0.1])
    np.testing.assert_array_equal(FeatureScaler(0.5, 3).fit(X).scale_, FeatureScaler([0.5] * 3, 3).fit(X).scale_)
    for bad in ([1.0, 0.5], [1.0, -1.0, 1.0], [], "heavy", True, [True, 1.0, 1.0]):  # a bool is no weight
        with pytest.raises(ConfigError, match="detector.condition_weight"):
            FeatureScaler(bad, 3)


@pytest.mark.slow
def test_plans_keep_the_uncertain_margins_and_the_default_keeps_its_own():
    from domains.airplane.oracle import AirplaneOracle

    k1 = AirplaneOracle(AirplaneDomain(obstacles=OBSTACLES), uncertain_obstacle_margin=1.0, uncertain_u_margin=0.8)
    assert k1.obstacle_margin == 0.5 and k1.u_margin == 1.0  # [speed]: the paper's plans
    lbx, ubx = k1._bounds(k1.domain.x0, (1.0, 2.0))
    assert ubx[5] == k1.domain.u_max
    d = AirplaneDomain(obstacles=OBSTACLES, uncertain=ALL)
    o = AirplaneOracle(d, uncertain_obstacle_margin=1.0, uncertain_u_margin=0.8)
    assert o.obstacle_margin == 1.0 and o.u_margin == 0.8
    params = np.array([20.0, 1.1, 0.5, -0.5, 0.1])
    traj = o.solve(d.x0, Task(params=params, condition=params))
    assert traj, traj
    assert np.max(np.abs(traj.controls)) <= 0.8 * d.u_max + 1e-9
    fine, _ = dynamics.simulate_path(d.x0, traj.controls, traj.durations, *params[:2], d.max_substep,
                                     params[2:4], params[4])
    clearance = np.linalg.norm(fine[:, None, :2] - d.obstacles[None, :, :2], axis=2) - d.obstacles[None, :, 2]
    assert clearance.min() > 0.9  # the wider berth (the NLP enforces it at its substeps)
    assert traj.info["margins"] == "uncertain"
    assert AirplaneOracle(d).obstacle_margin == 0.5  # null: obstacle_margin
    # a fast, sluggish airframe has no plan within the margins: the paper's bounds, not a failure
    sluggish = np.array([28.66, 0.87, 0.55, -0.9, 0.13])
    fallback = o.solve(d.x0, Task(params=sluggish, condition=sluggish))
    assert fallback and fallback.info["margins"] == "paper"
    assert [a["margins"] for a in fallback.info["attempts"]][:3] == ["uncertain"] * 3
    assert o.u_margin == 0.8 and o.obstacle_margin == 1.0  # restored after the fallback
    assert "margins" not in k1.solve(k1.domain.x0, Task(params=np.array([20.0, 1.0]),
                                                        condition=np.array([20.0]))).info


@pytest.mark.parametrize("kwargs, key", [
    ({"uncertain_obstacle_margin": -1.0}, "oracle.uncertain_obstacle_margin"),
    ({"uncertain_u_margin": 0.0}, "oracle.uncertain_u_margin"),
    ({"uncertain_u_margin": 1.5}, "oracle.uncertain_u_margin"),
])
def test_bad_uncertain_oracle_margin_is_a_config_error(kwargs, key):
    from domains.airplane.oracle import AirplaneOracle

    with pytest.raises(ConfigError) as exc:
        AirplaneOracle(AirplaneDomain(obstacles=OBSTACLES, uncertain=ALL), **kwargs)
    assert exc.value.key == key and "\n" not in str(exc.value)


@pytest.mark.slow
def test_a_condition_weight_list_of_the_wrong_length_stops_before_any_oracle_call(tmp_path):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "domain.uncertain=[speed,gain,wind_x]",
              "detector.condition_weight=[1,0.1]")
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "detector.condition_weight" in lines[0] and "(3 here)" in lines[0]
    assert "Traceback" not in res.stderr and not list((tmp_path / "oracle").glob("*.npz"))


def test_reuse_accepts_a_run_that_differs_only_in_keys_no_answer_depends_on(tmp_path):
    """The airplane oracle declares the selection and feedback keys answer-neutral: a saved run
    that differs there (or predates them) may answer, one that differs in the dynamics may not."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from toil.cli import CONF_DIR, check_same_oracle

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        mine = compose("config", overrides=["domain.uncertain=[speed,gain]"])
        neutral = compose("config", overrides=["domain.uncertain=[speed,gain]", "domain.uncertain_weight=0.5",
                                               "domain.lqr_r=[2.0,10.0]"])
        dynamics = compose("config", overrides=["domain.uncertain=[speed,gain]", "domain.gain_range=[0.9,1.1]"])
    for name, cfg in (("neutral", neutral), ("dynamics", dynamics)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    older = OmegaConf.to_container(neutral, resolve=True)
    del older["domain"]["uncertain_fallback"]  # a run made before the key existed
    (tmp_path / "older").mkdir()
    (tmp_path / "older" / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(older)))
    check_same_oracle(mine, tmp_path / "neutral")
    check_same_oracle(mine, tmp_path / "older")
    with pytest.raises(ConfigError, match="domain.gain_range"):
        check_same_oracle(mine, tmp_path / "dynamics")
