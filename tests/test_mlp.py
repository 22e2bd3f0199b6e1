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
