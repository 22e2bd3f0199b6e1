"""The stateful selection rules on the full compiled path: one numba call per step.

`toil.compiled.CompiledPolicy` runs the paper's stateless rule; these kernels run the variants
of `toil.selection.SelectionRule` over the same tables (`StepTables`), with the rollout's
`SelectionMemory` read and written by the caller (`toil.policy_paths.CompiledPath`):

- `act_rule`: sticky / progress / knot_query / fallback (`_rule_select`, the row kernels' own
  rule step) with the features, the feed-forward, the feedback and the clip of `act_step`;
- `act_identify`: `identify` (plan or library) once the rollout has committed to a plan: the
  pending transition's prediction errors added (the states predicted by the domain's compiled
  `TransitionKernel`, one call before), the plan's or the library's best-predicting member
  picked as `ReferenceSelection._select_in_plan` / `_select_in_library` does, then its control;
- `act_at`: one step on a given controller at a given knot (a start rating's choice,
  `act_on`), covered by that controller's own score.

Each decision is the reference's, in the same order with the same tie rules; the generator
checks whole probe rollouts against the reference path before it uses them
(`toil.policy_paths.check_compiled_rule`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from toil.compiled import (_COVER_TOL, COND_COLS, DATA, FEAT, HORIZONS, KNOT_QUERY, PROGRESS, SIZES,
                           THRESHOLDS, WRAP, _d2, _feature_row, _feed_forward, _feedback_and_clip, _knot_query_row,
                           _nearest_knot, _rule_feed_forward, _rule_select, score_one)

PLAN, LIBRARY = 1, 2  # `act_identify`'s mode: SelectionRule.identify "plan" / "library"


@njit(cache=True, inline="always")
def _control_at(x, c, row, k, knot, flags, sel, ctl, reg):
    """(u, dt) of controller k at `knot`: the feed-forward (at the knot's own row with
    `knot_query`), the feedback and the clip, as `ReferencePath.control` with a memory."""
    j = min(knot, ctl[HORIZONS][k] - 1)
    q = _knot_query_row(row, k, knot, sel, sel[COND_COLS].shape[0]) if flags[KNOT_QUERY] == 1 else row
    w = _feed_forward(q, k, j, ctl, reg)
    return _feedback_and_clip(x, c, k, j, w, ctl)


@njit(cache=True)
def act_rule(x, c, tables, flags, prev, prev_knot, u):
    """One step of the stateful rule (sticky, progress, knot_query, fallback) from the previous
    step's (controller, knot), the control written into `u`: (dt, controller, covered, knot)."""
    sel, ctl, reg, idx = tables.sel, tables.ctl, tables.reg, tables.idx
    row = np.empty(sel[FEAT].shape[1])
    _feature_row(x, c, sel[FEAT], row)
    k, covered, knot = _rule_select(row, prev, prev_knot, flags, sel, idx)
    w, dt = _control_at(x, c, row, k, knot, flags, sel, ctl, reg)
    u[:] = w
    return dt, k, covered, knot


@njit(cache=True)
def act_at(x, c, tables, flags, k, knot, u):
    """One step on controller k at `knot`, whatever else covers the state (`act_on`): (dt,
    covered by k's own score)."""
    sel, ctl, reg = tables.sel, tables.ctl, tables.reg
    row = np.empty(sel[FEAT].shape[1])
    _feature_row(x, c, sel[FEAT], row)
    covered = score_one(row, k, sel) <= sel[THRESHOLDS][k] + _COVER_TOL
    w, dt = _control_at(x, c, row, k, knot, flags, sel, ctl, reg)
    u[:] = w
    return dt, covered


@njit(cache=True)
def nearest_knot_of(x, c, tables, k):
    """Controller k's knot nearest the state's feature row (first of equals)."""
    sel = tables.sel
    row = np.empty(sel[FEAT].shape[1])
    _feature_row(x, c, sel[FEAT], row)
    return _nearest_knot(row, k, sel)


@njit(cache=True, inline="always")
def _row_sum(v):
    """numpy's sum of a float64 vector (its pairwise summation, the same floats up to 128 terms)."""
    n = v.shape[0]
    if n < 8:
        s = 0.0
        for i in range(n):
            s += v[i]
        return s
    r = v[:8].copy()
    i = 8
    while i + 8 <= n:
        for a in range(8):
            r[a] += v[i + a]
        i += 8
    s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        s += v[i]
        i += 1
    return s


@njit(cache=True, inline="always")
def _add_errors(predicted, x, scale, wrap, errors):
    """errors[i] += sum(((predicted[i] - x) (wrapped) / scale) ** 2): `ReferenceSelection.observe`."""
    dx = x.shape[0]
    t = np.empty(dx)
    for i in range(predicted.shape[0]):
        for j in range(dx):
            d = predicted[i, j] - x[j]
            if wrap[j]:
                d = (d + math.pi) % (2 * math.pi) - math.pi
            d = d / scale[j]
            t[j] = d * d
        errors[i] = errors[i] + _row_sum(t)


@njit(cache=True, inline="always")
def _min_d2(row, k, sel):
    data = sel[DATA]
    best = np.inf
    for i in range(sel[SIZES][k]):
        best = min(best, _d2(row, data, k, i))
    return best


@njit(cache=True, inline="always")
def _in_plan(members, errors, prev):
    """`_select_in_plan`'s member: the current one while none predicts strictly better."""
    best = errors.min()
    for p in range(members.shape[0]):
        if members[p] == prev:
            if errors[p] <= best:
                return members[p]
            break
    return members[np.argmin(errors)]


@njit(cache=True, inline="always")
def _in_library(row, errors, prev, plan_ids, sel):
    """`_select_in_library`'s controller: among the best-predicting controllers (as many as the
    current plan has members, ties by index), the current plan's best while it has one there,
    else the one with the knot nearest the state."""
    if errors.max() - errors.min() <= 1e-12:  # nothing learned yet: keep it
        return prev
    plan = plan_ids[prev]
    n = 0
    for i in range(plan_ids.shape[0]):
        n += plan_ids[i] == plan
    order = np.argsort(errors, kind="mergesort")  # stable, as the reference's
    for r in range(n):
        k = order[r]
        if plan_ids[k] == plan:
            return k if errors[k] < errors[prev] else prev
    k_best, best = order[0], np.inf
    for r in range(n):
        d = _min_d2(row, order[r], sel)
        if d < best:
            best, k_best = d, order[r]
    return k_best


@njit(cache=True)
def act_identify(x, c, tables, flags, mode, prev, prev_knot, members, errors, plan_ids, predicted, scale, u):
    """One step of `identify` after the first: the pending transition's errors added (`predicted`:
    (n, dx) states under each member's parameters, or no rows), the member picked (mode PLAN:
    within `members`; LIBRARY: over every controller, `plan_ids` naming each one's plan), its
    knot (advanced with `progress`), its control into `u`: (dt, controller, covered, knot)."""
    sel, ctl, reg = tables.sel, tables.ctl, tables.reg
    _add_errors(predicted, x, scale, ctl[WRAP], errors)
    row = np.empty(sel[FEAT].shape[1])
    _feature_row(x, c, sel[FEAT], row)
    progress = flags[PROGRESS] == 1
    if mode == PLAN:
        k = _in_plan(members, errors, prev)
        advance = progress and prev_knot >= 0  # members share the plan's knot times
    else:
        k = _in_library(row, errors, prev, plan_ids, sel)
        advance = progress and k == prev
    knot = min(prev_knot + 1, sel[SIZES][k] - 1) if advance else _nearest_knot(row, k, sel)
    covered = score_one(row, k, sel) <= sel[THRESHOLDS][k] + _COVER_TOL
    w, dt = _control_at(x, c, row, k, knot, flags, sel, ctl, reg)
    u[:] = w
    return dt, k, covered, knot


# -- a domain with its own features (`FeatureRowKernel`) whose clip is a box (`ControlBox`) ------
@njit(cache=True)
def row_rule_step(row, prev, prev_knot, flags, tables, n_out, box, w):
    """`toil.compiled.rule_step` over one `StepTables` (its `ctl` unused): the stateful rule on a
    feature row the domain's kernel made, then the clipped feed-forward into `w` (n_out,):
    (controller, covered, knot)."""
    sel, reg, idx = tables.sel, tables.reg, tables.idx
    k, covered, knot = _rule_select(row, prev, prev_knot, flags, sel, idx)
    q = _knot_query_row(row, k, knot, sel, sel[COND_COLS].shape[0]) if flags[KNOT_QUERY] == 1 else row
    w[:] = _rule_feed_forward(q, k, reg, n_out, box)
    return k, covered, knot


@njit(cache=True)
def row_act_at(row, k, knot, flags, tables, n_out, box, w):
    """One step on controller k at `knot` from a feature row (`act_on`), the clipped feed-forward
    into `w`: covered by k's own score."""
    sel, reg = tables.sel, tables.reg
    q = _knot_query_row(row, k, knot, sel, sel[COND_COLS].shape[0]) if flags[KNOT_QUERY] == 1 else row
    w[:] = _rule_feed_forward(q, k, reg, n_out, box)
    return score_one(row, k, sel) <= sel[THRESHOLDS][k] + _COVER_TOL


@njit(cache=True)
def row_nearest_knot(row, tables, k):
    return _nearest_knot(row, k, tables.sel)
