"""Local controllers and the trajectory generator Pi (paper sections 3.1, 3.4).

A `LocalController` is one oracle trajectory turned into a policy: the data it covers
(standardized features of its knots, for the MMD test), an optional learned
feed-forward regressor (x, condition) -> (u, dt), and optional TVLQR feedback gains.
The `TrajectoryGenerator` picks, at each step, the covering controller with the least
MMD (Algorithm 2) and applies its control; when none covers, it falls back to the
least-MMD controller and says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from sklearn.base import clone

from toil.detectors.mmd import StackedMMD
from toil.learners.tvlqr import tvlqr_gains
from toil.types import Trajectory



@dataclass
class ControllerSpec:
    """How each local controller is built (the `learner=` config group)."""

    name: str = "tvlqr"
    regressor: object | None = None  # an unfitted estimator prototype (cloned per controller)
    feedback: bool = True


class FeatureScaler:
    """Standardization with statistics of all training data (never per controller)."""

    def fit(self, X):
        X = np.asarray(X, dtype=float)
        self.mean_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.scale_ = np.where(scale > 1e-12, scale, 1.0)  # a constant column stays as it is
        return self

    def transform(self, X):
        return (np.asarray(X, dtype=float) - self.mean_) / self.scale_


@dataclass
class LocalController:
    trajectory: Trajectory
    features: np.ndarray  # standardized knot features (N+1, d)
    gains: np.ndarray | None = None  # (N, du+1, dx+n_fb)
    regressor: object | None = None  # fitted; predict(features) -> [u..., dt]
    feedback_params: tuple[int, ...] = ()
    origin: dict = field(default_factory=dict)  # why it was made (initial / coverage, which task)

    def control(self, domain, state, condition, knot: int, feature_row: np.ndarray):
        """(control, duration) at `state`, around knot `knot` (the nearest one).

        With feedback on the observed parameters, `condition - trajectory.condition` is the
        parameter deviation (observable setting: the condition is those parameters).
        """
        traj = self.trajectory
        j = min(knot, traj.horizon - 1)
        if self.regressor is not None:
            w = np.asarray(self.regressor.predict(feature_row[None]), float).reshape(-1)
        else:
            w = np.concatenate([traj.controls[j], traj.durations[j:j + 1]])
        if self.gains is not None:
            dz = domain.state_difference(state, traj.states[j])
            if self.feedback_params:
                dz = np.concatenate([dz, np.asarray(condition, float) - traj.condition])
            w = w - self.gains[j] @ dz
        u, dt = domain.clip_control(w[:-1], w[-1], traj.durations[j])
        return u, dt


def build_local_controller(domain, trajectory: Trajectory, scaler: FeatureScaler,
                           spec: ControllerSpec, feedback_params=(), origin=None) -> LocalController:
    """LearnLocalTrajGenerator: fit one controller to one oracle trajectory."""
    feats = scaler.transform(domain.features(trajectory.states, trajectory.condition))
    regressor = None
    if spec.regressor is not None:
        targets = np.column_stack([trajectory.controls, trajectory.durations])
        regressor = clone(spec.regressor).fit(feats[:-1], targets)
    gains = tvlqr_gains(domain, trajectory, feedback_params) if spec.feedback else None
    return LocalController(trajectory=trajectory, features=feats, gains=gains, regressor=regressor,
                           feedback_params=tuple(feedback_params) if spec.feedback else (),
                           origin=dict(origin or {}))


@dataclass(frozen=True)
class Selection:
    index: int  # controller used
    covered: bool  # whether it passed the MMD test (False: fallback to least MMD)
    knot: int  # its knot nearest to the query
    scores: np.ndarray | None  # MMD against every controller (K,), when asked for


class TrajectoryGenerator:
    """Pi: a set of local controllers and the MMD rule that picks one per step."""

    def __init__(self, domain, scaler: FeatureScaler, bandwidth: float, spec: ControllerSpec,
                 feedback_params=()):
        self.domain = domain
        self.scaler = scaler
        self.bandwidth = float(bandwidth)
        self.spec = spec
        self.feedback_params = tuple(feedback_params)
        self.controllers: list[LocalController] = []
        self._selector: StackedMMD | None = None

    # -- building ---------------------------------------------------------------------------
    def add(self, controller: LocalController):
        self.controllers.append(controller)
        self._selector = None

    def with_bandwidth(self, bandwidth: float) -> "TrajectoryGenerator":
        other = TrajectoryGenerator(self.domain, self.scaler, bandwidth, self.spec, self.feedback_params)
        other.controllers = list(self.controllers)
        return other

    @property
    def selector(self) -> StackedMMD:
        if self._selector is None:
            self._selector = StackedMMD([c.features for c in self.controllers], self.bandwidth)
            valid = self._selector.weights > 0
            self._pad = torch.where(valid, 0.0, float("inf")).to(self._selector.data.dtype)
        return self._selector

    def __len__(self):
        return len(self.controllers)

    # -- Algorithm 2 + one control (the per-step hot path) -----------------------------------
    def feature_row(self, state, condition) -> np.ndarray:
        return self.scaler.transform(self.domain.features(np.asarray(state)[None], condition))[0]

    def select(self, feature_row: np.ndarray, with_scores: bool = False) -> Selection:
        sel = self.selector
        K, n_max, _ = sel.data.shape
        with torch.inference_mode():
            q = torch.from_numpy(feature_row)
            d2 = ((sel.data_flat - q) ** 2).sum(-1).view(K, n_max)
            mean_k = (torch.exp(-sel.gamma * d2) * sel.weights).sum(-1)
            scores = torch.sqrt(torch.clamp(1.0 - 2.0 * mean_k + sel.gram_terms, min=0.0))
            covered_mask = scores <= sel.thresholds_t + 1e-12
            covered = bool(covered_mask.any())
            masked = torch.where(covered_mask, scores, float("inf")) if covered else scores
            k = int(torch.argmin(masked))
            knot = int(torch.argmin(d2[k] + self._pad[k]))
        return Selection(k, covered, knot, scores.numpy().copy() if with_scores else None)

    def act(self, state, condition, with_scores: bool = False):
        """(control, duration, selection) for one state: SelectLocalTrajGenerator + predict."""
        row = self.feature_row(state, condition)
        selection = self.select(row, with_scores)
        controller = self.controllers[selection.index]
        u, dt = controller.control(self.domain, np.asarray(state, float), condition, selection.knot, row)
        return u, dt, selection

    # -- safe persistence: arrays + JSON, no pickle ------------------------------------------
    def save(self, path):
        from toil.persistence import save_generator

        save_generator(self, path)

    @staticmethod
    def load(path, domain) -> "TrajectoryGenerator":
        from toil.persistence import load_generator

        return load_generator(path, domain)
