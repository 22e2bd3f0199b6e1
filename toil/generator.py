"""Local controllers and the trajectory generator Pi (paper sections 3.1, 3.4).

A `LocalController` is one oracle trajectory turned into a policy: the data it covers
(standardized features of its knots, for the MMD test), an optional learned
feed-forward regressor (x, condition) -> (u, dt), and optional TVLQR feedback gains.
The `TrajectoryGenerator` picks, at each step, the covering controller with the least
anomaly score (MMD by default, any `toil.detectors` detector; Algorithm 2) and applies its
control; when none covers, it falls back to the least-score controller and says so.

Two paths give the same answers: the reference path (torch MMD, the domain's own
methods: any domain, detector and regressor) and the compiled path (toil/compiled.py:
one numba call per step, or per batch), used when the domain describes its hot path and
checked against the reference on probe states before it is trusted.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from sklearn.base import clone

from toil.detectors.mmd import GaussianMMD, StackedMMD
from toil.errors import ConfigError
from toil.learners.tvlqr import tvlqr_gains
from toil.types import Trajectory

log = logging.getLogger(__name__)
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
    generators need nothing else.
    """

    def __init__(self, condition_weight: float = 1.0, n_condition: int = 0):
        try:
            w = float(condition_weight)
        except (TypeError, ValueError):
            w = float("nan")
        if not (np.isfinite(w) and w > 0):
            raise ConfigError("detector.condition_weight", condition_weight, "expected a positive number")
        self.condition_weight, self.n_condition = w, int(n_condition)

    def fit(self, X):
        X = np.asarray(X, dtype=float)
        self.mean_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.scale_ = np.where(scale > 1e-12, scale, 1.0)  # a constant column stays as it is
        if self.n_condition and self.condition_weight != 1.0:
            self.scale_[-self.n_condition:] /= self.condition_weight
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
            # an all-zero law (the hand's default feedback_gain) is no feedback: skip it per step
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

    Perturbations are fixed by `rng` (default: seed 0), so a controller is reproducible.
    """
    rng = rng or np.random.default_rng(0)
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


@dataclass(frozen=True)
class SelectionRule:
    """Variants of Algorithm 2's per-step choice (`detector.sticky`, `detector.progress`).

    Default (both False) is the paper's rule: at every step the covering controller with the
    least score, else the least-score one, at its knot nearest the state.
    `sticky`: keep the controller used at the previous step while it still covers the state;
    when it does not, pick the least-score covering one; when none covers, keep the current one
    (covered=False) instead of jumping to the least-score one. `progress`: while a controller is
    kept, its knot advances by one per step along its plan (up to its last knot) instead of
    being looked up by state, so a reached target is not issued again. `knot_query`: a learned
    feed-forward (forest, MLP) is queried at its knot's own feature row (the condition columns
    the current ones) instead of the current state's, so it advances with the knot; a forest fit
    to its plan's knots then returns that knot's control and the state enters through the
    feedback gains only. `fallback`: what is used when no controller covers the state (and
    none is kept): `least_score` (the paper: the least MMD, which for a state far from every
    plan favours the most spread-out plan, whatever its place) or `nearest_knot` (the
    controller with the knot nearest the state in feature space). All need the per-rollout
    `SelectionMemory` (reset at step 0); without one the rule is the paper's.
    """

    sticky: bool = False
    progress: bool = False
    knot_query: bool = False
    fallback: str = "least_score"

    FALLBACKS = ("least_score", "nearest_knot")

    @property
    def stateful(self) -> bool:
        return bool(self.sticky or self.progress or self.knot_query or self.fallback != "least_score")

    @staticmethod
    def from_config(cfg) -> "SelectionRule":
        out = {}
        for key in ("sticky", "progress", "knot_query"):
            value = cfg.get(key, None) if cfg is not None else None
            value = False if value is None else value  # null: the paper's rule
            if not isinstance(value, bool):
                raise ConfigError(f"detector.{key}", value, "expected true or false")
            out[key] = value
        fallback = cfg.get("fallback", None) if cfg is not None else None
        fallback = "least_score" if fallback is None else fallback
        if fallback not in SelectionRule.FALLBACKS:
            raise ConfigError("detector.fallback", fallback, f"expected one of {', '.join(SelectionRule.FALLBACKS)}")
        return SelectionRule(**out, fallback=fallback)


class SelectionMemory:
    """One rollout's selection state: the controller used at the last step and its knot."""

    __slots__ = ("index", "knot")

    def __init__(self):
        self.reset()

    def reset(self):
        self.index, self.knot = -1, -1

    def commit(self, selection):
        self.index, self.knot = int(selection.index), int(selection.knot)


class Selection(NamedTuple):
    index: int  # controller used
    covered: bool  # whether it passed the anomaly test (False: fallback to the least score)
    knot: int  # its knot nearest to the query
    scores: np.ndarray | None  # score against every controller (K,), when asked for


class BatchSelection(NamedTuple):
    index: np.ndarray  # (B,) int
    covered: np.ndarray  # (B,) bool
    knot: np.ndarray  # (B,) int


_UNBUILT = object()


class TrajectoryGenerator:
    """Pi: a set of local controllers and the anomaly test that picks one per step.

    `detector` is an unfitted prototype (default `GaussianMMD(bandwidth)`); `bandwidth`, when
    given, sets the prototype's bandwidth. `compiled=False` forces the reference path.
    """

    def __init__(self, domain, scaler: FeatureScaler, bandwidth: float | None, spec: ControllerSpec,
                 feedback_params=(), detector=None, compiled: bool = True, rule: SelectionRule | None = None):
        self.domain = domain
        self.rule = rule or SelectionRule()
        self.scaler = scaler
        self.spec = spec
        self.feedback_params = tuple(feedback_params)
        detector = GaussianMMD(bandwidth if bandwidth is not None else 0.1) if detector is None else clone(detector)
        if bandwidth is not None and "bandwidth" in detector.get_params():
            detector.set_params(bandwidth=float(bandwidth))
        self.detector = detector
        self.compiled = compiled
        self.controllers: list[LocalController] = []
        self._selector = None
        self._policy = _UNBUILT
        self._rows = _UNBUILT

    # -- building ---------------------------------------------------------------------------
    def add(self, controller: LocalController):
        self.controllers.append(controller)
        self._selector = None
        self._policy = _UNBUILT
        self._rows = _UNBUILT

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

    def with_bandwidth(self, bandwidth: float) -> "TrajectoryGenerator":
        if not self.tunes_bandwidth:
            raise ValueError(f"detector {type(self.detector).__name__} has no bandwidth")
        return self._copy(bandwidth)

    def with_compiled(self, compiled: bool) -> "TrajectoryGenerator":
        other = self._copy(None)
        other.compiled = compiled
        return other

    def _copy(self, bandwidth):
        other = TrajectoryGenerator(self.domain, self.scaler, bandwidth, self.spec, self.feedback_params,
                                    self.detector, self.compiled, self.rule)
        other.controllers = list(self.controllers)
        return other

    @property
    def selector(self):
        """The detector stacked over every controller's features (StackedMMD for the default)."""
        if self._selector is None:
            self._selector = self.detector.stack([c.features for c in self.controllers])
            self._policy = _UNBUILT
            self._rows = _UNBUILT
        return self._selector

    def __len__(self):
        return len(self.controllers)

    def with_rule(self, rule: SelectionRule) -> "TrajectoryGenerator":
        other = self._copy(None)
        other.rule = rule
        return other

    def new_memory(self) -> SelectionMemory:
        """Selection state for one rollout (only a stateful `rule` reads it)."""
        return SelectionMemory()

    def _stateful(self, memory) -> bool:
        return memory is not None and self.rule.stateful

    # -- the compiled hot path ----------------------------------------------------------------
    @property
    def compiled_policy(self):
        """The numba kernels for these controllers, or None where the reference path must run."""
        return self._built("_policy", self._build_compiled_policy)

    def _built(self, attr: str, build):
        """A fast path built once (None when `compiled=False`); built after the selector, which
        resets it when the controllers change."""
        selector = self.selector
        if getattr(self, attr) is _UNBUILT:
            setattr(self, attr, build() if self.compiled else None)
            self._selector = selector
        return getattr(self, attr)

    def _build_compiled_policy(self):
        from toil.compiled import CompiledPolicy, NotCompilable, find_hot_path_spec

        spec = find_hot_path_spec(self.domain)
        if spec is None or not self.controllers:
            return None
        try:
            policy = CompiledPolicy(self, spec)
        except NotCompilable as exc:
            log.info("reference hot path: %s", exc)
            return None
        problem = check_compiled_policy(self, policy, spec)
        if problem:
            log.warning("compiled hot path disagrees with the reference (%s); using the reference path", problem)
            return None
        return policy

    @property
    def row_kernels(self):
        """Compiled selection + feed-forward on feature rows (`toil.compiled.RowKernels`): the
        path of a domain without a full compiled policy (the hand) and of the stateful rules;
        None where they cannot run or disagree with the reference on probes."""
        return self._built("_rows", self._build_row_kernels)

    def _build_row_kernels(self):
        from toil.compiled import NotCompilable, RowKernels

        if not self.controllers:
            return None
        try:
            kernels = RowKernels(self)
        except NotCompilable as exc:
            log.info("reference selection: %s", exc)
            return None
        problem = check_row_kernels(self, kernels)
        if problem:
            log.warning("compiled row kernels disagree with the reference (%s); using the reference path", problem)
            return None
        return kernels

    def prepare(self):
        """Build (and JIT-compile) the hot path now, so no timed step pays for it."""
        policy = self.compiled_policy
        c = self.controllers[0].trajectory if self.controllers else None
        if policy is not None:
            policy.act(np.asarray(c.states[0], float), np.asarray(c.condition, float))
        elif self.row_kernels is not None:  # checked on probes already: compiled
            self.row_kernels.predict(self.controllers[0].features[0], 0)
        return self

    # -- Algorithm 2 + one control (the per-step hot path) -----------------------------------
    def feature_row(self, state, condition) -> np.ndarray:
        return self.scaler.transform(self.domain.features(np.asarray(state)[None], condition))[0]

    def select(self, feature_row: np.ndarray, with_scores: bool = False, memory=None) -> Selection:
        """The selection for one feature row; `memory` (a rollout's `SelectionMemory`) is read,
        not updated: the caller commits the selection it acts on (`act` does)."""
        policy = None if with_scores or self._stateful(memory) else self.compiled_policy
        if policy is None:
            return self.select_reference(feature_row, with_scores, memory)
        k, covered, knot = policy.select_row(np.asarray(feature_row, float))
        return Selection(k, covered, knot, None)

    def select_reference(self, feature_row: np.ndarray, with_scores: bool = False, memory=None) -> Selection:
        """Algorithm 2 in torch (MMD) or numpy (other detectors), every controller scored;
        with a stateful rule and a memory, the rule's variant (`SelectionRule`)."""
        if self._stateful(memory):
            return self._select_with_rule(np.asarray(feature_row, float), with_scores, memory)
        return self._select_paper(feature_row, with_scores)

    def _select_with_rule(self, row, with_scores, memory) -> Selection:
        """The reference of the stateful rule (compiled: `RowKernels.rule_step`)."""
        thresholds, prev = self.selector.thresholds, memory.index
        keep = self.rule.sticky and 0 <= prev < len(self.controllers)
        if keep and not with_scores and self._covers(prev, row):
            base = None  # the current controller still covers: keep it, no other is scored
            k, covered = prev, True
        else:
            base = self._select_paper(row, True)
            scores = base.scores
            k, covered = base.index, base.covered
            if keep and scores[prev] <= thresholds[prev] + 1e-12:
                k, covered = prev, True  # the current controller still covers: keep it
            elif keep and not base.covered:
                k, covered = prev, False  # none covers: keep the current one, not the least score
            elif not base.covered and self.rule.fallback == "nearest_knot":
                d2 = [((c.features - row) ** 2).sum(-1) for c in self.controllers]
                k = int(np.argmin([d.min() for d in d2]))  # the first of equals, as the kernel
                base = Selection(k, False, int(np.argmin(d2[k])), base.scores)
        if self.rule.progress and k == prev:
            knot = min(memory.knot + 1, len(self.controllers[k].features) - 1)  # advance along its plan
        elif base is not None and k == base.index:
            knot = base.knot
        else:
            knot = int(np.argmin(((self.controllers[k].features - row) ** 2).sum(-1)))
        return Selection(k, covered, knot, base.scores if with_scores else None)

    def _covers(self, k, row) -> bool:
        """Whether controller k alone covers `row` (the detector's own score, numpy)."""
        sel = self.selector
        if isinstance(sel, StackedMMD):
            d2 = ((self.controllers[k].features - row) ** 2).sum(-1)
            gamma, gram = sel.kernel_terms()
            v = 1.0 - 2.0 * float(np.mean(np.exp(-gamma * d2))) + float(gram[k])
            score = np.sqrt(v) if v > 0.0 else 0.0
        else:
            score = sel.score(np.asarray(row, float)[None])[0][k]
        return bool(score <= sel.thresholds[k] + 1e-12)

    def _select_paper(self, feature_row: np.ndarray, with_scores: bool = False) -> Selection:
        sel = self.selector
        if isinstance(sel, StackedMMD):
            return self._select_mmd_torch(sel, feature_row, with_scores)
        scores = sel.score(np.asarray(feature_row, float)[None])[0]
        covered_mask = scores <= sel.thresholds + 1e-12
        covered = bool(covered_mask.any())
        k = int(np.argmin(np.where(covered_mask, scores, np.inf) if covered else scores))
        knot = int(np.argmin(((self.controllers[k].features - feature_row) ** 2).sum(-1)))
        return Selection(k, covered, knot, scores.copy() if with_scores else None)

    def _select_mmd_torch(self, sel, feature_row, with_scores):
        if getattr(self, "_pad_for", None) is not sel:
            self._pad = torch.where(sel.weights > 0, 0.0, float("inf")).to(sel.data.dtype)
            self._pad_for = sel
        K, n_max, _ = sel.data.shape
        with torch.inference_mode():
            q = torch.from_numpy(np.asarray(feature_row, float))
            d2 = ((sel.data_flat - q) ** 2).sum(-1).view(K, n_max)
            mean_k = (torch.exp(-sel.gamma * d2) * sel.weights).sum(-1)
            scores = torch.sqrt(torch.clamp(1.0 - 2.0 * mean_k + sel.gram_terms, min=0.0))
            covered_mask = scores <= sel.thresholds_t + 1e-12
            covered = bool(covered_mask.any())
            masked = torch.where(covered_mask, scores, float("inf")) if covered else scores
            k = int(torch.argmin(masked))
            knot = int(torch.argmin(d2[k] + self._pad[k]))
        return Selection(k, covered, knot, scores.numpy().copy() if with_scores else None)

    def act(self, state, condition, with_scores: bool = False, memory=None):
        """(control, duration, selection) for one state: SelectLocalTrajGenerator + predict.

        `memory`: the rollout's `SelectionMemory`, read and updated when the rule is stateful
        (sticky / progress / fallback); such steps run on the row kernels (`RowKernels.rule_step`),
        as does a domain without a full compiled policy."""
        policy = None if with_scores or self._stateful(memory) else self.compiled_policy
        if policy is None:  # the domain's features, compiled selection and feed-forward
            return self._act_rows(state, condition, with_scores, memory, None if with_scores else self.row_kernels)
        u, dt, k, covered, knot = policy.act(np.asarray(state, float), np.asarray(condition, float))
        return u, dt, Selection(k, covered, knot, None)

    def act_reference(self, state, condition, with_scores: bool = False, memory=None):
        """The same step through the domain's own methods and the reference selection."""
        return self._act_rows(state, condition, with_scores, memory, None)

    def _act_rows(self, state, condition, with_scores, memory, kernels):
        fast_row = None if kernels is None else kernels.feature_row
        row = self.feature_row(state, condition) if fast_row is None else fast_row(state, condition)
        if kernels is not None and self._stateful(memory) and not with_scores:
            # the whole rule and the feed-forward in one compiled call (tested equal to the rest)
            k, covered, knot, w = kernels.rule_step(row, memory.index, memory.knot)
            selection = Selection(k, bool(covered), knot, None)
            if kernels.clips:  # no feedback, the domain's box clip done in the kernel
                u, dt = w[:-1], float(w[-1])
            else:
                u, dt = self.controllers[k].control(self.domain, np.asarray(state, float), condition, knot, row, w)
            memory.commit(selection)
            return u, dt, selection
        if self._stateful(memory):
            selection = self._select_with_rule(np.asarray(row, float), with_scores, memory)
        elif kernels is not None:
            k, covered, knot = kernels.select_row(row)
            selection = Selection(k, covered, knot, None)
        else:
            selection = self._select_paper(row, with_scores)
        u, dt = self.control(selection, state, condition, row, memory, kernels)
        if memory is not None:
            memory.commit(selection)
        return u, dt, selection

    def control(self, selection, state, condition, row, memory=None, kernels=None):
        """The selected controller's (control, duration) at `state` (reference path, or the
        compiled feed-forward with `kernels`)."""
        controller = self.controllers[selection.index]
        query = row
        if self._stateful(memory) and self.rule.knot_query and controller.regressor is not None:
            query = controller.features[min(selection.knot, len(controller.features) - 1)].copy()
            n_c = len(np.atleast_1d(condition))
            query[len(query) - n_c:] = row[len(row) - n_c:]
        w = kernels.predict(query, selection.index) if kernels is not None and controller.regressor is not None else None
        return controller.control(self.domain, np.asarray(state, float), condition, selection.knot, query, w)

    def act_batch(self, states, conditions, memories=None):
        """B steps at once: (controls (B, du), durations (B,), BatchSelection).

        One kernel call for the whole batch on the compiled path; each row equals `act` on it.
        `memories`: one `SelectionMemory` per row (a stateful rule: row by row, reference path).
        """
        X = np.ascontiguousarray(states, dtype=float)
        C = np.ascontiguousarray(conditions, dtype=float).reshape(len(X), -1)
        stateful = memories is not None and self.rule.stateful
        policy = None if stateful else self.compiled_policy
        if policy is not None:
            U, DT, index, covered, knots = policy.act_batch(X, C)
            return U, DT, BatchSelection(index, covered, knots)
        memories = memories if stateful else [None] * len(X)
        kernels = self.row_kernels
        steps = [self._act_rows(x, c, False, m, kernels) for x, c, m in zip(X, C, memories)]
        U = np.array([np.asarray(s[0], float).reshape(-1) for s in steps]).reshape(len(X), -1)
        DT = np.array([s[1] for s in steps], dtype=float)
        return U, DT, BatchSelection(np.array([s[2].index for s in steps], np.int64),
                                     np.array([s[2].covered for s in steps], bool),
                                     np.array([s[2].knot for s in steps], np.int64))

    # -- safe persistence: arrays + JSON, no pickle ------------------------------------------
    def save(self, path):
        from toil.persistence import save_generator

        save_generator(self, path)

    @staticmethod
    def load(path, domain) -> "TrajectoryGenerator":
        from toil.persistence import load_generator

        return load_generator(path, domain)


def check_compiled_policy(generator: TrajectoryGenerator, policy, spec, n_probes: int = 16) -> str | None:
    """Compare the kernels' promises and results with the domain's methods and the reference
    path on probe states near the controllers' knots; a description of the first mismatch."""
    domain, rng = generator.domain, np.random.default_rng(12345)
    du = generator.controllers[0].trajectory.controls.shape[1]
    for p in range(n_probes):
        c = generator.controllers[int(rng.integers(len(generator)))]
        t = c.trajectory
        state = t.states[int(rng.integers(t.n_knots))] + rng.normal(0.0, 0.3, t.states.shape[1])
        state[list(spec.wrap_columns)] += rng.choice([0.0, 7.0, -7.0])  # angles beyond one turn
        cond = np.asarray(t.condition, float) + rng.normal(0.0, 0.5, len(t.condition))
        raw = np.concatenate([state, cond])
        if not np.array_equal(np.asarray(domain.features(state[None], cond), float).reshape(-1), raw):
            return "features are not [state, condition]"
        diff = state - t.states[0]
        diff[list(spec.wrap_columns)] = (diff[list(spec.wrap_columns)] + np.pi) % (2 * np.pi) - np.pi
        if not np.allclose(domain.state_difference(state, t.states[0]), diff, rtol=0, atol=1e-12):
            return "state_difference differs"
        w = rng.normal(0.0, 2.0 * max(np.abs(spec.control_high).max(), 1.0), du)
        nominal = float(t.durations[0])
        dt = nominal * rng.uniform(0.0, 2.5)
        u_ref, dt_ref = domain.clip_control(w, dt, nominal)
        lo, hi = spec.duration_clip
        if not (np.allclose(u_ref, np.clip(w, spec.control_low, spec.control_high), rtol=0, atol=1e-12)
                and abs(dt_ref - min(max(dt, lo * nominal), hi * nominal)) <= 1e-12):
            return "clip_control differs"
        u_ref, dt_ref, sel_ref = generator.act_reference(state, cond)
        u, dt, k, covered, knot = policy.act(state, cond)
        if (k, bool(covered), knot) != (sel_ref.index, sel_ref.covered, sel_ref.knot):
            return f"probe {p}: selection {(k, covered, knot)} vs {tuple(sel_ref[:3])}"
        if not (np.allclose(u, u_ref, rtol=0, atol=1e-9) and abs(dt - dt_ref) <= 1e-9):
            return f"probe {p}: control {u, dt} vs {u_ref, dt_ref}"
    return None


def check_row_kernels(generator: TrajectoryGenerator, kernels, n_probes: int = 16) -> str | None:
    """Compare the row kernels with the reference selection and regressors on probe rows near
    the controllers' knots; a description of the first mismatch."""
    rng = np.random.default_rng(12345)
    if kernels.feature_row is not None:  # the domain's compiled feature row
        for p in range(n_probes):
            t = generator.controllers[int(rng.integers(len(generator)))].trajectory
            state = t.states[int(rng.integers(t.n_knots))] + rng.normal(0.0, 0.1, t.states.shape[1])
            cond = np.asarray(t.condition, float) + rng.normal(0.0, 0.1, len(np.atleast_1d(t.condition)))
            if not np.allclose(kernels.feature_row(state, cond), generator.feature_row(state, cond), rtol=0, atol=1e-12):
                return f"probe {p}: the domain's compiled feature row differs from features() + scaling"
    for p in range(n_probes):
        k = int(rng.integers(len(generator)))
        feats = generator.controllers[k].features
        row = feats[int(rng.integers(len(feats)))] + rng.normal(0.0, 0.3 if p % 2 else 0.02, feats.shape[1])
        ref = generator._select_paper(row, True)
        got = kernels.select_row(row)
        if (got[0], bool(got[1]), got[2]) != (ref.index, ref.covered, ref.knot):
            return f"probe {p}: selection {tuple(got)} vs {tuple(ref[:3])}"
        if abs(kernels.score(row, k) - float(ref.scores[k])) > 1e-9 or kernels.nearest_knot(row, k) != int(
                np.argmin(((feats - row) ** 2).sum(-1))):
            return f"probe {p}: score or nearest knot of controller {k}"
        reg = generator.controllers[k].regressor
        if reg is not None:
            w = kernels.predict(row, k)
            w_ref = np.asarray(reg.predict(row[None]), float).reshape(-1)
            if not np.allclose(w, w_ref, rtol=0, atol=1e-9):
                return f"probe {p}: feed-forward of controller {k}"
        if generator.rule.stateful:  # the fused rule step against the reference rule
            memory = SelectionMemory()
            if p % 3:
                memory.index, memory.knot = k, int(rng.integers(len(feats)))
            ref_sel = generator._select_with_rule(row, False, memory)
            got_k, got_cov, got_knot, w = kernels.rule_step(row, memory.index, memory.knot)
            if (got_k, bool(got_cov), got_knot) != (ref_sel.index, ref_sel.covered, ref_sel.knot):
                return f"probe {p}: rule step {(got_k, got_cov, got_knot)} vs {tuple(ref_sel[:3])}"
            chosen = generator.controllers[got_k]
            if chosen.regressor is not None:
                query = row
                if generator.rule.knot_query:
                    query = chosen.features[min(got_knot, len(chosen.features) - 1)].copy()
                    n_c = kernels.cond_dim
                    query[len(query) - n_c:] = row[len(row) - n_c:]
                w_ref = np.asarray(chosen.regressor.predict(query[None]), float).reshape(-1)
                if kernels.clips:  # the kernel's box clip against the domain's own clip_control
                    u_ref, dt_ref = generator.domain.clip_control(w_ref[:-1], w_ref[-1], 1.0)
                    w_ref = np.concatenate([u_ref, [dt_ref]])
                if not np.allclose(w, w_ref, rtol=0, atol=1e-9):
                    return f"probe {p}: rule step feed-forward of controller {got_k}"
    return None
