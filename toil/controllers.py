"""Local controllers and the set a generator selects from (paper section 3.1).

A `LocalController` is one oracle trajectory turned into a policy: the data it covers
(standardized features of its knots, for the anomaly test), an optional learned feed-forward
regressor (x, condition) -> (u, dt), and optional TVLQR feedback gains.
`build_local_controller` is the paper's LearnLocalTrajGenerator. A `ControllerSet` holds the
controllers of one generator with what they share: the domain, the feature scaler, the learner
spec, the feedback parameters and the detector stacked over all of their knot features.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from sklearn.base import clone

from toil.detectors.mmd import GaussianMMD
from toil.errors import ConfigError
from toil.learners.tvlqr import tvlqr_gains
from toil.streams import FixedStream, fixed_rng
from toil.types import Trajectory

FIT_ON = ("knots", "tube", "sobolev", "sobolev_feedforward")


@dataclass
class ControllerSpec:
    """How each local controller is built (the `learner=` config group).

    `fit_on="knots"`: the regressor (if any) is fit to the trajectory's own knots and is the
    feed-forward term; with `feedback` the TVLQR correction is added online.
    `fit_on="tube"`: the regressor is fit to TVLQR-labelled states perturbed around every knot
    (`tube_samples` per knot, state noise `tube_scale` x the trajectory's own spread per
    state column, condition noise `tube_condition_scale` x |condition|) and is then the whole
    controller: the gains teach it, they are not applied again online.
    `fit_on="sobolev"`: the regressor (an MLP ensemble) is fit at the knots to [u, dt] and to
    its Jacobian -K_j, the TVLQR law's (`toil.learners.mlp.sobolev_targets`), and is then the
    whole controller, as with the tube. `fit_on="sobolev_feedforward"`: the same fit with a zero
    Jacobian target (a feed-forward that is flat across the plan, so it does not fight the
    TVLQR correction, which is added online as with `knots`).
    """

    name: str = "tvlqr"
    regressor: object | None = None  # an unfitted estimator prototype (cloned per controller)
    feedback: bool = True
    fit_on: str = "knots"
    tube_samples: int = 10
    tube_scale: float = 0.05
    tube_condition_scale: float = 0.05

    def __post_init__(self):
        if self.fit_on not in FIT_ON:
            raise ConfigError("learner.fit_on", self.fit_on, f"expected one of {', '.join(FIT_ON)}")
        if self.fit_on != "knots" and (self.regressor is None or not self.feedback):
            raise ConfigError("learner.fit_on", self.fit_on, f"{self.fit_on} needs a regressor and feedback: true "
                              "(the TVLQR law labels it)")


class FeatureScaler:
    """Standardization with statistics of all training data (never per controller).

    `condition_weight` w (`detector.condition_weight`, default 1: the paper's kernel) multiplies
    the last `n_condition` standardized columns (the condition: dynamics parameter or
    observation) by w, i.e. their scale is divided by w. In a Gaussian kernel that is a separate
    bandwidth h / w for the condition group; with 55-D states and a 3-D condition, w > 1 lets the
    condition decide which plan is nearest. It lives in `scale_`, so the compiled path and saved
    generators need nothing else. A list gives one weight per condition column (a domain whose
    feedback covers some parameters well can let the others decide, `SelectionDefaults`).
    """

    def __init__(self, condition_weight: float = 1.0, n_condition: int = 0):
        expected = "expected a positive number or a list of positive numbers, one per condition column"
        try:
            w = np.asarray(list(condition_weight) if np.ndim(condition_weight) else condition_weight, dtype=float)
        except (TypeError, ValueError):
            w = np.array(float("nan"))
        if any(isinstance(v, (bool, np.bool_)) for v in np.ravel(np.asarray(condition_weight, dtype=object))):
            w = np.array(float("nan"))  # a bool is never a weight (true would read as 1)
        if w.ndim > 1 or w.size == 0 or not (np.all(np.isfinite(w)) and np.all(w > 0)):
            raise ConfigError("detector.condition_weight", condition_weight, expected)
        if w.ndim == 1 and n_condition and len(w) != int(n_condition):
            raise ConfigError("detector.condition_weight", [float(v) for v in w], f"{expected} ({int(n_condition)} here)")
        self.condition_weight = float(w) if w.ndim == 0 else tuple(float(v) for v in w)
        self.n_condition = int(n_condition)

    def fit(self, X):
        X = np.asarray(X, dtype=float)
        self.mean_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.scale_ = np.where(scale > 1e-12, scale, 1.0)  # a constant column stays as it is
        if self.n_condition and self.condition_weight != 1.0:
            self.scale_[-self.n_condition:] /= np.asarray(self.condition_weight, dtype=float)
        return self

    def transform(self, X):
        return (np.asarray(X, dtype=float) - self.mean_) / self.scale_


@dataclass
class LocalController:
    trajectory: Trajectory
    features: np.ndarray  # standardized knot features (N+1, d)
    gains: np.ndarray | None = None  # (N, du+1, dx+n_fb), applied online
    regressor: object | None = None  # fitted; predict(features) -> [u..., dt]
    feedback_params: tuple[int, ...] = ()
    origin: dict = field(default_factory=dict)  # why it was made (initial / coverage, which task)

    def __post_init__(self):
        if self.gains is not None and not np.any(self.gains):
            # an all-zero law (a domain's own law at zero gain) is no feedback: skip it per step
            self.gains, self.feedback_params = None, ()

    def control(self, domain, state, condition, knot: int, feature_row: np.ndarray, feed_forward=None):
        """(control, duration) at `state`, around knot `knot` (the nearest one).

        With feedback on the observed parameters, `condition - trajectory.condition` is the
        parameter deviation (observable setting: the condition is those parameters).
        `feed_forward`: the regressor's output at `feature_row` when the caller has it already
        (the compiled row kernels).
        """
        traj = self.trajectory
        j = min(knot, traj.horizon - 1)
        if feed_forward is not None:
            w = np.asarray(feed_forward, float)
        elif self.regressor is not None:
            w = np.asarray(self.regressor.predict(feature_row[None]), float).reshape(-1)
        else:
            w = np.concatenate([traj.controls[j], traj.durations[j:j + 1]])
        if self.gains is not None:
            w = w - self.gains[j] @ self._deviation(domain, state, condition, j)
        u, dt = domain.clip_control(w[:-1], w[-1], traj.durations[j])
        return u, dt

    def _deviation(self, domain, state, condition, j):
        dz = domain.state_difference(state, self.trajectory.states[j])
        if self.feedback_params:
            dz = np.concatenate([dz, np.asarray(condition, float) - self.trajectory.condition])
        return dz


def build_local_controller(domain, trajectory: Trajectory, scaler: FeatureScaler,
                           spec: ControllerSpec, feedback_params=(), origin=None) -> LocalController:
    """LearnLocalTrajGenerator: fit one controller to one oracle trajectory."""
    feats = scaler.transform(domain.features(trajectory.states, trajectory.condition))
    gains = tvlqr_gains(domain, trajectory, feedback_params) if spec.feedback else None
    regressor = None
    if spec.regressor is not None:
        if spec.fit_on == "tube":
            X, Y = tvlqr_tube(domain, trajectory, scaler, gains, feedback_params, spec)
        else:
            X, Y = feats[:-1], np.column_stack([trajectory.controls, trajectory.durations])
        fit_kw = {}
        if spec.fit_on.startswith("sobolev"):  # the TVLQR law's Jacobian at every knot (or zero), too
            from toil.learners.mlp import sobolev_targets
            law = gains if spec.fit_on == "sobolev" else np.zeros_like(gains)
            fit_kw = sobolev_targets(domain, trajectory, scaler, law, feedback_params)
        regressor = clone(spec.regressor).fit(X, Y, **fit_kw)
    online_gains = None if spec.fit_on in ("tube", "sobolev") else gains
    return LocalController(trajectory=trajectory, features=feats, gains=online_gains, regressor=regressor,
                           feedback_params=tuple(feedback_params) if online_gains is not None else (),
                           origin=dict(origin or {}))


def tvlqr_tube(domain, trajectory: Trajectory, scaler: FeatureScaler, gains, feedback_params,
               spec: ControllerSpec, rng: np.random.Generator | None = None):
    """(features, [u, dt]) of the TVLQR law at the knots and at states perturbed around them.

    Perturbations are fixed by `rng` (default: `FixedStream.TUBE`), so a controller is reproducible.
    """
    rng = rng or fixed_rng(FixedStream.TUBE)
    traj = trajectory
    condition = np.asarray(traj.condition, float)
    state_scale = spec.tube_scale * np.maximum(traj.states.std(axis=0), 1e-3)
    cond_scale = spec.tube_condition_scale * np.maximum(np.abs(condition), 1e-3)
    rows, labels = [], []
    for j in range(traj.horizon):
        nominal = np.concatenate([traj.controls[j], traj.durations[j:j + 1]])
        for s in range(spec.tube_samples + 1):  # sample 0 is the knot itself
            x = traj.states[j] + (0 if s == 0 else rng.normal(0.0, state_scale))
            c = condition + (0 if s == 0 or not len(feedback_params) else rng.normal(0.0, cond_scale))
            dz = domain.state_difference(x, traj.states[j])
            if len(feedback_params):
                dz = np.concatenate([dz, c - condition])
            rows.append(scaler.transform(domain.features(x[None], c))[0])
            labels.append(nominal - gains[j] @ dz)
    return np.array(rows), np.array(labels)




class ControllerSet:
    """The local controllers of one generator and what they share.

    `detector` is an unfitted prototype (default `GaussianMMD(bandwidth)`); `bandwidth`, when
    given, sets the prototype's bandwidth. `selector` is the detector stacked over every
    controller's knot features (built on first use after a change); `version` counts changes,
    so whatever is built from the set (a compiled policy path) knows when it is stale.
    """

    def __init__(self, domain, scaler: FeatureScaler, spec: ControllerSpec, feedback_params=(), detector=None,
                 bandwidth: float | None = None, controllers=()):
        self.domain, self.scaler, self.spec = domain, scaler, spec
        self.feedback_params = tuple(feedback_params)
        detector = GaussianMMD(bandwidth if bandwidth is not None else 0.1) if detector is None else clone(detector)
        if bandwidth is not None and "bandwidth" in detector.get_params():
            detector.set_params(bandwidth=float(bandwidth))
        self.detector = detector
        self.controllers: list[LocalController] = list(controllers)
        self.version = 0
        self._selector = None

    def add(self, controller: LocalController):
        self.controllers.append(controller)
        self._selector = None
        self.version += 1

    def __len__(self):
        return len(self.controllers)

    def copy(self, bandwidth: float | None = None) -> "ControllerSet":
        """The same controllers, with the detector's bandwidth set to `bandwidth` if given."""
        return ControllerSet(self.domain, self.scaler, self.spec, self.feedback_params, self.detector, bandwidth,
                             self.controllers)

    @property
    def selector(self):
        """The detector stacked over every controller's features (StackedMMD for the default)."""
        if self._selector is None:
            self._selector = self.detector.stack([c.features for c in self.controllers])
        return self._selector

    @property
    def tunes_bandwidth(self) -> bool:
        """Whether the detector has a kernel bandwidth to choose (the MMD family)."""
        return "bandwidth" in self.detector.get_params()

    @property
    def bandwidth(self) -> float:
        """The detector's length scale: the MMD bandwidth, or (k-NN) the median coverage radius."""
        if self.tunes_bandwidth:
            return float(self.detector.bandwidth)
        return float(np.median(self.selector.thresholds)) if self.controllers else 0.0

    def feature_row(self, state, condition) -> np.ndarray:
        """The standardized feature row of one (state, condition): the domain's features, scaled."""
        return self.scaler.transform(self.domain.features(np.asarray(state)[None], condition))[0]


def controller_spec(device: str = "cpu", regressor=None, **fields) -> ControllerSpec:
    """The `learner=mlp` node: a ControllerSpec whose MLP ensembles fit on `device`
    (`learner.device=cuda` where torch sees a GPU; elsewhere a ConfigError, exit 2)."""
    import torch

    from toil.learners.mlp import torch_device

    torch_device(torch, device)
    if regressor is not None and "device" in regressor.get_params():
        regressor.set_params(device=str(device))
    return ControllerSpec(regressor=regressor, **fields)
