"""The trajectory generator Pi (paper section 3.4): controllers, a selection rule, one policy path.

A `TrajectoryGenerator` is three parts:
  - the controller set (`toil.controllers.ControllerSet`): the local controllers, the feature
    scaler, the learner spec, the feedback parameters and the anomaly detector over them;
  - the selection rule (`toil.selection.SelectionRule`): Algorithm 2 (the covering controller
    with the least score, else the least-score one, flagged uncovered) or one of its variants;
  - one policy path (`toil.policy_paths`): "compiled" (one numba call per step), "row_kernels"
    (the domain's feature row, compiled selection and feed-forward) or "reference" (torch MMD
    and the domain's own methods), chosen once for the current controllers, verified against
    the reference on probe states when it is built, and named by `policy_path` (metrics.json
    and train.log report it).
Adding a controller makes the path stale; it is chosen again on the next step (or `prepare`).

The building blocks are re-exported here (`from toil.generator import FeatureScaler, ...`).
Saving and loading are `toil.persistence`'s (`save` / `load` below call it): persistence
imports the controller set and the rule, never this module.
"""

from __future__ import annotations

import logging

import numpy as np

from toil.controllers import (FIT_ON, ControllerSet, ControllerSpec, FeatureScaler, LocalController,  # noqa: F401
                              build_local_controller, tvlqr_tube)
from toil.policy_paths import PATH_NAMES, CompiledPath, ReferencePath, RowKernelPath, choose_policy_path  # noqa: F401
from toil.selection import BatchSelection, Selection, SelectionMemory, SelectionRule  # noqa: F401

log = logging.getLogger(__name__)


class TrajectoryGenerator:
    """Pi: a set of local controllers, the rule that picks one per step, and the path that runs it.

    `detector` is an unfitted prototype (default `GaussianMMD(bandwidth)`); `bandwidth`, when
    given, sets the prototype's bandwidth. `compiled=False` forces the reference path.
    """

    def __init__(self, domain, scaler: FeatureScaler, bandwidth: float | None, spec: ControllerSpec,
                 feedback_params=(), detector=None, compiled: bool = True, rule: SelectionRule | None = None,
                 controller_set: ControllerSet | None = None, recovery=(), start_rating=None):
        self.controller_set = controller_set or ControllerSet(domain, scaler, spec, feedback_params, detector,
                                                              bandwidth)
        self.rule = rule or SelectionRule()
        # recovery plans (toil/recovery.py): whole plans for where a kept plan runs out, never selected by a step
        self.recovery = tuple(recovery)
        # which plan an episode starts on, by measured success (toil/start_rating.py); None: the rule's own pick
        self.start_rating = start_rating
        self.compiled = compiled
        self._path, self._path_version, self._last_path_name = None, -1, None
        self._ref = None

    # -- the controller set ----------------------------------------------------------------------
    domain = property(lambda self: self.controller_set.domain)
    scaler = property(lambda self: self.controller_set.scaler)
    spec = property(lambda self: self.controller_set.spec)
    feedback_params = property(lambda self: self.controller_set.feedback_params)
    detector = property(lambda self: self.controller_set.detector)
    controllers = property(lambda self: self.controller_set.controllers)
    selector = property(lambda self: self.controller_set.selector, doc="the detector stacked over every controller")
    tunes_bandwidth = property(lambda self: self.controller_set.tunes_bandwidth)
    bandwidth = property(lambda self: self.controller_set.bandwidth)

    def add(self, controller: LocalController):
        self.controller_set.add(controller)

    def add_recovery(self, plan) -> None:
        """A recovery plan (an oracle `Trajectory` from where a kept plan ran out)."""
        self.recovery = (*self.recovery, plan)

    def __len__(self):
        return len(self.controller_set)

    def feature_row(self, state, condition) -> np.ndarray:
        return self.controller_set.feature_row(state, condition)

    def new_memory(self) -> SelectionMemory:
        """Selection state for one rollout (only a stateful `rule` reads it)."""
        return SelectionMemory()

    def episode_start(self, condition, start: int | None = None) -> int | None:
        """The controller an episode with `condition` (as the rule sees it) starts on: `start`,
        else the start rating's choice, else None (the rule's own first pick)."""
        if start is None and self.start_rating is not None:
            return self.start_rating.choose(condition)
        return start

    # -- variants ----------------------------------------------------------------------------------
    def _copy(self, bandwidth=None, compiled=None, rule=None) -> "TrajectoryGenerator":
        return TrajectoryGenerator(None, None, None, None, compiled=self.compiled if compiled is None else compiled,
                                   rule=self.rule if rule is None else rule,
                                   controller_set=self.controller_set.copy(bandwidth), recovery=self.recovery,
                                   start_rating=self.start_rating)

    def with_bandwidth(self, bandwidth: float) -> "TrajectoryGenerator":
        if not self.tunes_bandwidth:
            raise ValueError(f"detector {type(self.detector).__name__} has no bandwidth")
        return self._copy(bandwidth=bandwidth)

    def with_compiled(self, compiled: bool) -> "TrajectoryGenerator":
        return self._copy(compiled=compiled)

    def with_rule(self, rule: SelectionRule) -> "TrajectoryGenerator":
        return self._copy(rule=rule)

    # -- the policy path ---------------------------------------------------------------------------
    @property
    def path(self):
        """The policy path for the current controllers, chosen and verified once per change."""
        if self._path is None or self._path_version != self.controller_set.version:
            self._path = choose_policy_path(self.controller_set, self.rule, self.compiled)
            self._path_version = self.controller_set.version
            if self._path.name != self._last_path_name:  # said once, not after every added controller
                log.info("policy path: %s%s", self._path.name, f" ({self._path.reason})" if self._path.reason else "")
                self._last_path_name = self._path.name
        return self._path

    @property
    def policy_path(self) -> str:
        """Which path computes the steps: "compiled", "row_kernels" or "reference"."""
        return self.path.name

    @property
    def compiled_policy(self):
        """The full compiled policy (`toil.compiled.CompiledPolicy`) where that path runs, else None."""
        return self.path.policy if isinstance(self.path, CompiledPath) else None

    @property
    def row_kernels(self):
        """The row kernels (`toil.compiled.RowKernels`) where they run (`CompiledRowPath` too), else None."""
        return self.path.kernels if isinstance(self.path, RowKernelPath) else None

    def prepare(self) -> "TrajectoryGenerator":
        """Choose (and JIT-compile) the path now, so no timed step pays for it."""
        if self.controllers:
            self.path.warm()
        return self

    # -- Algorithm 2 + one control (the per-step hot path) -----------------------------------------
    def select(self, feature_row: np.ndarray, with_scores: bool = False, memory=None) -> Selection:
        """The selection for one feature row; `memory` (a rollout's `SelectionMemory`) is read,
        not updated: the caller commits the selection it acts on (`act` does)."""
        return self.path.select(feature_row, with_scores, memory)

    def control(self, selection, state, condition, row, memory=None):
        """The selected controller's (control, duration) at `state` (the controller's own
        `control`, as the training loops call it)."""
        return self.path.control(selection, state, condition, row, memory)

    def act(self, state, condition, with_scores: bool = False, memory=None):
        """(control, duration, selection) for one state: SelectLocalTrajGenerator + predict.

        `memory`: the rollout's `SelectionMemory`, read and updated when the rule is stateful."""
        return self.path.act(state, condition, with_scores, memory)

    def act_on(self, index: int, state, condition, memory: SelectionMemory, with_scores: bool = False,
               knot: int | None = None):
        """A step on controller `index` (`episode_start`), whatever covers the state, at `knot`
        (None: its first, or with `progress` off its nearest); `memory` is committed to it, so
        the rule's later steps go on from there."""
        return self.path.act_on(index, state, condition, memory, with_scores, knot)

    def commits_start(self, start: int | None = None, commit: bool | None = None) -> bool:
        """Whether an episode keeps the plan it starts on to its last knot: `commit` where given
        (the rating phase), else the start rating's (False without one or a given `start`)."""
        if commit is not None:
            return bool(commit)
        return start is None and self.start_rating is not None and self.start_rating.commit

    def act_batch(self, states, conditions, memories=None):
        """B steps at once: (controls (B, du), durations (B,), BatchSelection); each row equals
        `act` on it (one kernel call for the batch on the compiled path). `memories`: one
        `SelectionMemory` per row for a stateful rule."""
        X = np.ascontiguousarray(states, dtype=float)
        C = np.ascontiguousarray(conditions, dtype=float).reshape(len(X), -1)
        return self.path.act_batch(X, C, memories)

    # -- the reference, for checks and tests -------------------------------------------------------
    def select_reference(self, feature_row: np.ndarray, with_scores: bool = False, memory=None) -> Selection:
        """Algorithm 2 in torch (MMD) or numpy (other detectors), every controller scored;
        with a stateful rule and a memory, the rule's variant (`SelectionRule`)."""
        return self._reference().select(feature_row, with_scores, memory)

    def act_reference(self, state, condition, with_scores: bool = False, memory=None):
        """The same step through the domain's own methods and the reference selection."""
        return self._reference().act(state, condition, with_scores, memory)

    def _reference(self) -> ReferencePath:
        """The reference path of the current controllers (never builds a compiled one)."""
        if self._ref is None or self._ref[0] != self.controller_set.version:
            self._ref = (self.controller_set.version, ReferencePath(self.controller_set, self.rule))
        return self._ref[1]

    # -- safe persistence: arrays + JSON, no pickle (toil/persistence.py) --------------------------
    def save(self, path):
        from toil.persistence import save_controller_set

        save_controller_set(self.controller_set, self.rule, path, self.recovery, self.start_rating)

    @staticmethod
    def load(path, domain) -> "TrajectoryGenerator":
        """A saved generator; its policy path is chosen and verified here, before any step."""
        from toil.persistence import load_controller_set

        saved = load_controller_set(path, domain)
        generator = TrajectoryGenerator(None, None, None, None, rule=saved.rule, controller_set=saved.controller_set,
                                        recovery=saved.recovery, start_rating=saved.start_rating)
        return generator.prepare()
