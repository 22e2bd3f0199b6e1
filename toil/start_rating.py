"""Start ratings: which plan an episode starts on, chosen by how often each plan reached the goal.

With `sticky` and `progress` an episode mostly flies the plan it starts on. At step 0 nothing
covers the home state, so the rule's fallback picks the plan whose knot (and condition) is
nearest. Where the dynamics stay uncertain at run time (the domain's run-time disturbances, or in
the partial setting the hidden parameter behind an observation) that is a weak choice: plans for
about the same condition differ widely in how often they survive what they did not expect.
`algo.start_rating.tasks` (default 0: off) adds a training phase and a step-0 rule:

    rating phase (training, after the coverage loop, before recovery)
        draw `tasks` fresh tasks from the task distribution (stream `Stream.RATING` [seed, 12]; their
        run-time disturbances at `level` from `Stream.RATING_DISTURBANCE` [seed, 13, i]); for every
        candidate (one controller per distinct plan whose first state is the domain's x0), roll
        out Pi on every task, the episode started on that candidate; keep each success
        (tasks x candidates) and each task's condition as the step-0 rule sees it (in the start's
        frame where the domain registers starts)
    at run time, step 0
        the `neighbours` rating tasks nearest the episode's condition (standardized columns)
        estimate each candidate's success as the fraction of them it reached the goal on; the
        episode starts on the best candidate (ties: the one whose plan's condition is nearest);
        with `commit` (the default) it flies that plan knot by knot to its last, as the rating's
        own rollouts did, and the rule picks from there; without it the rule picks from step 1
        (a controller that covers a later state wins that step)

The rating also says what it is worth: `cross_validated` chooses a plan for each rating task from
the other tasks and keeps whether it reached the goal there (metrics.json
`start_rating_cross_validated_success`): an estimate of the rated start's success on fresh
tasks, which the best plan's in-sample fraction overstates.

Level 0 rates plans under the hidden parameter alone. The rating tasks are drawn from their own
streams, never the test stream or the adaptive loop's. Module graph: this imports the domain protocols and the errors only;
the training phase lives in toil/algorithms/toil.py beside the coverage loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toil.domain import RunTimeDisturbances
from toil.errors import ConfigError



@dataclass(frozen=True)
class StartRatingOptions:
    """`algo.start_rating.*` (their types and ranges: toil/config_schema.py StartRatingRecord)."""

    tasks: int = 0
    level: float = 0.0
    neighbours: int = 20
    commit: bool = True
    seed: int = 0  # the run's `seed`: the rating streams are keyed on it
    setting: object = None  # the `setting` config node: how fresh tasks are drawn

    @property
    def on(self) -> bool:
        return self.tasks > 0

    @staticmethod
    def from_config(cfg) -> "StartRatingOptions":
        """From a run's whole config (`algo.start_rating`, absent: off)."""
        from omegaconf import OmegaConf

        from toil.config_schema import StartRatingRecord, checked

        return StartRatingOptions(**checked(StartRatingRecord, OmegaConf.select(cfg, "algo.start_rating"),
                                            "algo.start_rating"), seed=cfg.seed, setting=cfg.setting)

    def check_domain(self, domain, rule) -> None:
        """What the rating needs of the domain and the rule, before any oracle call."""
        if not self.on:
            return
        if self.level > 0 and not isinstance(domain, RunTimeDisturbances):
            raise ConfigError("algo.start_rating.level", self.level,
                              f"domain {domain.name} has no run-time disturbances to rate plans under; valid: 0")
        if rule.identify != "none":
            raise ConfigError("algo.start_rating.tasks", self.tasks,
                              f"detector.identify={rule.identify} makes its own first pick of a plan; valid with it: 0")
        if not rule.sticky:
            raise ConfigError("algo.start_rating.tasks", self.tasks,
                              "an episode keeps the plan it starts on only where the selection rule is sticky: "
                              "needs sticky=true (detector.sticky or the domain's selection), or 0")


@dataclass(frozen=True)
class StartRating:
    """The rating phase's measurements and the step-0 choice they give.

    `candidates` (J,): controller indices; `conditions` (N, dc): each rating task's condition as
    the step-0 rule saw it; `success` (N, J): whether the episode started on candidate j reached
    the goal; `plan_conditions` (J, dc): each candidate's own condition (ties)."""

    candidates: np.ndarray
    conditions: np.ndarray
    success: np.ndarray
    plan_conditions: np.ndarray
    neighbours: int
    level: float
    commit: bool = True

    def __post_init__(self):
        J, N = len(self.candidates), len(self.conditions)
        if J == 0 or N == 0:
            raise ValueError(f"a start rating needs candidates and tasks (got {J} and {N})")
        if self.success.shape != (N, J) or self.plan_conditions.shape[0] != J:
            raise ValueError(f"start rating shapes disagree: success {self.success.shape}, {N} tasks, "
                             f"{J} candidates, plan conditions {self.plan_conditions.shape}")
        mean = self.conditions.mean(0)
        std = self.conditions.std(0)
        object.__setattr__(self, "_mean", mean)
        object.__setattr__(self, "_scale", np.where(std > 0, std, 1.0))
        object.__setattr__(self, "_rated", (self.conditions - mean) / self._scale)
        object.__setattr__(self, "_plans", (self.plan_conditions - mean) / self._scale)

    def _standardized(self, condition) -> np.ndarray:
        return (np.asarray(condition, float).reshape(-1) - self._mean) / self._scale

    def estimate(self, condition) -> np.ndarray:
        """(J,) each candidate's success fraction over the rating tasks nearest `condition`."""
        return self._estimate(self._standardized(condition))

    def _estimate(self, q, rated=None, success=None) -> np.ndarray:
        rated = self._rated if rated is None else rated
        success = self.success if success is None else success
        d2 = ((rated - q) ** 2).sum(-1)
        nearest = np.argsort(d2, kind="stable")[:min(self.neighbours, len(d2))]
        return success[nearest].mean(0)

    def _column(self, q, rated=None, success=None) -> int:
        """The candidate column the rule takes for the standardized condition `q`, rated on
        `rated`/`success` (default: every rating task)."""
        est = self._estimate(q, rated, success)
        best = np.flatnonzero(est >= est.max() - 1e-12)
        return int(best[int(np.argmin(((self._plans[best] - q) ** 2).sum(-1)))])

    def choose(self, condition) -> int:
        """The controller index an episode with `condition` starts on."""
        return int(self.candidates[self._column(self._standardized(condition))])

    def cross_validated(self) -> np.ndarray:
        """(N,) whether the rated start reached the goal on each rating task, the plan chosen from
        the other N - 1 tasks (leave-one-out): an estimate of the rated start's success on fresh
        tasks at the rating's level, which the best plan's in-sample fraction overstates. (The
        columns' standardization is the whole set's; it does not depend on any success.)"""
        out = np.zeros(len(self.conditions), bool)
        for i in range(len(out)):
            others = np.arange(len(out)) != i
            out[i] = self.success[i, self._column(self._rated[i], self._rated[others], self.success[others])]
        return out

    def to_arrays(self) -> dict:
        return {"candidates": self.candidates, "conditions": self.conditions, "success": self.success,
                "plan_conditions": self.plan_conditions}

    def meta(self) -> dict:
        """Its scalars, for a generator file's metadata (the arrays: `to_arrays`)."""
        return {"neighbours": self.neighbours, "level": self.level, "commit": self.commit}

    @staticmethod
    def from_arrays(arrays: dict, meta: dict) -> "StartRating":
        return StartRating(candidates=np.asarray(arrays["candidates"], np.int64),
                           conditions=np.asarray(arrays["conditions"], float),
                           success=np.asarray(arrays["success"], bool),
                           plan_conditions=np.asarray(arrays["plan_conditions"], float),
                           neighbours=int(meta["neighbours"]), level=float(meta["level"]), commit=bool(meta["commit"]))


def start_candidates(generator) -> np.ndarray:
    """One controller per distinct plan whose first state is the domain's x0 (a robust plan's
    local trajectories share its controls: the first of them), in controller order."""
    x0 = np.asarray(generator.domain.x0, float)
    seen, out = set(), []
    for k, c in enumerate(generator.controllers):
        t = c.trajectory
        if not np.allclose(np.asarray(t.states[0], float), x0):
            continue
        key = (np.asarray(t.controls).tobytes(), np.asarray(t.durations).tobytes())
        if key not in seen:
            seen.add(key)
            out.append(k)
    return np.array(out, np.int64)

