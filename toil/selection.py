"""The selection rule (Algorithm 2 and its variants) and its reference implementation.

`SelectionRule` says how a controller is picked per step; `SelectionMemory` is one rollout's
state for the stateful variants; `Selection` / `BatchSelection` are what a pick returns.
`ReferenceSelection` computes the rule for one `ControllerSet` in torch (MMD) or numpy (any
detector): the reference every compiled path (toil/policy_paths.py) is checked against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from toil.detectors.mmd import StackedMMD
from toil.errors import ConfigError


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
    controller with the knot nearest the state in feature space). `identify`: `none` (all of the
    above) or `plan`: the first step's pick commits the rollout to its plan (the controllers that
    share its control sequence: a robust plan's one local trajectory per posterior sample), and
    every later step uses the member whose parameters best explain the transitions seen so far
    (each one predicted by the domain's own simulator under that member's parameters from the
    previous state and control; squared error over the plan's state spread, summed), so the
    feedback pulls toward the path of the sample the state shows, not of whichever plan the
    MMD ranks first. `library`: the same, but every controller's prediction error is kept, and
    when none of the current plan's members is among the best-predicting controllers (as many as
    the plan has members), the rollout moves to the plan of the best-predicting controller with
    the knot nearest the state (a hidden parameter outside the first plan's samples). All need
    the per-rollout `SelectionMemory` (reset at step 0); without one the rule is the paper's.
    """

    sticky: bool = False
    progress: bool = False
    knot_query: bool = False
    fallback: str = "least_score"
    identify: str = "none"

    FALLBACKS = ("least_score", "nearest_knot")
    IDENTIFY = ("none", "plan", "library")

    def __post_init__(self):
        if self.fallback not in self.FALLBACKS:
            raise ConfigError("detector.fallback", self.fallback, f"expected one of {', '.join(self.FALLBACKS)}")
        if self.identify not in self.IDENTIFY:
            raise ConfigError("detector.identify", self.identify, f"expected one of {', '.join(self.IDENTIFY)}")

    @property
    def stateful(self) -> bool:
        return bool(self.sticky or self.progress or self.knot_query or self.fallback != "least_score"
                    or self.identify != "none")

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
        identify = cfg.get("identify", None) if cfg is not None else None
        return SelectionRule(**out, fallback="least_score" if fallback is None else fallback,
                             identify="none" if identify is None else identify)


class Transition(NamedTuple):
    """The last step of a rollout under `identify`, scored against the state it led to."""

    state: np.ndarray
    control: np.ndarray
    duration: float


class SelectionMemory:
    """One rollout's selection state: the controller used at the last step and its knot; for
    `identify` (plan or library) also the committed plan's members (library: every controller),
    their summed prediction errors and the last `Transition`, not yet scored against the state
    it led to."""

    __slots__ = ("index", "knot", "plan", "params", "errors", "scale", "pending")

    def __init__(self):
        self.reset()

    def reset(self):
        self.index, self.knot = -1, -1
        self.plan, self.params, self.errors, self.scale, self.pending = None, None, None, None, None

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


class ReferenceSelection:
    """Algorithm 2 (and the rule's variants) over every controller of a `ControllerSet`, in
    torch for the MMD family, in numpy through the detector's own `score` otherwise."""

    def __init__(self, controller_set, rule: SelectionRule):
        self.cset, self.rule = controller_set, rule
        self._pad, self._pad_for = None, None
        self._plan_index, self._plans_for = [], -1  # identify: each controller's plan members
        self._plan_ids = None
        self._records, self._records_for = {}, -1  # identify: (params, scale) per committed plan

    def select(self, row, with_scores: bool = False, memory=None) -> Selection:
        """The rule's pick for one feature row; `memory` is read, never updated."""
        if memory is not None and self.rule.stateful:
            return self.select_with_rule(np.asarray(row, float), with_scores, memory)
        return self.select_paper(row, with_scores)

    def select_with_rule(self, row, with_scores, memory) -> Selection:
        """The stateful rule (compiled: `toil.compiled.RowKernels.rule_step`; `identify` only here)."""
        if self.rule.identify == "plan" and memory.plan is not None:
            return self._select_in_plan(row, with_scores, memory)
        if self.rule.identify == "library" and memory.plan is not None:
            return self._select_in_library(row, with_scores, memory)
        controllers = self.cset.controllers
        thresholds, prev = self.cset.selector.thresholds, memory.index
        keep = self.rule.sticky and 0 <= prev < len(controllers)
        if keep and not with_scores and self.covers(prev, row):
            base = None  # the current controller still covers: keep it, no other is scored
            k, covered = prev, True
        else:
            base = self.select_paper(row, True)
            scores = base.scores
            k, covered = base.index, base.covered
            if keep and scores[prev] <= thresholds[prev] + 1e-12:
                k, covered = prev, True  # the current controller still covers: keep it
            elif keep and not base.covered:
                k, covered = prev, False  # none covers: keep the current one, not the least score
            elif not base.covered and self.rule.fallback == "nearest_knot":
                d2 = [((c.features - row) ** 2).sum(-1) for c in controllers]
                k = int(np.argmin([d.min() for d in d2]))  # the first of equals, as the kernel
                base = Selection(k, False, int(np.argmin(d2[k])), base.scores)
        if self.rule.progress and k == prev:
            knot = min(memory.knot + 1, len(controllers[k].features) - 1)  # advance along its plan
        elif base is not None and k == base.index:
            knot = base.knot
        else:
            knot = int(np.argmin(((controllers[k].features - row) ** 2).sum(-1)))
        return Selection(k, covered, knot, base.scores if with_scores else None)

    def covers(self, k, row) -> bool:
        """Whether controller k alone covers `row` (the detector's own score, numpy)."""
        sel = self.cset.selector
        if isinstance(sel, StackedMMD):
            d2 = ((self.cset.controllers[k].features - row) ** 2).sum(-1)
            gamma, gram = sel.kernel_terms()
            v = 1.0 - 2.0 * float(np.mean(np.exp(-gamma * d2))) + float(gram[k])
            score = np.sqrt(v) if v > 0.0 else 0.0
        else:
            score = sel.score(np.asarray(row, float)[None])[0][k]
        return bool(score <= sel.thresholds[k] + 1e-12)

    def select_paper(self, row, with_scores: bool = False) -> Selection:
        """The paper's stateless rule: least-score covering controller, else least score."""
        sel = self.cset.selector
        if isinstance(sel, StackedMMD):
            return self._select_mmd_torch(sel, row, with_scores)
        scores = sel.score(np.asarray(row, float)[None])[0]
        covered_mask = scores <= sel.thresholds + 1e-12
        covered = bool(covered_mask.any())
        k = int(np.argmin(np.where(covered_mask, scores, np.inf) if covered else scores))
        knot = int(np.argmin(((self.cset.controllers[k].features - row) ** 2).sum(-1)))
        return Selection(k, covered, knot, scores.copy() if with_scores else None)

    def _select_mmd_torch(self, sel, row, with_scores):
        if self._pad_for is not sel:
            self._pad = torch.where(sel.weights > 0, 0.0, float("inf")).to(sel.data.dtype)
            self._pad_for = sel
        K, n_max, _ = sel.data.shape
        with torch.inference_mode():
            q = torch.from_numpy(np.asarray(row, float))
            d2 = ((sel.data_flat - q) ** 2).sum(-1).view(K, n_max)
            mean_k = (torch.exp(-sel.gamma * d2) * sel.weights).sum(-1)
            scores = torch.sqrt(torch.clamp(1.0 - 2.0 * mean_k + sel.gram_terms, min=0.0))
            covered_mask = scores <= sel.thresholds_t + 1e-12
            covered = bool(covered_mask.any())
            masked = torch.where(covered_mask, scores, float("inf")) if covered else scores
            k = int(torch.argmin(masked))
            knot = int(torch.argmin(d2[k] + self._pad[k]))
        return Selection(k, covered, knot, scores.numpy().copy() if with_scores else None)

    # -- identify: plan (commit to a plan, pick its member the observed transitions favour) -------
    def plan_of(self, k) -> np.ndarray:
        """Indices of the controllers sharing controller k's plan (its controls, durations and
        condition: the local trajectories of one robust solve), k among them."""
        if self._plans_for != self.cset.version or len(self._plan_index) != len(self.cset.controllers):
            groups, self._plan_index = {}, []
            for i, c in enumerate(self.cset.controllers):
                t = c.trajectory
                key = (t.controls.tobytes(), t.durations.tobytes(), np.asarray(t.condition, float).tobytes())
                self._plan_index.append(groups.setdefault(key, []))
                groups[key].append(i)
            self._plan_index = [np.array(g, np.int64) for g in self._plan_index]
            self._plan_ids = np.array([int(g[0]) for g in self._plan_index], np.int64)
            self._plans_for = self.cset.version
        return self._plan_index[k]

    def plan_ids(self) -> np.ndarray:
        """(K,) int64: each controller's plan, named by its plan's first controller."""
        self.plan_of(0)
        return self._plan_ids

    def plan_record(self, members) -> tuple[np.ndarray, np.ndarray]:
        """(params (n, dp), state scale (dx,)) of a committed plan's members: their parameters
        stacked, and the spread of their knot states (1 where a column does not vary), which
        divides each prediction error; made once per plan, not per rollout."""
        if self._records_for != self.cset.version:
            self._records, self._records_for = {}, self.cset.version
        key = members.tobytes()
        if key not in self._records:
            controllers = self.cset.controllers
            spread = np.concatenate([controllers[k].trajectory.states for k in members]).std(axis=0)
            params = np.stack([np.asarray(controllers[k].trajectory.params, float) for k in members])
            self._records[key] = (params, np.where(spread > 1e-9, spread, 1.0))
        return self._records[key]

    def _select_in_plan(self, row, with_scores, memory) -> Selection:
        members, errors = memory.plan, memory.errors
        best = float(errors.min())
        current = np.flatnonzero(members == memory.index)
        # ties (no informative transition yet) keep the current member
        pos = int(current[0]) if len(current) and errors[current[0]] <= best else int(np.argmin(errors))
        k = int(members[pos])
        feats = self.cset.controllers[k].features
        if self.rule.progress and memory.knot >= 0:
            knot = min(memory.knot + 1, len(feats) - 1)  # members share the plan's knot times
        else:
            knot = int(np.argmin(((feats - row) ** 2).sum(-1)))
        scores = self.select_paper(row, True).scores if with_scores else None
        return Selection(k, self.covers(k, row), knot, scores)

    def _select_in_library(self, row, with_scores, memory) -> Selection:
        """identify=library: the candidates are the controllers whose parameters best predict the
        transitions seen (as many as the current plan has members). While some of the current
        plan's members are among them, its best-predicting member (as `plan`); else the candidate
        with the knot nearest the state, whose plan is then the current one."""
        controllers, errors, prev = self.cset.controllers, memory.errors, memory.index
        if np.ptp(errors) <= 1e-12:  # nothing learned yet (no informative transition): keep it
            k = prev
        else:
            members = self.plan_of(prev)
            candidates = np.argsort(errors, kind="stable")[:len(members)]
            own = candidates[np.isin(candidates, members)]
            if len(own):
                k = int(own[0]) if errors[own[0]] < errors[prev] else prev  # ties keep the current one
            else:
                d2 = [float(((controllers[c].features - row) ** 2).sum(-1).min()) for c in candidates]
                k = int(candidates[int(np.argmin(d2))])
        feats = controllers[k].features
        if self.rule.progress and k == prev:
            knot = min(memory.knot + 1, len(feats) - 1)
        else:
            knot = int(np.argmin(((feats - row) ** 2).sum(-1)))
        scores = self.select_paper(row, True).scores if with_scores else None
        return Selection(k, self.covers(k, row), knot, scores)

    def observe(self, memory, state):
        """Score the pending transition (previous state and control -> `state`) under every
        member of the committed plan; a no-op when nothing is pending."""
        if memory.pending is None or memory.plan is None:
            return
        x, u, dt = memory.pending
        memory.pending = None
        domain, params = self.cset.domain, memory.params
        n = len(params)
        predicted = domain.step_batch(np.repeat(np.asarray(x, float)[None], n, 0),
                                      np.repeat(np.asarray(u, float).reshape(1, -1), n, 0),
                                      np.full(n, float(dt)), params, domain.n_substeps(float(dt)))
        diff = domain.state_difference(np.asarray(predicted, float), np.asarray(state, float)[None])
        memory.errors = memory.errors + np.sum((diff / memory.scale) ** 2, axis=-1)

    def remember(self, memory, selection, state, control, duration):
        """After acting: commit to the first step's plan, and keep (state, control, duration)
        to be scored against the next state."""
        if memory.plan is None:
            members = self.plan_of(int(selection.index)) if self.rule.identify == "plan" else \
                np.arange(len(self.cset.controllers))
            memory.plan, memory.errors = members, np.zeros(len(members))
            memory.params, memory.scale = self.plan_record(members)
        memory.pending = Transition(np.array(state, float), np.array(control, float), float(duration))
