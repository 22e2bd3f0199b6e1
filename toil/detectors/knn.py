"""k-nearest-neighbour distance anomaly detection: a second detector behind the MMD contract.

    score(x, D) = distance from x to its k-th nearest point of D
    threshold_  = max over x in D of the k-th nearest distance from x to D without x
                  (leave-one-out: the widest gap a point of D itself has to its neighbours)

A query is an anomaly for D when score(x, D) > threshold_. With k = 1 this covers a tube
around a trajectory's knots as wide as its largest knot spacing, and the least-score
controller is the one with the nearest knot: MMD at a small bandwidth without the
exponentials, and with no bandwidth to choose.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator

from toil.errors import ConfigError


def _check_n_neighbors(n_neighbors) -> int:
    if isinstance(n_neighbors, bool) or not isinstance(n_neighbors, (int, np.integer)) or n_neighbors < 1:
        raise ConfigError("detector.n_neighbors", n_neighbors, "expected an integer >= 1")
    return int(n_neighbors)


def _squared_distances(Q: np.ndarray, D: np.ndarray) -> np.ndarray:
    # exact differences, as the MMD does: the expansion cancels badly for tiny distances
    return ((Q[:, None, :] - D[None, :, :]) ** 2).sum(-1)


def _kth_smallest(d2: np.ndarray, k: int) -> np.ndarray:
    """k-th smallest (1-based) along the last axis."""
    return np.partition(d2, k - 1, axis=-1)[..., k - 1]


class KNNDistance(BaseEstimator):
    """Anomaly detector for one data set, scikit-learn style: `fit(D)` returns self."""

    kind = "knn"

    def __init__(self, n_neighbors: int = 1):
        self.n_neighbors = n_neighbors

    def fit(self, D, y=None):
        k = _check_n_neighbors(self.n_neighbors)
        D = np.asarray(D, dtype=float)
        if D.ndim != 2 or len(D) == 0:
            raise ValueError(f"KNNDistance.fit expects a non-empty 2-D array, got shape {D.shape}")
        self.data_ = D
        self.threshold_ = leave_one_out_threshold(D, k)
        return self

    def score(self, Q) -> np.ndarray:
        """Distance from each row of Q to its k-th nearest point of D (k capped at len(D))."""
        Q = np.asarray(Q, dtype=float)
        Q = Q[None] if Q.ndim == 1 else Q
        k = min(_check_n_neighbors(self.n_neighbors), len(self.data_))
        return np.sqrt(_kth_smallest(_squared_distances(Q, self.data_), k))

    def is_anomaly(self, Q) -> np.ndarray:
        return self.score(Q) > self.threshold_

    def stack(self, datasets: list[np.ndarray]) -> "StackedKNN":
        return StackedKNN(datasets, self.n_neighbors)


def leave_one_out_threshold(D: np.ndarray, k: int) -> float:
    """max_i of the k-th nearest distance from D[i] to the other points (0 for one point)."""
    if len(D) < 2:
        return 0.0
    d2 = _squared_distances(D, D)
    np.fill_diagonal(d2, np.inf)  # leave the point itself out
    return float(np.sqrt(_kth_smallest(d2, min(k, len(D) - 1)).max()))


class StackedKNN:
    """k-NN distance of queries against K data sets at once (padded to the largest set)."""

    kind = "knn"

    def __init__(self, datasets: list[np.ndarray], n_neighbors: int = 1):
        self.n_neighbors = _check_n_neighbors(n_neighbors)
        K, d = len(datasets), datasets[0].shape[1]
        n_max = max(len(D) for D in datasets)
        self.data_np = np.zeros((K, n_max, d))
        self.sizes = np.array([len(D) for D in datasets], dtype=np.int64)
        for k, D in enumerate(datasets):
            self.data_np[k, :len(D)] = D
        self._pad = np.where(np.arange(n_max)[None, :] < self.sizes[:, None], 0.0, np.inf)
        self._k = np.minimum(self.n_neighbors, self.sizes)  # per set, capped at its size
        self.thresholds = np.array([leave_one_out_threshold(np.asarray(D, float), self.n_neighbors)
                                    for D in datasets])

    @property
    def n_sets(self) -> int:
        return len(self.thresholds)

    def score(self, Q) -> np.ndarray:
        """(B, d) queries -> (B, K) k-th nearest distances, one vectorized op over all sets."""
        Q = np.asarray(Q, dtype=float)
        Q = Q[None] if Q.ndim == 1 else Q
        d2 = ((Q[:, None, None, :] - self.data_np[None]) ** 2).sum(-1) + self._pad  # (B, K, n)
        ordered = np.sort(d2, axis=-1)
        return np.sqrt(np.take_along_axis(ordered, (self._k - 1)[None, :, None], axis=-1)[..., 0])

    def kernel_terms(self) -> tuple[float, np.ndarray]:
        return float(self.n_neighbors), np.zeros(self.n_sets)
