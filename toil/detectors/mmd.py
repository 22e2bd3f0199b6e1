"""Gaussian-kernel MMD anomaly detection (paper section 3.2, Eqn. 1), in torch.

    MMD(x, D) = ( k(x, x) - 2/n sum_{x' in D} k(x, x') + 1/n^2 sum_{x', x'' in D} k(x', x'') )^(1/2)
    k(a, b) = exp(-||a - b||^2 / (2 h^2))

The last term depends only on D, so it is computed once in `fit` and cached (the
paper's O(HK) selection). A query is an anomaly for D when MMD(x, D) > max_{x in D} MMD(x, D).

`StackedMMD` holds K data sets at once (padded, with per-point weights), so scoring a
query against every local controller is one vectorized op with no Python loop.
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.base import BaseEstimator

from toil.errors import ConfigError
from toil.streams import FixedStream, fixed_rng

_DTYPE = torch.float64


def _tensor(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=_DTYPE)


def _check_bandwidth(bandwidth) -> float:
    try:
        h = float(bandwidth)
    except (TypeError, ValueError):
        raise ConfigError("detector.bandwidth", bandwidth, "expected a positive number, 'auto' or 'median'")
    if not (np.isfinite(h) and h > 0):
        raise ConfigError("detector.bandwidth", bandwidth, "expected a positive number, 'auto' or 'median'")
    return h


def median_heuristic(X: np.ndarray, max_points: int = 2000, rng: np.random.Generator | None = None) -> float:
    """The median of pairwise Euclidean distances (the classic kernel-bandwidth rule)."""
    X = np.asarray(X, dtype=float)
    if len(X) > max_points:
        X = X[(rng or fixed_rng(FixedStream.MEDIAN_SUBSAMPLE)).choice(len(X), max_points, replace=False)]
    diff = X[:, None, :] - X[None, :, :]
    d = np.sqrt(np.sum(diff ** 2, axis=-1))[np.triu_indices(len(X), k=1)]
    d = d[d > 0]
    return float(np.median(d)) if len(d) else 1.0


class GaussianMMD(BaseEstimator):
    """Anomaly detector for one data set, scikit-learn style: `fit(D)` returns self.

    `stack(datasets)` gives the same test for K data sets at once (`StackedMMD`), which is
    what a `TrajectoryGenerator` selects with.
    """

    kind = "mmd"  # the compiled selection kernel's name for this score

    def __init__(self, bandwidth: float = 0.1):
        self.bandwidth = bandwidth

    def stack(self, datasets: list[np.ndarray]) -> "StackedMMD":
        return StackedMMD(datasets, self.bandwidth)

    def fit(self, D, y=None):
        h = _check_bandwidth(self.bandwidth)
        D = _tensor(D)
        if D.ndim != 2 or len(D) == 0:
            raise ValueError(f"GaussianMMD.fit expects a non-empty 2-D array, got shape {tuple(D.shape)}")
        self.data_ = D
        self.gamma_ = 1.0 / (2.0 * h * h)
        self.gram_term_ = float(torch.exp(-self.gamma_ * _squared_distances(D, D)).mean())
        self.threshold_ = float(self.score(D).max())
        return self

    def score(self, Q) -> np.ndarray:
        """MMD(q, D) (Eqn. 1, not squared) for each row q of Q."""
        Q = _tensor(Q)
        if Q.ndim == 1:
            Q = Q[None]
        k = torch.exp(-self.gamma_ * _squared_distances(Q, self.data_))
        mmd2 = 1.0 - 2.0 * k.mean(dim=1) + self.gram_term_
        return torch.sqrt(torch.clamp(mmd2, min=0.0)).numpy()

    def is_anomaly(self, Q) -> np.ndarray:
        return self.score(Q) > self.threshold_


def _squared_distances(Q: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    # exact differences rather than the |q|^2 - 2 q.d + |d|^2 expansion, which cancels badly
    # for the tiny distances that decide coverage
    return ((Q[:, None, :] - D[None, :, :]) ** 2).sum(-1)


class StackedMMD:
    """MMD of queries against K data sets at once, with cached Gram terms and thresholds.

    Data sets may have different sizes; they are padded and weighted (1/n_k, 0 on padding).
    """

    kind = "mmd"

    def __init__(self, datasets: list[np.ndarray], bandwidth: float):
        self.bandwidth = _check_bandwidth(bandwidth)
        self.gamma = 1.0 / (2.0 * self.bandwidth ** 2)
        K = len(datasets)
        d = datasets[0].shape[1]
        n_max = max(len(D) for D in datasets)
        data = np.zeros((K, n_max, d))
        weights = np.zeros((K, n_max))
        self.sizes = np.array([len(D) for D in datasets], dtype=np.int64)
        for k, D in enumerate(datasets):
            data[k, :len(D)] = D
            weights[k, :len(D)] = 1.0 / len(D)
        self.data_np = data  # the same arrays in numpy, for the compiled selection kernel
        self.data = _tensor(data)
        self.weights = _tensor(weights)
        self.data_flat = self.data.reshape(K * n_max, d)
        gram_terms, thresholds = [], []
        for D in datasets:  # once per controller at build time, not on the hot path
            det = GaussianMMD(self.bandwidth).fit(D)
            gram_terms.append(det.gram_term_)
            thresholds.append(det.threshold_)
        self.gram_terms = _tensor(gram_terms)
        self.thresholds = np.asarray(thresholds)
        self.thresholds_t = _tensor(thresholds)

    @property
    def n_sets(self) -> int:
        return len(self.thresholds)

    def score_tensor(self, Q: torch.Tensor) -> torch.Tensor:
        """(B, d) queries -> (B, K) MMD scores, one vectorized op over all controllers."""
        K, n_max, _ = self.data.shape
        d2 = ((Q[:, None, :] - self.data_flat[None, :, :]) ** 2).sum(-1).reshape(len(Q), K, n_max)
        mean_k = (torch.exp(-self.gamma * d2) * self.weights).sum(-1)
        return torch.sqrt(torch.clamp(1.0 - 2.0 * mean_k + self.gram_terms, min=0.0))

    def score(self, Q) -> np.ndarray:
        Q = _tensor(Q)
        return self.score_tensor(Q[None] if Q.ndim == 1 else Q).numpy()

    def kernel_terms(self) -> tuple[float, np.ndarray]:
        """(gamma, cached Gram term per set): what the compiled kernel needs beyond the data."""
        return self.gamma, self.gram_terms.numpy()
