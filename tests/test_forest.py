import numpy as np
import pytest
from sklearn.base import clone
from sklearn.ensemble import RandomForestRegressor

from toil.learners.forest import RandomForest, predict_flat


@pytest.mark.parametrize("bootstrap", [False, True])
@pytest.mark.parametrize("n_outputs", [1, 2])
def test_flat_inference_predicts_exactly_what_sklearn_predicts(bootstrap, n_outputs):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 5))
    y = np.column_stack([np.sin(X[:, 0]) + X[:, 1], X[:, 2] ** 2])[:, :n_outputs]
    y = y[:, 0] if n_outputs == 1 else y
    model = RandomForest(n_estimators=25, bootstrap=bootstrap, max_features=0.6, random_state=3).fit(X, y)
    reference = RandomForestRegressor(n_estimators=25, bootstrap=bootstrap, max_features=0.6,
                                      random_state=3).fit(X, y)
    Q = rng.normal(size=(300, 5)) * 1.5
    np.testing.assert_array_equal(model.predict(Q), reference.predict(Q))
    np.testing.assert_array_equal(model.predict(Q), model.estimator_.predict(Q))


def test_sklearn_estimator_contract():
    est = RandomForest(n_estimators=3, bootstrap=True)
    assert est.get_params()["n_estimators"] == 3
    cloned = clone(est)
    assert cloned is not est and cloned.get_params() == est.get_params()
    assert not hasattr(cloned, "arrays_")
    X, y = np.arange(20.0).reshape(10, 2), np.arange(10.0)
    assert est.fit(X, y) is est
    assert hasattr(est, "arrays_") and est.n_features_in_ == 2


def test_single_row_and_leaf_self_loops():
    X, y = np.array([[0.0], [1.0]]), np.array([5.0, 7.0])
    model = RandomForest(n_estimators=2).fit(X, y)
    assert model.predict(np.array([[0.2]]))[0] == 5.0
    assert predict_flat(model.arrays_, np.array([2.0])).shape == (1, 1)
