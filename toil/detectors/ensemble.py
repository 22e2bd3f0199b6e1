"""Ensemble-disagreement anomaly detection: a third detector behind the MMD contract.

Each data set D (one local controller's standardized knot features, in plan order) gets an
ensemble of M regressors with randomized priors (Osband et al., 2018), all fit to a label every
plan has for free, the knot's progress along its plan s_i = i / (n - 1). Every member is linear
in one random Fourier feature map of the generator's own standardized features,

    phi(x)   = sqrt(2 / F) cos(x W / h + b),   W ~ N(0, 1) (d, F),  b ~ U(0, 2 pi) (F,)
    f_m(x)   = phi(x) . theta_m,   theta_m = argmin |Phi theta - s|^2 / noise + |theta - theta0_m|^2

with its own prior draw theta0_m ~ N(0, I) (F,). W, b and the prior draws are the same for every
plan (seeded by `random_state`), so the members' functions grow apart at the same rate, in every
direction of the feature space, for every plan: near the plan's knots the data pin them down,
away from them each member returns to its prior. Their disagreement is the members' standard
deviation, a sampled estimate of a Gaussian process's posterior standard deviation (RBF kernel,
length scale `bandwidth` in the features every detector sees), and it does not depend on the
labels (they cancel in theta_m - mean theta), so each plan keeps only the centred members:

    score(x, D) = std_m f_m(x) / m(D)
    m(D)        = the largest leave-one-out deviation on the plan's own knots: at knot i, of the
                  members fit to the other knots (calibrated on its own trajectory, as the k-NN
                  threshold is its widest leave-one-out gap; a plan always covers itself)
    threshold_  = margin (1: as far out as the plan's own widest gap)

(`relative=false`: the raw deviation, threshold margin x m(D)). A query is an anomaly for D when
score(x, D) > threshold_. `bandwidth` is a length scale, chosen like the MMD's (`auto`: by
validation rollouts over the domain's candidates; toil/algorithms/toil.py). The fit is closed
form (an n x n solve per plan), deterministic and float64; docs/neural.md says why the earlier
members (MLPs with per-plan input standardization) failed on a domain.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator

from toil import streams
from toil.errors import ConfigError


def _check(params: dict):
    if not isinstance(params.get("relative", True), bool):
        raise ConfigError("detector.relative", params["relative"], "expected true or false")
    for key in ("n_members", "n_features"):
        value = params[key]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ConfigError(f"detector.{key}", value, "expected an integer >= 1")
    if int(params["n_members"]) < 2:
        raise ConfigError("detector.n_members", params["n_members"], "expected an integer >= 2 (a disagreement)")
    for key in ("margin", "bandwidth", "noise"):
        try:
            value = float(params[key])
        except (TypeError, ValueError):
            value = float("nan")
        if not (np.isfinite(value) and value > 0):
            raise ConfigError(f"detector.{key}", params[key], "expected a positive number" +
                              (", 'auto' or 'median'" if key == "bandwidth" else ""))


def random_features(params: dict, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(W / h (d, F), b (F,), centred prior draws (F, M)): shared by every plan of one detector."""
    F, M = int(params["n_features"]), int(params["n_members"])
    rng = streams.rng(int(params["random_state"]), streams.Stream.ENSEMBLE_FEATURES, d, F, M)
    W = rng.normal(size=(d, F)) / float(params["bandwidth"])
    b = rng.uniform(0.0, 2.0 * np.pi, F)
    prior = rng.normal(size=(F, M))
    return W, b, prior - prior.mean(axis=1, keepdims=True)


def feature_map(Q: np.ndarray, W: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(2.0 / W.shape[1]) * np.cos(Q @ W + b)


def centred_members(params: dict, D: np.ndarray, W, b, prior) -> np.ndarray:
    """(F, M): theta_m - mean theta of data set D's members (the progress labels cancel):
    (I + Phi' Phi / noise)^-1 (theta0_m - mean theta0), by the n x n form of the inverse."""
    Phi = feature_map(D, W, b)  # (n, F)
    gram = Phi @ Phi.T + float(params["noise"]) * np.eye(len(D))
    return prior - Phi.T @ np.linalg.solve(gram, Phi @ prior)


def _spread(phi: np.ndarray, members: np.ndarray) -> np.ndarray:
    """The members' standard deviation at each row of phi (B, F): (B,)."""
    out = phi @ members  # (B, M), already centred over members
    return np.sqrt(np.mean(out * out, axis=1))


def leave_one_out_spread(params: dict, D: np.ndarray, W, b, prior) -> np.ndarray:
    """(n,): the disagreement at each knot of members fit to the plan's other knots (one knot:
    the prior's own spread there), as the k-NN threshold is a leave-one-out distance."""
    D = np.asarray(D, dtype=float)
    if len(D) == 1:
        return _spread(feature_map(D, W, b), prior)
    Phi = feature_map(D, W, b)
    out = np.empty(len(D))
    for i in range(len(D)):
        rest = np.delete(Phi, i, axis=0)
        gram = rest @ rest.T + float(params["noise"]) * np.eye(len(rest))
        members = prior - rest.T @ np.linalg.solve(gram, rest @ prior)
        out[i] = _spread(Phi[i:i + 1], members)[0]
    return out


def _calibrate(D, W, b, prior, params) -> tuple[float, float]:
    """(score scale, threshold): m, the largest leave-one-out disagreement on the plan's own
    knots. Relative scores (the default) are disagreement / m with threshold `margin`; absolute
    ones are the disagreement itself, threshold margin x m."""
    m = max(float(leave_one_out_spread(params, D, W, b, prior).max()), 1e-12)
    margin = float(params["margin"])
    return (m, margin) if params.get("relative", True) else (1.0, margin * m)


class EnsembleDisagreement(BaseEstimator):
    """Anomaly detector for one data set, scikit-learn style: `fit(D)` returns self."""

    kind = "ensemble"

    def __init__(self, n_members: int = 16, n_features: int = 128, bandwidth: float = 1.0, noise: float = 1e-3,
                 margin: float = 1.0, relative: bool = True, random_state: int = 0):
        self.n_members = n_members
        self.n_features = n_features
        self.bandwidth = bandwidth
        self.noise = noise
        self.margin = margin
        self.relative = relative
        self.random_state = random_state

    def fit(self, D, y=None):
        params = self.get_params()
        _check(params)
        D = np.asarray(D, dtype=float)
        if D.ndim != 2 or len(D) == 0:
            raise ValueError(f"EnsembleDisagreement.fit expects a non-empty 2-D array, got shape {D.shape}")
        self.W_, self.b_, prior = random_features(params, D.shape[1])
        self.members_ = centred_members(params, D, self.W_, self.b_, prior)
        self.scale_, self.threshold_ = _calibrate(D, self.W_, self.b_, prior, params)
        return self

    def score(self, Q) -> np.ndarray:
        Q = np.asarray(Q, dtype=float)
        Q = Q[None] if Q.ndim == 1 else Q
        return _spread(feature_map(Q, self.W_, self.b_), self.members_) / self.scale_

    def is_anomaly(self, Q) -> np.ndarray:
        return self.score(Q) > self.threshold_

    def stack(self, datasets: list[np.ndarray]) -> "StackedEnsemble":
        return StackedEnsemble(datasets, self.get_params())


class StackedEnsemble:
    """The disagreement of queries against K data sets' ensembles at once: (B, K).

    The feature map is shared, so a query's features are computed once for every plan; each
    plan's centred members, divided by its score scale, are one (F, M) slice of `members`
    (K, F, M): scoring against all controllers is two matmuls.
    """

    kind = "ensemble"

    def __init__(self, datasets: list[np.ndarray], params: dict):
        _check(params)
        self.params = dict(params)
        datasets = [np.asarray(D, dtype=float) for D in datasets]
        self.sizes = np.array([len(D) for D in datasets], dtype=np.int64)
        d = datasets[0].shape[1]
        n_max = int(self.sizes.max())
        self.data_np = np.zeros((len(datasets), n_max, d))
        for k, D in enumerate(datasets):
            self.data_np[k, :len(D)] = D
        self.W, self.b, prior = random_features(params, d)
        raw = [centred_members(params, D, self.W, self.b, prior) for D in datasets]
        scale, thresholds = zip(*[_calibrate(D, self.W, self.b, prior, params) for D in datasets])
        self.scales, self.thresholds = np.array(scale), np.array(thresholds)
        self.members = np.ascontiguousarray(np.stack(raw) / self.scales[:, None, None])  # scores in calibrated units

    @property
    def n_sets(self) -> int:
        return len(self.thresholds)

    def score(self, Q) -> np.ndarray:
        """(B, d) queries -> (B, K) members' standard deviation (calibrated units)."""
        Q = np.asarray(Q, dtype=float)
        Q = Q[None] if Q.ndim == 1 else Q
        out = np.einsum("bf,kfm->bkm", feature_map(Q, self.W, self.b), self.members)
        return np.sqrt(np.mean(out * out, axis=2))

    def member_arrays(self, k: int) -> dict[str, np.ndarray]:
        """Set k's centred members in calibrated units (saved beside the controller, for readers
        of the file; loading refits them: the closed-form fit is cheap and deterministic)."""
        return {"members": self.members[k]}

    def kernel_terms(self) -> tuple[float, np.ndarray]:
        return 0.0, np.zeros(self.n_sets)
