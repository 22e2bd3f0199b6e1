"""detector=ensemble (toil/detectors/ensemble.py): the members' disagreement as a coverage test."""

import numpy as np
import pytest
from sklearn.base import clone

from conftest import run_script
from toil.detectors import DETECTORS, EnsembleDisagreement, StackedEnsemble, detector_from_config
from toil.detectors.ensemble import leave_one_out_spread, random_features
from toil.errors import ConfigError
from toil.generator import ControllerSpec, FeatureScaler, SelectionRule, TrajectoryGenerator, build_local_controller

SMALL = dict(n_members=8, n_features=64, bandwidth=1.0)


def plan(n=15, seed=0):
    """A smooth curve through feature space, like a plan's standardized knots."""
    s = np.linspace(0.0, 1.0, n)
    rng = np.random.default_rng(seed)
    return np.column_stack([np.sin(3 * s), 2 * s, np.cos(2 * s), np.full(n, rng.normal())])


def test_estimator_contract_and_the_threshold_is_its_widest_leave_one_out_disagreement():
    det = EnsembleDisagreement(**SMALL, relative=False)
    assert clone(det).get_params() == det.get_params() and not hasattr(clone(det), "threshold_")
    D = plan()
    assert det.fit(D) is det
    W, b, prior = random_features(det.get_params(), D.shape[1])
    loo = leave_one_out_spread(det.get_params(), D, W, b, prior)
    assert det.threshold_ == pytest.approx(loo.max(), rel=1e-12) and det.scale_ == 1.0
    assert det.score(D).max() < 0.2 * det.threshold_  # the members agree where they were fit
    assert det.score(D).shape == (len(D),) and det.score(D[0]).shape == (1,)
    assert not det.is_anomaly(D).any()  # the plan covers itself
    far = D + np.array([3.0, -3.0, 3.0, 2.0])
    assert det.is_anomaly(far).all()
    rel = EnsembleDisagreement(**SMALL, relative=True, margin=2.0).fit(D)
    assert rel.threshold_ == 2.0
    np.testing.assert_allclose(rel.score(far), det.score(far) / det.threshold_, rtol=1e-12)


def test_the_score_grows_with_distance_at_the_same_rate_for_every_plan():
    """What the MLP members lacked (docs/neural.md): the members share their random features and
    priors, so away from any plan the disagreement grows with the distance, in every direction,
    for every plan alike; the least score is the nearest plan's."""
    rng = np.random.default_rng(1)
    plans = [plan(12, 0), plan(12, 1) + np.array([0.0, 0.0, 0.0, 3.0]), 0.5 * plan(8, 2) - 1.0]
    stacked = EnsembleDisagreement(**{**SMALL, "n_members": 32, "n_features": 256}).stack(plans)
    for k, D in enumerate(plans):
        means = []
        for r in (0.1, 0.3, 0.6, 1.2):
            dirs = rng.normal(size=(200, 4))
            Q = D[rng.integers(len(D), size=200)] + r * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
            means.append(stacked.score(Q)[:, k].mean())
        assert np.all(np.diff(means) > 0), means
    Q = np.vstack([D + rng.normal(0.0, 0.1, D.shape) for D in plans])
    truth = np.concatenate([np.full(len(D), k) for k, D in enumerate(plans)])
    assert np.mean(stacked.score(Q).argmin(1) == truth) > 0.95


def test_stacked_scores_equal_one_set_at_a_time_and_fits_are_deterministic():
    sets = [plan(12, 0), plan(15, 1)[::-1].copy(), plan(9, 2) + 0.5, plan(1, 3)]
    stacked = EnsembleDisagreement(**SMALL).stack(sets)
    assert isinstance(stacked, StackedEnsemble) and stacked.n_sets == 4
    Q = np.random.default_rng(3).normal(size=(7, 4))
    S = stacked.score(Q)
    assert S.shape == (7, 4)
    for k, D in enumerate(sets):
        one = EnsembleDisagreement(**SMALL).fit(D)
        np.testing.assert_allclose(S[:, k], one.score(Q), rtol=1e-10, atol=1e-14)
        assert stacked.thresholds[k] == pytest.approx(one.threshold_, rel=1e-10)
    np.testing.assert_array_equal(EnsembleDisagreement(**SMALL).stack(sets).score(Q), S)


@pytest.mark.parametrize("bad", [{"n_members": 1}, {"n_features": 0}, {"n_features": 2.5}, {"margin": -1.0},
                                 {"margin": "wide"}, {"bandwidth": 0}, {"noise": -1.0}, {"relative": "yes"}])
def test_bad_parameters_are_config_errors(bad):
    with pytest.raises(ConfigError):
        EnsembleDisagreement(**{**SMALL, **bad}).fit(plan())


def test_it_is_registered_and_built_from_its_config():
    assert DETECTORS["ensemble"] is EnsembleDisagreement
    det = detector_from_config({"_target_": "toil.detectors.EnsembleDisagreement", "name": "ensemble", **SMALL,
                                "margin": 1.5, "sticky": None})
    assert isinstance(det, EnsembleDisagreement) and det.margin == 1.5
    auto = detector_from_config({"_target_": "toil.detectors.EnsembleDisagreement", "bandwidth": "auto"})
    assert auto.bandwidth == EnsembleDisagreement().bandwidth  # a rule: chosen later, as the MMD's
    with pytest.raises(ConfigError):
        detector_from_config({"_target_": "toil.detectors.EnsembleDisagreement", "n_members": 1})


def make_generator(domain, trajectories, detector, rule=None):
    trajs = [t for t in trajectories if t]
    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajs]))
    spec = ControllerSpec("tvlqr", None, True)
    gen = TrajectoryGenerator(domain, scaler, None, spec, (0,), detector=detector, rule=rule)
    for t in trajs:
        gen.add(build_local_controller(domain, t, scaler, spec, (0,)))
    return gen


def probe_states(gen, n=60, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = gen.controllers[i % len(gen)].trajectory
        out.append((t.states[int(rng.integers(t.horizon))] + rng.normal(0.0, [0.5, 0.5, 0.1, 0.1][:t.states.shape[1]])
                    * (1 + 20 * (i % 3 == 2)), np.asarray(t.condition, float) + rng.normal(0.0, 0.5)))
    return out


@pytest.mark.slow
def test_a_generator_selects_with_it_on_the_compiled_path_and_saves_and_loads_it(airplane, small_trajectories,
                                                                                 tmp_path):
    gen = make_generator(airplane, small_trajectories, EnsembleDisagreement(**SMALL))
    assert gen.policy_path == "compiled"  # toil/compiled_ensemble.py, checked against the reference
    t = gen.controllers[2].trajectory
    u, dt, sel = gen.act(t.states[3], t.condition)
    assert sel.covered and sel.index == 2  # on its own plan, at its own speed
    far = t.states[3] + np.array([30.0, 0.0, 1.0, 0.0])
    assert not gen.act(far, t.condition)[2].covered
    for x, c in probe_states(gen):
        a, b = gen.act(x, c), gen.act_reference(x, c)
        assert a[2][:3] == b[2][:3] and np.allclose(a[0], b[0], atol=1e-9) and abs(a[1] - b[1]) <= 1e-9
    X = np.array([x for x, _ in probe_states(gen)])
    C = np.array([c for _, c in probe_states(gen)])
    U, DT, batch = gen.act_batch(X, C)
    for i, (x, c) in enumerate(probe_states(gen)):
        assert batch.index[i] == gen.act(x, c)[2].index
    gen.save(tmp_path / "generator.npz")
    loaded = TrajectoryGenerator.load(tmp_path / "generator.npz", airplane)
    np.testing.assert_array_equal(loaded.selector.thresholds, gen.selector.thresholds)
    for state in (t.states[3], far, t.states[7] + 0.2):
        a, b = gen.act(state, t.condition), loaded.act(state, t.condition)
        assert a[2][:3] == b[2][:3] and np.array_equal(a[0], b[0]) and a[1] == b[1]


def test_the_stateful_rules_use_it_too_on_the_row_kernels(airplane, small_trajectories):
    rule = SelectionRule(sticky=True, progress=True, fallback="nearest_knot")
    gen = make_generator(airplane, small_trajectories, EnsembleDisagreement(**SMALL), rule)
    assert gen.policy_path == "row_kernels"
    memory = gen.new_memory()
    t = gen.controllers[1].trajectory
    for j in range(4):
        _, _, sel = gen.act(t.states[j], t.condition, memory=memory)
        assert sel.index == 1 and sel.knot == j
    fast, ref = gen.new_memory(), gen.new_memory()
    for x, c in probe_states(gen, 40, 1):  # one long episode through near and far states
        a = gen.act(x, c, memory=fast)
        b = gen.act_reference(x, c, memory=ref)
        assert a[2][:3] == b[2][:3] and np.allclose(a[0], b[0], atol=1e-9)
        ref.commit(b[2])


def train(*args):
    return run_script("train.py", *args, timeout=900)


@pytest.mark.slow
def test_train_runs_end_to_end_on_the_airplane_with_detector_ensemble(tmp_path):
    out = train("detector=ensemble", "n_train=4", "n_test=3", "n_val=2", "max_steps=25", f"hydra.run.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "success" in out.stdout and (tmp_path / "generator.npz").is_file()
    import json

    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["n_test"] == 3 and m["n_controllers"] >= 4 and m["policy_path"] == "compiled"


@pytest.mark.slow
def test_train_runs_end_to_end_on_the_hand_with_detector_ensemble(tmp_path):
    pytest.importorskip("mujoco")
    pytest.importorskip("cma")
    out = train("experiment=manip_ci", "detector=ensemble", f"hydra.run.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "on manip" in out.stdout and (tmp_path / "rollouts.npz").is_file()
