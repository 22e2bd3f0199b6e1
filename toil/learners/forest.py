"""Random forest regressor (scikit-learn's, as the paper) with fast array inference.

`RandomForest.fit` trains a `sklearn.ensemble.RandomForestRegressor`, then flattens
its trees into padded numpy arrays; `predict` walks all trees at once, which costs
microseconds instead of scikit-learn's ~5 ms per-call overhead and predicts exactly
what scikit-learn predicts (X is rounded to float32 first, as scikit-learn does).
The arrays are also what a saved generator stores, so loading needs no pickle.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin


class RandomForest(RegressorMixin, BaseEstimator):
    def __init__(self, n_estimators: int = 10, bootstrap: bool = False, max_features=1.0,
                 min_samples_leaf: int = 1, max_depth=None, random_state: int | None = 0):
        self.n_estimators = n_estimators
        self.bootstrap = bootstrap
        self.max_features = max_features
        self.min_samples_leaf = min_samples_leaf
        self.max_depth = max_depth
        self.random_state = random_state

    def fit(self, X, y):
        from sklearn.ensemble import RandomForestRegressor

        X = np.asarray(X, dtype=float)
        y = np.asarray(y, dtype=float)
        forest = RandomForestRegressor(
            n_estimators=self.n_estimators, bootstrap=self.bootstrap, max_features=self.max_features,
            min_samples_leaf=self.min_samples_leaf, max_depth=self.max_depth,
            random_state=self.random_state, n_jobs=1)
        forest.fit(X, y)
        self.estimator_ = forest
        self.n_features_in_ = X.shape[1]
        self.n_outputs_ = 1 if y.ndim == 1 else y.shape[1]
        self.arrays_ = flatten_forest(forest)
        return self

    def predict(self, X) -> np.ndarray:
        out = predict_flat(self.arrays_, X)
        return out[:, 0] if self.n_outputs_ == 1 else out


def flatten_forest(forest) -> dict[str, np.ndarray]:
    """Padded per-tree node arrays: feature, threshold, left, right (T, n) and value (T, n, k)."""
    trees = [est.tree_ for est in forest.estimators_]
    n_max = max(t.node_count for t in trees)
    n_out = trees[0].value.shape[1]
    T = len(trees)
    feature = np.zeros((T, n_max), np.int64)
    threshold = np.zeros((T, n_max))
    left = np.zeros((T, n_max), np.int64)
    right = np.zeros((T, n_max), np.int64)
    value = np.zeros((T, n_max, n_out))
    depth = 0
    for i, t in enumerate(trees):
        n = t.node_count
        leaf = t.children_left[:n] < 0
        idx = np.arange(n)
        feature[i, :n] = np.where(leaf, 0, t.feature[:n])
        threshold[i, :n] = t.threshold[:n]
        left[i, :n] = np.where(leaf, idx, t.children_left[:n])  # leaves point to themselves
        right[i, :n] = np.where(leaf, idx, t.children_right[:n])
        value[i, :n] = t.value[:n, :, 0]
        depth = max(depth, t.max_depth)
    return {"feature": feature, "threshold": threshold, "left": left, "right": right,
            "value": value, "depth": np.array(depth)}


def predict_flat(arrays: dict[str, np.ndarray], X) -> np.ndarray:
    """Mean of all trees' leaf values for each row of X: (B, d) -> (B, k)."""
    X = np.asarray(X, dtype=np.float32).astype(float)  # scikit-learn compares in float32
    if X.ndim == 1:
        X = X[None]
    feature, threshold = arrays["feature"], arrays["threshold"]
    left, right = arrays["left"], arrays["right"]
    T = feature.shape[0]
    rows = np.arange(T)[:, None]
    node = np.zeros((T, len(X)), np.int64)
    cols = np.arange(len(X))[None, :]
    for _ in range(int(arrays["depth"])):
        go_left = X[cols, feature[rows, node]] <= threshold[rows, node]
        node = np.where(go_left, left[rows, node], right[rows, node])
    return arrays["value"][rows, node].mean(axis=0)
