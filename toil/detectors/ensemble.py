"""Ensemble-disagreement anomaly detection: a third detector behind the MMD contract.

Each data set D (one local controller's standardized knot features, in plan order) gets
its own small MLP ensemble (`toil.learners.mlp.MLPEnsemble`), fit to a label every plan
has for free: the knot's progress along its plan, s_i = i / (n - 1). Where the knots pin
the members down they agree; away from the plan each member extrapolates its own way.

    score(x, D) = standard deviation of the members' predictions of s at x, over m(D)
    m(D)        = the largest such deviation on the plan's own knots and segment midpoints
                  (calibrated on its own trajectory: the midpoint of each pair of
                  consecutive knots is on the plan but was not fit, a leave-out point;
                  with the knots, a plan always covers itself)
    threshold_  = margin (1: as spread out as anywhere on its own plan)

so a score says how far outside its own plan's spread a query lies, comparable from plan to
plan (`relative=false`: the raw deviation, threshold margin x m(D)).

A query is an anomaly for D when score(x, D) > threshold_. The detector fits its own
ensemble, whatever the learner (`learner=tvlqr`, `rf` or `mlp`), so the learner's fit is
not bent to serve coverage. Fitting is deterministic (seeded, float64, CPU); a fitted
ensemble is kept in a process-wide cache keyed by its parameters and data, so the coverage
loop, which re-stacks every controller when it adds one, fits each data set once, and a
saved generator stores the fitted arrays (toil/persistence.py) instead of refitting them.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
from sklearn.base import BaseEstimator

from toil.errors import ConfigError

_CACHE: dict[str, dict[str, np.ndarray]] = {}
_CACHE_LIMIT = 4096


def _check(params: dict):
    if not isinstance(params.get("relative", True), bool):
        raise ConfigError("detector.relative", params["relative"], "expected true or false")
    for key in ("n_members", "hidden", "depth", "max_iter"):
        value = params[key]
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ConfigError(f"detector.{key}", value, "expected an integer >= 1")
    if int(params["n_members"]) < 2:
        raise ConfigError("detector.n_members", params["n_members"], "expected an integer >= 2 (a disagreement)")
    for key in ("margin", "learning_rate"):
        try:
            value = float(params[key])
        except (TypeError, ValueError):
            value = float("nan")
        if not (np.isfinite(value) and value > 0):
            raise ConfigError(f"detector.{key}", params[key], "expected a positive number")


_FIT_KEYS = ("n_members", "hidden", "depth", "max_iter", "learning_rate", "random_state")


def _key(params: dict, D: np.ndarray) -> str:
    fit = {k: params[k] for k in _FIT_KEYS}  # what the fit depends on (not margin / relative)
    h = hashlib.sha256(json.dumps(fit, sort_keys=True, default=str).encode())
    h.update(str(D.shape).encode())
    h.update(np.ascontiguousarray(D, dtype=float).tobytes())
    return h.hexdigest()


def _ensemble(params: dict):
    from toil.learners.mlp import MLPEnsemble

    return MLPEnsemble(n_members=int(params["n_members"]), hidden=int(params["hidden"]), depth=int(params["depth"]),
                       activation="tanh", max_iter=int(params["max_iter"]),
                       learning_rate=float(params["learning_rate"]), random_state=int(params["random_state"]),
                       ignore_constant=False)  # a plan's constant condition column: members disagree off it


def fit_members(params: dict, D: np.ndarray):
    """The fitted ensemble for data set D (cached; the same arrays for the same inputs)."""
    D = np.asarray(D, dtype=float)
    key = _key(params, D)
    model = _ensemble(params)
    if key in _CACHE:
        return model.set_arrays(_CACHE[key], 1)
    progress = np.linspace(0.0, 1.0, len(D)) if len(D) > 1 else np.zeros(1)
    model.fit(D, progress)
    if len(_CACHE) >= _CACHE_LIMIT:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = model.to_arrays()
    return model


def remember(params: dict, D: np.ndarray, arrays: dict[str, np.ndarray]):
    """Put a saved generator's fitted arrays for data set D in the cache (no refit on load)."""
    _CACHE[_key(params, np.asarray(D, dtype=float))] = {k: np.asarray(v, float) for k, v in arrays.items()}


def calibration_points(D: np.ndarray) -> np.ndarray:
    """The plan's own points: its knots and the midpoint of each pair of consecutive knots
    (on the plan, but not fit: leave-out points)."""
    D = np.asarray(D, dtype=float)
    return np.vstack([D, 0.5 * (D[1:] + D[:-1])]) if len(D) > 1 else D


def _disagreement(model, Q) -> np.ndarray:
    return model.predict_members(Q)[..., 0].std(axis=0)


def _calibrate(model, D, params) -> tuple[float, float]:
    """(score scale, threshold): the largest disagreement on the plan's own points, m. Relative
    scores are disagreement / m with threshold `margin` (plans compare by how far outside their
    own spread a query is); absolute ones are the disagreement itself, threshold margin x m."""
    m = max(float(_disagreement(model, calibration_points(D)).max()), 1e-12)
    margin = float(params["margin"])
    return (m, margin) if params.get("relative", True) else (1.0, margin * m)


class EnsembleDisagreement(BaseEstimator):
    """Anomaly detector for one data set, scikit-learn style: `fit(D)` returns self."""

    kind = "ensemble"

    def __init__(self, n_members: int = 5, hidden: int = 16, depth: int = 2, max_iter: int = 300,
                 learning_rate: float = 0.01, margin: float = 1.0, relative: bool = True, random_state: int = 0):
        self.n_members = n_members
        self.hidden = hidden
        self.depth = depth
        self.max_iter = max_iter
        self.learning_rate = learning_rate
        self.margin = margin
        self.relative = relative
        self.random_state = random_state

    def fit(self, D, y=None):
        params = self.get_params()
        _check(params)
        D = np.asarray(D, dtype=float)
        if D.ndim != 2 or len(D) == 0:
            raise ValueError(f"EnsembleDisagreement.fit expects a non-empty 2-D array, got shape {D.shape}")
        self.model_ = fit_members(params, D)
        self.scale_, self.threshold_ = _calibrate(self.model_, D, params)
        return self

    def score(self, Q) -> np.ndarray:
        Q = np.asarray(Q, dtype=float)
        return _disagreement(self.model_, Q[None] if Q.ndim == 1 else Q) / self.scale_

    def is_anomaly(self, Q) -> np.ndarray:
        return self.score(Q) > self.threshold_

    def stack(self, datasets: list[np.ndarray]) -> "StackedEnsemble":
        return StackedEnsemble(datasets, self.get_params())


class StackedEnsemble:
    """The disagreement of queries against K data sets' ensembles at once: (B, K).

    Every set's members are stacked (K, M, in, out) and evaluated with one batched matmul
    per layer, so scoring against all controllers has no Python loop over them.
    """

    kind = "ensemble"

    def __init__(self, datasets: list[np.ndarray], params: dict):
        _check(params)
        self.params = dict(params)
        self.models = [fit_members(params, D) for D in datasets]
        self.sizes = np.array([len(D) for D in datasets], dtype=np.int64)
        d = datasets[0].shape[1]
        n_max = int(self.sizes.max())
        self.data_np = np.zeros((len(datasets), n_max, d))
        for k, D in enumerate(datasets):
            self.data_np[k, :len(D)] = D
        scale, thresholds = zip(*[_calibrate(m, D, params) for m, D in zip(self.models, datasets)])
        self.scales, self.thresholds = np.array(scale), np.array(thresholds)
        self._stack()

    def _stack(self):
        ms = self.models
        self._W = [np.stack([m.weights_[i] for m in ms]) for i in range(len(ms[0].weights_))]  # (K, M, in, out)
        self._b = [np.stack([m.biases_[i] for m in ms])[:, :, None, :] for i in range(len(ms[0].biases_))]
        self._x_mean = np.stack([m.x_mean_ for m in ms])[:, None, None, :]  # (K, 1, 1, d)
        self._x_scale = np.stack([m.x_scale_ for m in ms])[:, None, None, :]
        self._y_scale = np.stack([m.y_scale_[0] for m in ms]) / self.scales  # (K,): scores in calibrated units

    @property
    def n_sets(self) -> int:
        return len(self.thresholds)

    def score(self, Q) -> np.ndarray:
        """(B, d) queries -> (B, K) members' standard deviation, one batched op per layer."""
        Q = np.asarray(Q, dtype=float)
        Q = Q[None] if Q.ndim == 1 else Q
        h = (Q[None, None] - self._x_mean) / self._x_scale  # (K, 1, B, d)
        for W, b in zip(self._W[:-1], self._b[:-1]):
            h = np.tanh(np.matmul(h, W) + b)  # (K, M, B, hidden)
        out = (np.matmul(h, self._W[-1]) + self._b[-1])[..., 0]  # (K, M, B), standardized units
        return (out.std(axis=1) * self._y_scale[:, None]).T

    def member_arrays(self, k: int) -> dict[str, np.ndarray]:
        """Set k's fitted ensemble as plain arrays (what a saved generator stores)."""
        return self.models[k].to_arrays()

    def kernel_terms(self) -> tuple[float, np.ndarray]:
        return 0.0, np.zeros(self.n_sets)
