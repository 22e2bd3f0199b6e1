"""The ways a generator computes one step, one of them chosen and verified per controller set.

- `ReferencePath` ("reference"): the domain's own methods and `ReferenceSelection` (torch MMD,
  or the detector's numpy score): any domain, detector, regressor and rule.
- `RowKernelPath` ("row_kernels"): the domain computes the feature row (compiled where it has
  the `FeatureRowKernel` capability), `toil.compiled.RowKernels` selects (the stateful rule
  in one call) and evaluates the feed-forward; feedback and clip in numpy unless the kernel
  clips (`ControlBox`, no feedback).
- `CompiledRowPath` ("compiled"): a domain with its own compiled feature row (`FeatureRowKernel`)
  and a box clip (`ControlBox`), a stateful rule and a learned feed-forward with no feedback:
  the feature row, then the rule, the feed-forward and the clip in one call (no numpy).
- `CompiledPath` ("compiled"): the whole step in one numba call (`toil.compiled.CompiledPolicy`),
  for a domain with the `HotPath` capability: the paper's rule, and with a rollout's memory the
  stateful rule (`toil.compiled_rules`; `identify` where the domain also has the
  `TransitionKernel` capability, the prediction one call before), checked on whole probe
  rollouts (`check_compiled_rule`).

`choose_policy_path` tries them fastest first and keeps the first that matches the reference on
probe states (`check_compiled_policy`, `check_compiled_rule`, `check_row_kernels`); a mismatch is a warning and the
next path. The compiled paths select by brute force or, for a large library (from
`toil.selection_index.INDEX_MIN_CONTROLLERS` controllers), through the selection index
(`selection_method`: "brute_force" / "indexed"); an indexed path is also checked to make
exactly the brute-force choice on probe rows near, between and far from the plans
(`check_selection_index`), else it selects by brute force, with a warning. Every path answers `with_scores=True` on the reference path (scores are for
recordings and tests, not the timed step). All paths agree on the controller, the knot and the
control to 1e-9 (tests/test_compiled.py, tests/test_selection.py).
"""

from __future__ import annotations

import logging

import numpy as np

from toil.compiled import (CompiledPolicy, NotCompilable, RowKernels, StepTables, _direct, _plain, find_hot_path_spec,
                           rule_flags)
from toil.compiled_rules import (LIBRARY, PLAN, act_at, act_identify, act_rule, nearest_knot_of, row_act_at,
                                 row_nearest_knot, row_rule_step)
from toil.domain import TransitionKernel
from toil.selection import BatchSelection, ReferenceSelection, Selection, SelectionMemory
from toil.streams import FixedStream, fixed_rng

log = logging.getLogger("toil.generator")
# `tuple.__new__(Selection, fields)` makes the same record as `Selection(*fields)` without the
# Python frame of its generated constructor, a noticeable part of a small library's step
_new_tuple = tuple.__new__
PATH_NAMES = ("compiled", "row_kernels", "reference")


class ReferencePath:
    """The reference step: domain methods, `ReferenceSelection`, the controllers' own `control`."""

    name = "reference"
    selection_method = "reference"
    kernels = None  # the row kernels' compiled feed-forward, on that path

    def __init__(self, controller_set, rule, reason: str = ""):
        self.cset, self.rule = controller_set, rule
        self.selection = ReferenceSelection(controller_set, rule)
        self.reason = reason  # why a faster path was not taken

    def _stateful(self, memory) -> bool:
        return memory is not None and self.rule.stateful

    def select(self, row, with_scores: bool = False, memory=None) -> Selection:
        return self.selection.select(row, with_scores, memory)

    def control(self, selection, state, condition, row, memory=None, kernels=None):
        """The selected controller's (control, duration) at `state`; with `kernels`, the
        feed-forward from the compiled regressor tables."""
        controller = self.cset.controllers[selection.index]
        query = row
        if self._stateful(memory) and self.rule.knot_query and controller.regressor is not None:
            query = controller.features[min(selection.knot, len(controller.features) - 1)].copy()
            n_c = len(np.atleast_1d(condition))
            query[len(query) - n_c:] = row[len(row) - n_c:]
        w = kernels.predict(query, selection.index) if kernels is not None and controller.regressor is not None else None
        return controller.control(self.cset.domain, np.asarray(state, float), condition, selection.knot, query, w)

    def act(self, state, condition, with_scores: bool = False, memory=None):
        return self._act_rows(state, condition, with_scores, memory, None)

    def _act_rows(self, state, condition, with_scores, memory, kernels):
        if self._identifies(memory):  # the last transition scored before this step's pick
            self.selection.observe(memory, state)
        fast_row = None if kernels is None else kernels.feature_row
        row = self.cset.feature_row(state, condition) if fast_row is None else fast_row(state, condition)
        if kernels is not None and self._stateful(memory) and not with_scores:
            # the whole rule and the feed-forward in one compiled call (tested equal to the rest)
            k, covered, knot, w = kernels.rule_step(row, memory.index, memory.knot)
            selection = Selection(k, bool(covered), knot, None)
            if kernels.clips:  # no feedback, the domain's box clip done in the kernel
                u, dt = w[:-1], float(w[-1])
            else:
                u, dt = self.cset.controllers[k].control(self.cset.domain, np.asarray(state, float), condition,
                                                         knot, row, w)
            memory.commit(selection)
            return u, dt, selection
        if kernels is not None and not self._stateful(memory) and not with_scores:
            k, covered, knot = kernels.select_row(row)
            selection = Selection(k, covered, knot, None)
        else:
            selection = self.selection.select(row, with_scores, memory)
        u, dt = self.control(selection, state, condition, row, memory, kernels)
        if self._identifies(memory):  # this step's transition, scored against the next state
            self.selection.remember(memory, selection, state, u, dt)
        if memory is not None:
            memory.commit(selection)
        return u, dt, selection

    def act_on(self, index: int, state, condition, memory, with_scores: bool = False, knot: int | None = None):
        """A step on controller `index` (a start rating's choice) whatever else covers the state:
        at `knot`, else its first knot (`progress`) or its knot nearest the state; the memory
        committed to it, so the rule goes on from there."""
        row = self.cset.feature_row(state, condition)
        controller = self.cset.controllers[index]
        if knot is None:
            knot = 0 if self.rule.progress else int(np.argmin(((controller.features - row) ** 2).sum(-1)))
        scores = self.selection.select_paper(row, True).scores if with_scores else None
        selection = Selection(int(index), self.selection.covers(index, row), knot, scores)
        u, dt = self.control(selection, state, condition, row, memory, self.kernels)
        memory.commit(selection)
        return u, dt, selection

    def _identifies(self, memory) -> bool:
        return self._stateful(memory) and self.rule.identify != "none"

    def act_batch(self, X, C, memories=None):
        stateful = memories is not None and self.rule.stateful
        memories = memories if stateful else [None] * len(X)
        return stack_steps([self.act(x, c, False, m) for x, c, m in zip(X, C, memories)])

    def warm(self):
        """Compile whatever the path compiles, so no timed step pays for it."""


def stack_steps(steps) -> tuple:
    """(controls (B, du), durations (B,), BatchSelection) of B single steps' (u, dt, Selection)."""
    U = np.array([np.asarray(s[0], float).reshape(-1) for s in steps]).reshape(len(steps), -1)
    DT = np.array([s[1] for s in steps], dtype=float)
    return U, DT, BatchSelection(np.array([s[2].index for s in steps], np.int64),
                                 np.array([s[2].covered for s in steps], bool),
                                 np.array([s[2].knot for s in steps], np.int64))


class RowKernelPath(ReferencePath):
    """Domain feature rows, compiled selection and feed-forward (`toil.compiled.RowKernels`)."""

    name = "row_kernels"

    def __init__(self, controller_set, rule, kernels: RowKernels):
        super().__init__(controller_set, rule)
        self.kernels = kernels
        self.selection_method = kernels.selection_method

    def act(self, state, condition, with_scores: bool = False, memory=None):
        return self._act_rows(state, condition, with_scores, memory, None if with_scores else self.kernels)

    def warm(self):
        self.kernels.predict(self.cset.controllers[0].features[0], 0)  # checked on probes already: compiled


class CompiledRowPath(RowKernelPath):
    """"compiled" for a domain with its own features: every part of a stateful rule's step
    compiled, in two calls and no numpy: the domain's feature row (`FeatureRowKernel`), then the
    rule, the feed-forward and the domain's box clip (`ControlBox`; no feedback to add) in one
    (`toil.compiled_rules.row_rule_step`); `act_on` the same way (`row_act_at`)."""

    name = "compiled"

    def __init__(self, controller_set, rule, kernels: RowKernels):
        super().__init__(controller_set, rule, kernels)
        self._flags, self._box, self._n_out = kernels.flags, kernels.box, kernels.n_out
        self._tables = StepTables(kernels._sel, (), kernels._reg, kernels._idx)
        row, w = np.zeros(kernels.tables.data.shape[2]), np.zeros(self._n_out)
        self._rule = _direct(row_rule_step, row, 0, 0, self._flags, self._tables, self._n_out, self._box, w)
        self._at = _direct(row_act_at, row, 0, 0, self._flags, self._tables, self._n_out, self._box, w)

    def act(self, state, condition, with_scores: bool = False, memory=None):
        if with_scores or not self._stateful(memory):
            return super().act(state, condition, with_scores, memory)
        w = np.empty(self._n_out)
        k, covered, knot = self._rule(self.kernels.feature_row(state, condition), memory.index, memory.knot,
                                      self._flags, self._tables, self._n_out, self._box, w)
        memory.index, memory.knot = k, knot
        return w[:-1], float(w[-1]), _new_tuple(Selection, (k, covered, knot, None))

    def act_on(self, index: int, state, condition, memory, with_scores: bool = False, knot: int | None = None):
        if with_scores:
            return super().act_on(index, state, condition, memory, True, knot)
        row, index, w = self.kernels.feature_row(state, condition), int(index), np.empty(self._n_out)
        if knot is None:
            knot = 0 if self.rule.progress else row_nearest_knot(row, self._tables, index)
        covered = self._at(row, index, int(knot), self._flags, self._tables, self._n_out, self._box, w)
        selection = Selection(index, bool(covered), int(knot), None)
        memory.commit(selection)
        return w[:-1], float(w[-1]), selection

    def warm(self):
        super().warm()
        c = self.cset.controllers[0].trajectory
        x, cond = np.asarray(c.states[0], float), np.asarray(c.condition, float)
        memory = SelectionMemory()
        self.act(x, cond, memory=memory)
        self.act_on(0, x, cond, memory)


class CompiledPath(ReferencePath):
    """The whole step in one numba call (`toil.compiled.CompiledPolicy`): the paper's rule, and
    with a rollout's memory the stateful rule (`toil.compiled_rules`; `identify` with the
    domain's compiled `transition`, one call more for the prediction)."""

    name = "compiled"

    def __init__(self, controller_set, rule, policy: CompiledPolicy, transition=None):
        super().__init__(controller_set, rule)
        self.policy = policy
        self.selection_method = policy.selection_method
        self.transition = transition  # the domain's TransitionKernel function, for identify
        self._dx, self._du = policy.control.states.shape[2], policy._du
        if rule.stateful:
            self._flags = rule_flags(rule)
            x, c, u = np.zeros(self._dx), np.zeros(policy.cond_dim), np.zeros(self._du)
            step = policy._step
            # compiled specializations called without the dispatcher's type checks (`_direct`)
            self._rule = _direct(act_rule, x, c, step, self._flags, 0, 0, u)
            self._at = _direct(act_at, x, c, step, self._flags, 0, 0, u)
            if rule.identify != "none":
                self._mode = PLAN if rule.identify == "plan" else LIBRARY
                self._plan_ids = self.selection.plan_ids()
                self._no_prediction = np.zeros((0, self._dx))
                self._identify = _direct(act_identify, x, c, step, self._flags, 0, 0, 0, np.zeros(1, np.int64),
                                         np.zeros(1), self._plan_ids, self._no_prediction, np.ones(self._dx), u)

    def select(self, row, with_scores: bool = False, memory=None) -> Selection:
        if with_scores or self._stateful(memory):  # `select` never updates the memory: the reference's
            return self.selection.select(row, with_scores, memory)
        k, covered, knot = self.policy.select_row(np.asarray(row, float))
        return Selection(k, covered, knot, None)

    def act(self, state, condition, with_scores: bool = False, memory=None):
        if with_scores:
            return self._act_rows(state, condition, True, memory, None)
        if memory is not None and self.rule.stateful:  # inline: the paper's rule pays one test a step
            return self._act_stateful(state, condition, memory)
        u, dt, k, covered, knot = self.policy.act(state, condition)  # it makes them plain float vectors
        return u, dt, _new_tuple(Selection, (k, covered, knot, None))

    def _act_stateful(self, state, condition, memory):
        x, c, u = _plain(state), _plain(condition), np.empty(self._du)
        identifies = self.rule.identify != "none"
        if identifies and memory.plan is not None:
            dt, k, covered, knot = self._identify(x, c, self.policy._step, self._flags, self._mode, memory.index,
                                                  memory.knot, memory.plan, memory.errors, self._plan_ids,
                                                  self._predicted(memory), memory.scale, u)
        else:  # the rule itself (identify: its first step, before a plan is committed to)
            dt, k, covered, knot = self._rule(x, c, self.policy._step, self._flags, memory.index, memory.knot, u)
        selection = _new_tuple(Selection, (k, covered, knot, None))
        if identifies:  # this step's transition, scored against the next state
            self.selection.remember(memory, selection, x, u, dt)
        memory.index, memory.knot = k, knot
        return u, dt, selection

    def _predicted(self, memory) -> np.ndarray:
        """The states the committed plan's members predict for the pending transition (no rows
        when none is pending); the transition is then scored."""
        if memory.pending is None:
            return self._no_prediction
        x, u, dt = memory.pending
        memory.pending = None
        out = np.empty((len(memory.params), self._dx))
        self.transition(x, u, dt, memory.params, self.cset.domain.n_substeps(dt), out)
        return out

    def act_on(self, index: int, state, condition, memory, with_scores: bool = False, knot: int | None = None):
        if with_scores:
            return super().act_on(index, state, condition, memory, True, knot)
        x, c, u = _plain(state), _plain(condition), np.empty(self._du)
        index = int(index)
        if knot is None:
            knot = 0 if self.rule.progress else nearest_knot_of(x, c, self.policy._step, index)
        dt, covered = self._at(x, c, self.policy._step, self._flags, index, int(knot), u)
        selection = Selection(index, bool(covered), int(knot), None)
        memory.commit(selection)
        return u, dt, selection

    def act_batch(self, X, C, memories=None):
        if memories is not None and self.rule.stateful:
            return super().act_batch(X, C, memories)
        U, DT, index, covered, knots = self.policy.act_batch(X, C)
        return U, DT, BatchSelection(index, covered, knots)

    def warm(self):
        c = self.cset.controllers[0].trajectory
        x, cond = np.asarray(c.states[0], float), np.asarray(c.condition, float)
        self.policy.act(x, cond)
        if self.rule.stateful:
            memory = SelectionMemory()
            for _ in range(2):  # the rule's first step and, with identify, a committed one
                self.act(x, cond, memory=memory)
            self.act_on(0, x, cond, memory)


def choose_policy_path(controller_set, rule, compiled: bool = True) -> ReferencePath:
    """The fastest path that serves this controller set and rule and matches the reference on
    probes; `compiled=False` forces the reference path."""
    if not compiled:
        return ReferencePath(controller_set, rule, "compiled=False")
    if not controller_set.controllers:
        return ReferencePath(controller_set, rule, "no controllers")
    domain = controller_set.domain
    spec = find_hot_path_spec(domain)
    transition = domain.transition_kernel() if isinstance(domain, TransitionKernel) else None
    full_step = _kernel_classes(controller_set)[0]
    # the stateful rules' kernels (toil/compiled_rules.py) run over `CompiledPolicy`'s tables
    stateful_kernels = full_step is CompiledPolicy
    if rule.identify != "none" and (spec is None or transition is None or not stateful_kernels):
        # the row kernels have no identify: without the full compiled path it is the reference's
        missing = ("the domain's HotPathSpec" if spec is None else "the domain's compiled transition "
                   "(TransitionKernel)" if transition is None else f"a {controller_set.selector.kind} stateful step")
        return ReferencePath(controller_set, rule, f"identify={rule.identify} needs {missing}")
    reasons = []
    if spec is None:
        reasons.append("the domain has no HotPathSpec")
    elif rule.stateful and not stateful_kernels:
        reasons.append(f"the selection rule is stateful (no {controller_set.selector.kind} stateful step)")
    else:
        try:
            policy = _checked_index(full_step(controller_set, spec), rule)
            problem = check_compiled_policy(controller_set, rule, policy, spec)
            path = CompiledPath(controller_set, rule, policy, transition) if not problem else None
            if path is not None and rule.stateful:
                problem = check_compiled_rule(controller_set, rule, path)
        except NotCompilable as exc:
            path, problem = None, None
            reasons.append(str(exc))
        if problem:
            log.warning("compiled hot path disagrees with the reference (%s); not using it", problem)
            reasons.append(f"compiled path disagrees: {problem}")
            if rule.identify != "none":
                return ReferencePath(controller_set, rule, "; ".join(reasons))
        elif path is not None:
            return path
    try:
        kernels = _checked_index(_kernel_classes(controller_set)[1](controller_set, rule), rule)
        problem = check_row_kernels(controller_set, rule, kernels)
    except NotCompilable as exc:
        return ReferencePath(controller_set, rule, "; ".join(reasons + [str(exc)]))
    if problem:
        log.warning("compiled row kernels disagree with the reference (%s); using the reference path", problem)
        return ReferencePath(controller_set, rule, "; ".join(reasons + [f"row kernels disagree: {problem}"]))
    if rule.stateful and isinstance(kernels, RowKernels) and kernels.feature_row is not None and kernels.clips:
        path = CompiledRowPath(controller_set, rule, kernels)  # no numpy left in the step
        problem = check_compiled_rule(controller_set, rule, path, n_rollouts=4, n_steps=6)
        if not problem:
            return path
        log.warning("compiled rule steps disagree with the reference (%s); using the row kernels", problem)
    return RowKernelPath(controller_set, rule, kernels)


def _kernel_classes(controller_set):
    """(full-step policy, row kernels) classes for the set's detector: the ensemble's own
    (toil/compiled_ensemble.py), else toil.compiled's."""
    if controller_set.selector.kind == "ensemble":
        from toil.compiled_ensemble import EnsembleCompiledPolicy, EnsembleRowKernels

        return EnsembleCompiledPolicy, EnsembleRowKernels
    return CompiledPolicy, RowKernels


def _checked_index(kernels, rule):
    """The kernels with their selection index if it makes the brute force's choices on probes,
    else the same kernels selecting by brute force."""
    if kernels.index is None:
        return kernels
    problem = check_selection_index(kernels, kernels.with_index(False), rule)
    if problem:
        log.warning("the selection index disagrees with the brute-force selection (%s); not using it", problem)
        return kernels.with_index(False)
    log.info("selection: indexed over %d controllers", len(kernels.tables.sizes))
    return kernels


# -- verification on probes ----------------------------------------------------------------------
def check_selection_index(indexed, brute, rule, n_probes: int = 48) -> str | None:
    """Compare indexed with brute-force selection (`CompiledPolicy` or `RowKernels`, the same
    tables) on probe rows: on knots, near them, between plans and far from all; exact equality
    of (controller, covered, knot), and of the nearest-knot fallback and the stateful rule step
    where the rule has them. A description of the first mismatch."""
    rng = fixed_rng(FixedStream.INDEX_PROBE)
    data, sizes = indexed.tables.data, indexed.tables.sizes
    K = len(sizes)
    scale = np.maximum(data.reshape(-1, data.shape[2]).std(axis=0), 1e-12)
    for p in range(n_probes):
        k = int(rng.integers(K))
        row = data[k, int(rng.integers(sizes[k]))].copy()
        kind = p % 4
        if kind == 1:  # near a knot
            row += rng.normal(0.0, 0.02, row.shape) * scale
        elif kind == 2:  # between two plans
            k2 = int(rng.integers(K))
            row = 0.5 * (row + data[k2, int(rng.integers(sizes[k2]))])
        elif kind == 3:  # far from every plan (nothing covers)
            row += rng.normal(0.0, 3.0, row.shape) * scale
        got, ref = indexed.select_row(row), brute.select_row(row)
        if (int(got[0]), bool(got[1]), int(got[2])) != (int(ref[0]), bool(ref[1]), int(ref[2])):
            return f"probe {p}: selection {tuple(got)} vs {tuple(ref)}"
        if isinstance(indexed, RowKernels):
            if rule.fallback == "nearest_knot" and indexed.nearest_controller(row) != brute.nearest_controller(row):
                return f"probe {p}: nearest knot {indexed.nearest_controller(row)} vs {brute.nearest_controller(row)}"
            if rule.stateful:
                prev, prev_knot = (k, int(rng.integers(sizes[k]))) if p % 3 else (-1, -1)
                a, b = indexed.rule_step(row, prev, prev_knot), brute.rule_step(row, prev, prev_knot)
                if a[:3] != b[:3] or (a[3] is not None and not np.array_equal(a[3], b[3])):
                    return f"probe {p}: rule step {a[:3]} vs {b[:3]}"
    return None


def reference_clip(spec, w, dt, nominal):
    """What a `HotPathSpec` promises `clip_control(w, dt, nominal)` returns."""
    u = np.clip(w, spec.control_low, spec.control_high)
    if spec.control_norm_bound is not None:
        norm = float(np.sqrt(np.sum(u * u)))
        if norm > spec.control_norm_bound:
            u = u * (spec.control_norm_bound / norm)
    lo, hi = spec.duration_clip
    return u, min(max(dt, lo * nominal), hi * nominal)


def check_compiled_policy(controller_set, rule, policy, spec, n_probes: int = 16) -> str | None:
    """Compare the kernels' promises and results with the domain's methods and the reference
    path on probe states near the controllers' knots; a description of the first mismatch."""
    domain, rng = controller_set.domain, fixed_rng(FixedStream.PROBE_STATES)
    controllers = controller_set.controllers
    reference = ReferencePath(controller_set, rule)
    du = controllers[0].trajectory.controls.shape[1]
    for p in range(n_probes):
        t = controllers[int(rng.integers(len(controllers)))].trajectory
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
        finite = [abs(v) for v in (*spec.control_low, *spec.control_high) if np.isfinite(v)]
        scale = max(finite + [spec.control_norm_bound or 0.0, 1.0])
        w = rng.normal(0.0, 2.0 * scale, du)
        nominal = float(t.durations[0])
        dt = nominal * rng.uniform(0.0, 2.5)
        u_ref, dt_ref = domain.clip_control(w, dt, nominal)
        u_spec, dt_spec = reference_clip(spec, w, dt, nominal)
        if not (np.allclose(u_ref, u_spec, rtol=0, atol=1e-12) and abs(dt_ref - dt_spec) <= 1e-12):
            return "clip_control differs"
        u_ref, dt_ref, sel_ref = reference.act(state, cond)
        u, dt, k, covered, knot = policy.act(state, cond)
        if (k, bool(covered), knot) != (sel_ref.index, sel_ref.covered, sel_ref.knot):
            return f"probe {p}: selection {(k, covered, knot)} vs {tuple(sel_ref[:3])}"
        if not (np.allclose(u, u_ref, rtol=0, atol=1e-9) and abs(dt - dt_ref) <= 1e-9):
            return f"probe {p}: control {u, dt} vs {u_ref, dt_ref}"
    return None


def check_compiled_rule(controller_set, rule, path, n_rollouts: int = 6, n_steps: int = 8) -> str | None:
    """Compare a `CompiledPath`'s stateful steps with the reference path's over probe rollouts,
    each with its own `SelectionMemory`: from a controller's knot state (perturbed), under a
    condition near its own, simulated by the domain's `step_batch` under another controller's
    parameters; every other rollout starts with `act_on` (a start rating's choice). The
    selection (controller, covered, knot), the control to 1e-9 and, with identify, the
    domain's compiled transition and the prediction errors. A description of the first mismatch."""
    domain, rng = controller_set.domain, fixed_rng(FixedStream.PROBE_ROLLOUTS)
    controllers = controller_set.controllers
    reference = ReferencePath(controller_set, rule)
    K = len(controllers)
    for r in range(n_rollouts):
        t = controllers[int(rng.integers(K))].trajectory
        x = np.asarray(t.states[int(rng.integers(t.n_knots))], float) + rng.normal(0.0, 0.05, t.states.shape[1])
        cond = np.asarray(t.condition, float) + rng.normal(0.0, 0.05, len(np.atleast_1d(t.condition)))
        params = np.asarray(controllers[int(rng.integers(K))].trajectory.params, float)
        mem, mem_ref = SelectionMemory(), SelectionMemory()
        for step in range(n_steps):
            if step == 0 and r % 2:
                k = int(rng.integers(K))
                got, ref = path.act_on(k, x, cond, mem), reference.act_on(k, x, cond, mem_ref)
            else:
                got, ref = path.act(x, cond, memory=mem), reference.act(x, cond, memory=mem_ref)
            if tuple(got[2][:3]) != tuple(ref[2][:3]):
                return f"probe rollout {r} step {step}: selection {tuple(got[2][:3])} vs {tuple(ref[2][:3])}"
            if not (np.allclose(got[0], ref[0], rtol=0, atol=1e-9) and abs(got[1] - ref[1]) <= 1e-9):
                return f"probe rollout {r} step {step}: control {got[0], got[1]} vs {ref[0], ref[1]}"
            if rule.identify != "none" and mem_ref.errors is not None:
                if not np.allclose(mem.errors, mem_ref.errors, rtol=1e-9, atol=1e-12):
                    return f"probe rollout {r} step {step}: prediction errors differ"
                n = len(mem_ref.params)
                predicted = np.empty((n, len(x)))
                n_sub = domain.n_substeps(float(ref[1]))
                path.transition(x, np.asarray(ref[0], float), float(ref[1]), mem_ref.params, n_sub, predicted)
                expected = domain.step_batch(np.repeat(x[None], n, 0), np.repeat(np.asarray(ref[0], float)[None], n, 0),
                                             np.full(n, float(ref[1])), mem_ref.params, n_sub)
                if not np.allclose(predicted, expected, rtol=1e-12, atol=1e-12):
                    return f"probe rollout {r} step {step}: the domain's compiled transition differs from step_batch"
            x = np.asarray(domain.step_batch(x[None], np.asarray(ref[0], float)[None], np.array([float(ref[1])]),
                                             params[None], domain.n_substeps(float(ref[1]))), float)[0]
    return None


def check_row_kernels(controller_set, rule, kernels, n_probes: int = 16) -> str | None:
    """Compare the row kernels with the reference selection and regressors on probe rows near
    the controllers' knots; a description of the first mismatch."""
    rng = fixed_rng(FixedStream.PROBE_STATES)
    controllers = controller_set.controllers
    reference = ReferenceSelection(controller_set, rule)
    if kernels.feature_row is not None:  # the domain's compiled feature row
        for p in range(n_probes):
            t = controllers[int(rng.integers(len(controllers)))].trajectory
            state = t.states[int(rng.integers(t.n_knots))] + rng.normal(0.0, 0.1, t.states.shape[1])
            cond = np.asarray(t.condition, float) + rng.normal(0.0, 0.1, len(np.atleast_1d(t.condition)))
            if not np.allclose(kernels.feature_row(state, cond), controller_set.feature_row(state, cond), rtol=0,
                               atol=1e-12):
                return f"probe {p}: the domain's compiled feature row differs from features() + scaling"
    for p in range(n_probes):
        k = int(rng.integers(len(controllers)))
        feats = controllers[k].features
        row = feats[int(rng.integers(len(feats)))] + rng.normal(0.0, 0.3 if p % 2 else 0.02, feats.shape[1])
        ref = reference.select_paper(row, True)
        got = kernels.select_row(row)
        if (got[0], bool(got[1]), got[2]) != (ref.index, ref.covered, ref.knot):
            return f"probe {p}: selection {tuple(got)} vs {tuple(ref[:3])}"
        if abs(kernels.score(row, k) - float(ref.scores[k])) > 1e-9 or kernels.nearest_knot(row, k) != int(
                np.argmin(((feats - row) ** 2).sum(-1))):
            return f"probe {p}: score or nearest knot of controller {k}"
        reg = controllers[k].regressor
        if reg is not None:
            w = kernels.predict(row, k)
            w_ref = np.asarray(reg.predict(row[None]), float).reshape(-1)
            if not np.allclose(w, w_ref, rtol=0, atol=1e-9):
                return f"probe {p}: feed-forward of controller {k}"
        if rule.stateful:  # the fused rule step against the reference rule
            memory = SelectionMemory()
            if p % 3:
                memory.index, memory.knot = k, int(rng.integers(len(feats)))
            ref_sel = reference.select_with_rule(row, False, memory)
            got_k, got_cov, got_knot, w = kernels.rule_step(row, memory.index, memory.knot)
            if (got_k, bool(got_cov), got_knot) != (ref_sel.index, ref_sel.covered, ref_sel.knot):
                return f"probe {p}: rule step {(got_k, got_cov, got_knot)} vs {tuple(ref_sel[:3])}"
            chosen = controllers[got_k]
            if chosen.regressor is not None:
                query = row
                if rule.knot_query:
                    query = chosen.features[min(got_knot, len(chosen.features) - 1)].copy()
                    n_c = kernels.cond_dim
                    query[len(query) - n_c:] = row[len(row) - n_c:]
                w_ref = np.asarray(chosen.regressor.predict(query[None]), float).reshape(-1)
                if kernels.clips:  # the kernel's box clip against the domain's own clip_control
                    u_ref, dt_ref = controller_set.domain.clip_control(w_ref[:-1], w_ref[-1], 1.0)
                    w_ref = np.concatenate([u_ref, [dt_ref]])
                if not np.allclose(w, w_ref, rtol=0, atol=1e-9):
                    return f"probe {p}: rule step feed-forward of controller {got_k}"
    return None
