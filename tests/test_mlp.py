import numpy as np
import pytest
from sklearn.base import clone

from toil.errors import ConfigError
from toil.learners.mlp import MLPEnsemble


def data(n=40, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 3))
    Y = np.column_stack([np.sin(2 * X[:, 0]) + X[:, 1], 0.5 * X[:, 2] + 3.0])
    return X, Y


def test_estimator_contract():
    est = MLPEnsemble(n_members=3, hidden=8, depth=1, max_iter=20)
    cloned = clone(est)
    assert cloned.get_params() == est.get_params() and not hasattr(cloned, "weights_")
    X, Y = data()
    assert est.fit(X, Y) is est
    assert est.n_features_in_ == 3 and est.n_outputs_ == 2
    assert [W.shape for W in est.weights_] == [(3, 3, 8), (3, 8, 2)]
    assert est.predict(X).shape == (40, 2) and est.predict_members(X).shape == (3, 40, 2)
    assert est.fit(X, Y[:, 0]).predict(X).shape == (40,)


def test_fits_a_smooth_function_and_disagrees_more_away_from_the_data():
    X, Y = data()
    est = MLPEnsemble(n_members=5, hidden=32, depth=2, max_iter=800, random_state=1).fit(X, Y)
    assert np.abs(est.predict(X) - Y).max() < 0.1  # targets span about 3
    far = X * 6.0
    assert est.disagreement(far).mean() > 3 * est.disagreement(X).mean()


def test_batched_members_equal_one_network_at_a_time():
    X, Y = data()
    est = MLPEnsemble(n_members=4, hidden=16, depth=3, max_iter=30).fit(X, Y)
    Q = np.random.default_rng(5).normal(size=(6, 3))
    for m in range(4):
        h = (Q - est.x_mean_) / est.x_scale_
        for W, b in zip(est.weights_[:-1], est.biases_[:-1]):
            h = np.tanh(h @ W[m] + b[m])
        out = (h @ est.weights_[-1][m] + est.biases_[-1][m]) * est.y_scale_ + est.y_mean_
        np.testing.assert_allclose(est.predict_members(Q)[m], out, rtol=1e-12, atol=1e-12)


def test_same_seed_same_fit_and_arrays_round_trip():
    X, Y = data()
    a = MLPEnsemble(max_iter=50, random_state=3).fit(X, Y)
    b = MLPEnsemble(max_iter=50, random_state=3).fit(X, Y)
    np.testing.assert_array_equal(a.predict(X), b.predict(X))
    c = MLPEnsemble(**a.get_params()).set_arrays(a.to_arrays(), a.n_outputs_)
    np.testing.assert_array_equal(c.predict(X), a.predict(X))


@pytest.mark.parametrize("bad", [{"n_members": 0}, {"hidden": 1.5}, {"activation": "sigmoid"}])
def test_bad_parameters_are_config_errors(bad):
    with pytest.raises(ConfigError):
        MLPEnsemble(**bad).fit(*data())


# -- Sobolev training, the output-layer refit, the device ------------------------------------------
def smooth(X):
    return np.column_stack([np.sin(2 * X[:, 0]) + X[:, 1] * X[:, 2], 0.5 * X[:, 2] ** 2 + 3.0])


def smooth_jacobian(X):
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2], J[:, 1, 2] = 2 * np.cos(2 * X[:, 0]), X[:, 2], X[:, 1], X[:, 2]
    return J


def test_jacobian_is_the_derivative_of_predict():
    X, Y = data()
    est = MLPEnsemble(n_members=3, hidden=8, depth=2, max_iter=50).fit(X, Y)
    Q, eps = np.random.default_rng(2).normal(size=(5, 3)), 1e-6
    numeric = np.stack([(est.predict(Q + eps * e) - est.predict(Q - eps * e)) / (2 * eps) for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(est.jacobian(Q), numeric, atol=1e-7)


def test_sobolev_fit_learns_the_slopes_and_generalizes_better():
    rng = np.random.default_rng(0)
    X, Q = rng.uniform(-1, 1, size=(20, 3)), rng.uniform(-1, 1, size=(200, 3))
    plain = MLPEnsemble(max_iter=600).fit(X, smooth(X))
    sobolev = MLPEnsemble(max_iter=600).fit(X, smooth(X), jacobian=smooth_jacobian(X))
    assert np.abs(sobolev.jacobian(X) - smooth_jacobian(X)).mean() < 0.2 * np.abs(plain.jacobian(X) - smooth_jacobian(X)).mean()
    assert np.abs(sobolev.predict(Q) - smooth(Q)).mean() < 0.5 * np.abs(plain.predict(Q) - smooth(Q)).mean()
    D = rng.normal(size=(20, 3, 2))  # slopes asked along given directions only
    along = MLPEnsemble(max_iter=600).fit(X, smooth(X), jacobian=np.einsum("nod,ndp->nop", smooth_jacobian(X), D),
                                          directions=D)
    err = np.einsum("nod,ndp->nop", along.jacobian(X) - smooth_jacobian(X), D)
    assert np.abs(err).mean() < 0.05


def test_refit_output_reproduces_the_rows_exactly():
    X, Y = data(n=20)
    est = MLPEnsemble(n_members=3, hidden=32, max_iter=100, refit_output=True).fit(X, Y, jacobian=np.zeros((20, 2, 3)))
    np.testing.assert_allclose(est.predict(X), Y, rtol=0, atol=1e-9)
    assert np.abs(MLPEnsemble(n_members=3, hidden=32, max_iter=100).fit(X, Y).predict(X) - Y).max() > 1e-4
    many = MLPEnsemble(n_members=2, hidden=4, max_iter=50, refit_output=True).fit(X, Y)  # 20 rows > 5 unknowns
    assert np.isfinite(many.predict(X)).all() and np.abs(many.predict(X) - Y).max() < 2.0


def test_fits_on_one_torch_thread_by_default():
    import torch

    MLPEnsemble(max_iter=5).fit(*data())
    assert torch.get_num_threads() == 1


@pytest.mark.parametrize("device", ["tpu", "cuda:x"])
def test_an_unknown_device_is_a_config_error(device):
    with pytest.raises(ConfigError, match="device"):
        MLPEnsemble(max_iter=5, device=device).fit(*data())


def test_cuda_where_there_is_none_is_a_config_error_naming_it():
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    from toil.controllers import controller_spec

    with pytest.raises(ConfigError, match="learner.device.*CUDA is not available"):
        controller_spec(device="cuda", regressor=MLPEnsemble(), name="mlp")
    with pytest.raises(ConfigError, match="CUDA"):
        MLPEnsemble(max_iter=5, device="cuda").fit(*data())


@pytest.mark.slow
def test_train_with_learner_device_cuda_exits_2_where_there_is_none(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, str(root / "scripts" / "train.py"), "learner=mlp", "learner.device=cuda",
                          f"hydra.run.dir={tmp_path}"], cwd=root, capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "learner.device" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "oracle").exists() or not any((tmp_path / "oracle").glob("*.npz"))


def test_cuda_fit_agrees_with_the_cpu_fit():
    import torch

    if not torch.cuda.is_available():
        pytest.skip("no CUDA here")
    X, Y = data()
    J = np.random.default_rng(1).normal(size=(len(X), 2, 3))
    cpu = MLPEnsemble(max_iter=200, refit_output=True).fit(X, Y, jacobian=J)
    gpu = MLPEnsemble(max_iter=200, refit_output=True, device="cuda").fit(X, Y, jacobian=J)
    Q = np.random.default_rng(2).normal(size=(50, 3))
    np.testing.assert_allclose(gpu.predict(Q), cpu.predict(Q), rtol=0, atol=1e-6)


# -- the local controllers it makes --------------------------------------------------------------
def test_sobolev_targets_are_the_law_across_the_plan(airplane, small_trajectories):
    from toil.generator import FeatureScaler
    from toil.learners.mlp import sobolev_targets
    from toil.learners.tvlqr import tvlqr_gains

    t = small_trajectories[0]
    scaler = FeatureScaler().fit(airplane.features(t.states, t.condition))
    K = tvlqr_gains(airplane, t, (0,))
    st = sobolev_targets(airplane, t, scaler, K, (0,))
    J, D = st["jacobian"], st["directions"]
    assert J.shape == (t.horizon, 2, 4) and D.shape == (t.horizon, 5, 4)  # 5 z columns less the tangent
    for j in (0, 7, t.horizon - 1):
        np.testing.assert_allclose(D[j].T @ D[j], np.eye(4), atol=1e-8)  # orthonormal in row space
        # a row move along a direction is a z move (row = z / scale); the law's slope along it
        dz = D[j] * scaler.scale_[:, None]
        np.testing.assert_allclose(J[j], -K[j] @ dz, rtol=1e-6, atol=1e-9)
        lo, hi = max(j - 1, 0), min(j + 1, t.horizon)
        tangent = np.concatenate([airplane.state_difference(t.states[hi], t.states[lo]), [0.0]]) / scaler.scale_
        assert np.abs(tangent @ D[j]).max() < 1e-8 * np.linalg.norm(tangent)  # not along the plan


@pytest.mark.parametrize("fit_on", ["sobolev", "sobolev_feedforward"])
def test_sobolev_controllers_reproduce_their_plan_and_save(airplane, small_trajectories, tmp_path, fit_on):
    from toil.generator import ControllerSpec, FeatureScaler, TrajectoryGenerator, build_local_controller

    trajs = [t for t in small_trajectories if t][:3]
    scaler = FeatureScaler().fit(np.vstack([airplane.features(t.states, t.condition) for t in trajs]))
    spec = ControllerSpec("mlp", MLPEnsemble(3, hidden=32, max_iter=150, refit_output=True), True, fit_on=fit_on)
    gen = TrajectoryGenerator(airplane, scaler, 0.1, spec, (0,))
    for t in trajs:
        gen.add(build_local_controller(airplane, t, scaler, spec, (0,)))
    c = gen.controllers[0]
    assert (c.gains is None) == (fit_on == "sobolev")  # the learned law is the whole controller
    for j in range(c.trajectory.horizon):  # on its own plan it issues the plan's controls
        u, dt, sel = gen.act(c.trajectory.states[j], c.trajectory.condition)
        assert sel.index == 0
        np.testing.assert_allclose(u, c.trajectory.controls[j], atol=1e-8)
        assert abs(dt - c.trajectory.durations[j]) < 1e-8
    gen.save(tmp_path / "g.npz")
    loaded = TrajectoryGenerator.load(tmp_path / "g.npz", airplane)
    assert loaded.spec.fit_on == fit_on
    x = c.trajectory.states[4] + np.array([0.5, -0.3, 0.05, 0.02])
    assert np.array_equal(loaded.act(x, c.trajectory.condition)[0], gen.act(x, c.trajectory.condition)[0])
