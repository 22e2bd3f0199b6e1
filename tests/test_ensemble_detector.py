"""detector=ensemble (toil/detectors/ensemble.py): the members' disagreement as a coverage test."""

import numpy as np
import pytest
from sklearn.base import clone

from conftest import run_script
from toil.detectors import DETECTORS, EnsembleDisagreement, StackedEnsemble, detector_from_config
from toil.detectors import ensemble as ensemble_module
from toil.errors import ConfigError
from toil.generator import ControllerSpec, FeatureScaler, SelectionRule, TrajectoryGenerator, build_local_controller

SMALL = dict(n_members=3, hidden=8, depth=2, max_iter=150)


def plan(n=15, seed=0):
    """A smooth curve through feature space, like a plan's standardized knots."""
    s = np.linspace(0.0, 1.0, n)
    rng = np.random.default_rng(seed)
    return np.column_stack([np.sin(3 * s), 2 * s, np.cos(2 * s), np.full(n, rng.normal())])


def test_estimator_contract_and_the_threshold_is_calibrated_on_the_plan_itself():
    det = EnsembleDisagreement(**SMALL)
    assert clone(det).get_params() == det.get_params() and not hasattr(clone(det), "threshold_")
    D = plan()
    assert det.fit(D) is det
    mid = 0.5 * (D[1:] + D[:-1])
    assert det.threshold_ == 1.0 and max(det.score(mid).max(), det.score(D).max()) == pytest.approx(1.0, rel=1e-12)
    raw = EnsembleDisagreement(**SMALL, relative=False, margin=2.0).fit(D)
    assert raw.threshold_ == pytest.approx(2 * det.scale_, rel=1e-12)
    np.testing.assert_allclose(raw.score(D + 0.3), det.score(D + 0.3) * det.scale_, rtol=1e-12)
    assert det.score(D).shape == (len(D),) and det.score(D[0]).shape == (1,)
    assert not det.is_anomaly(D).any() and not det.is_anomaly(mid).any()  # the plan covers itself
    far = D + np.array([3.0, -3.0, 3.0, 2.0])
    assert det.is_anomaly(far).all() and det.score(far).min() > 2 * det.threshold_


def test_stacked_scores_equal_one_set_at_a_time_and_fits_are_cached(monkeypatch):
    sets = [plan(12, 0), plan(15, 1)[::-1].copy(), plan(9, 2) + 0.5]
    stacked = EnsembleDisagreement(**SMALL).stack(sets)
    assert isinstance(stacked, StackedEnsemble) and stacked.n_sets == 3
    Q = np.random.default_rng(3).normal(size=(7, 4))
    S = stacked.score(Q)
    assert S.shape == (7, 3)
    for k, D in enumerate(sets):
        one = EnsembleDisagreement(**SMALL).fit(D)
        np.testing.assert_allclose(S[:, k], one.score(Q), rtol=1e-10, atol=1e-14)
        assert stacked.thresholds[k] == pytest.approx(one.threshold_, rel=1e-10)
    from toil.learners.mlp import MLPEnsemble

    def no_refit(*args, **kwargs):
        raise AssertionError("refit a data set it has fit before")

    monkeypatch.setattr(MLPEnsemble, "fit", no_refit)
    again = EnsembleDisagreement(**SMALL).stack(sets)  # the coverage loop re-stacks: no refit
    np.testing.assert_array_equal(again.score(Q), S)


def test_same_parameters_and_data_same_fit_even_after_the_cache_is_cleared():
    D = plan()
    a = EnsembleDisagreement(**SMALL).fit(D)
    ensemble_module._CACHE.clear()
    b = EnsembleDisagreement(**SMALL).fit(D)
    assert a.threshold_ == b.threshold_
    np.testing.assert_array_equal(a.score(D + 0.1), b.score(D + 0.1))


@pytest.mark.parametrize("bad", [{"n_members": 1}, {"hidden": 0}, {"max_iter": 2.5}, {"margin": -1.0},
                                 {"margin": "wide"}, {"learning_rate": 0}, {"relative": "yes"}])
def test_bad_parameters_are_config_errors(bad):
    with pytest.raises(ConfigError):
        EnsembleDisagreement(**{**SMALL, **bad}).fit(plan())


def test_it_is_registered_and_built_from_its_config():
    assert DETECTORS["ensemble"] is EnsembleDisagreement
    det = detector_from_config({"_target_": "toil.detectors.EnsembleDisagreement", "name": "ensemble", **SMALL,
                                "margin": 1.5, "sticky": None})
    assert isinstance(det, EnsembleDisagreement) and det.margin == 1.5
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


def test_a_generator_selects_with_it_and_saves_and_loads_its_fitted_members(airplane, small_trajectories, tmp_path):
    gen = make_generator(airplane, small_trajectories, EnsembleDisagreement(**SMALL))
    assert gen.compiled_policy is None and gen.row_kernels is None  # a kind the kernels do not know
    t = gen.controllers[2].trajectory
    u, dt, sel = gen.act(t.states[3], t.condition)
    assert sel.covered and sel.index == 2  # on its own plan, at its own speed
    far = t.states[3] + np.array([30.0, 0.0, 1.0, 0.0])
    assert not gen.act(far, t.condition)[2].covered
    gen.save(tmp_path / "generator.npz")
    thresholds = gen.selector.thresholds.copy()
    ensemble_module._CACHE.clear()
    loaded = TrajectoryGenerator.load(tmp_path / "generator.npz", airplane)
    assert len(ensemble_module._CACHE) == len(gen)  # the stored members, not refits
    np.testing.assert_array_equal(loaded.selector.thresholds, thresholds)
    for state in (t.states[3], far, t.states[7] + 0.2):
        a, b = gen.act(state, t.condition), loaded.act(state, t.condition)
        assert a[2][:3] == b[2][:3] and np.array_equal(a[0], b[0]) and a[1] == b[1]


def test_the_stateful_rules_use_it_too(airplane, small_trajectories):
    rule = SelectionRule(sticky=True, progress=True, fallback="nearest_knot")
    gen = make_generator(airplane, small_trajectories, EnsembleDisagreement(**SMALL), rule)
    memory = gen.new_memory()
    t = gen.controllers[1].trajectory
    for j in range(4):
        _, _, sel = gen.act(t.states[j], t.condition, memory=memory)
        assert sel.index == 1 and sel.knot == j


def train(*args):
    return run_script("train.py", *args, timeout=900)


@pytest.mark.slow
def test_train_runs_end_to_end_on_the_airplane_with_detector_ensemble(tmp_path):
    out = train("detector=ensemble", "n_train=4", "n_test=3", "n_val=2", "max_steps=25",
                "detector.max_iter=100", f"hydra.run.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "success" in out.stdout and (tmp_path / "generator.npz").is_file()
    import json

    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["n_test"] == 3 and m["n_controllers"] >= 4


@pytest.mark.slow
def test_train_runs_end_to_end_on_the_hand_with_detector_ensemble(tmp_path):
    pytest.importorskip("mujoco")
    pytest.importorskip("cma")
    out = train("experiment=manip_ci", "detector=ensemble", "detector.max_iter=100", f"hydra.run.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "on manip" in out.stdout and (tmp_path / "rollouts.npz").is_file()
