"""Compiled kernels for the ensemble detector (`detector=ensemble`, toil/detectors/ensemble.py).

The ensemble's score of a feature row against every controller is its random Fourier features
(shared by all plans) times each plan's centred members, the members' root mean square:

    phi   = sqrt(2 / F) cos(row W + b)                (F,)
    s_k   = sqrt(mean_m (phi . members[k, :, m])^2)   (K,)

computed here with numba for all K at once, then Algorithm 2 (the least-score covering
controller, else the least-score one, first of equals) or the stateful rule (sticky / progress /
nearest-knot fallback / knot_query), as `toil.selection.ReferenceSelection` decides them. Nearest
knots, the feed-forward (forest / MLP), feedback and clip are toil.compiled's kernels on the same
tables, so the two classes here serve `toil.policy_paths` exactly as `CompiledPolicy` (the whole
step, a domain with a `HotPathSpec`) and `RowKernels` (any domain's feature rows) do, and are
checked against the reference on probes the same way before they are used.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from toil import compiled as ck
from toil.domain import ControlBox, FeatureRowKernel

_COVER_TOL = 1e-12  # the reference path's `score <= threshold + 1e-12`


class _KnotSets(NamedTuple):
    """What toil.compiled's selection tables read from a stacked detector (its knots only: the
    k-NN kind, whose tables carry no kernel terms); the ensemble's scores are computed here."""

    data_np: np.ndarray
    sizes: np.ndarray
    thresholds: np.ndarray
    kind: str = "knn"

    def kernel_terms(self):
        return 1.0, np.zeros(len(self.sizes))


class EnsembleTables(NamedTuple):
    W: np.ndarray  # (d, F): the random features' frequencies over the bandwidth
    b: np.ndarray  # (F,): their phases
    members: np.ndarray  # (K, F, M): each plan's centred members (score units)
    thresholds: np.ndarray  # (K,)


def ensemble_tables(selector) -> EnsembleTables:
    return EnsembleTables(np.ascontiguousarray(selector.W, dtype=float), np.ascontiguousarray(selector.b, dtype=float),
                          np.ascontiguousarray(selector.members, dtype=float),
                          np.ascontiguousarray(selector.thresholds, dtype=float))


def _knot_tables(controller_set, dx: int) -> ck.SelectionTables:
    sel = controller_set.selector
    scaler = controller_set.scaler
    return ck.stacked_selection_tables(_KnotSets(sel.data_np, sel.sizes, sel.thresholds),
                                       np.vstack([scaler.mean_, scaler.scale_]), dx)


# -- kernels ------------------------------------------------------------------------------------
@njit(cache=True)
def scores(row, ens):
    """(K,) the ensemble's score of `row` against every controller."""
    W, b, members = ens[0], ens[1], ens[2]
    d, F = W.shape
    K, M = members.shape[0], members.shape[2]
    phi = np.empty(F)
    norm = math.sqrt(2.0 / F)
    for f in range(F):
        a = b[f]
        for i in range(d):
            a += row[i] * W[i, f]
        phi[f] = norm * math.cos(a)
    out = np.empty(K)
    acc = np.empty(M)
    for k in range(K):
        acc[:] = 0.0
        for f in range(F):
            p = phi[f]
            for m in range(M):
                acc[m] += p * members[k, f, m]
        s = 0.0
        for m in range(M):
            s += acc[m] * acc[m]
        out[k] = math.sqrt(s / M)
    return out


@njit(cache=True)
def _least(s, thr):
    best_cov, k_cov, best, k_best = np.inf, -1, np.inf, -1
    for k in range(s.shape[0]):
        if s[k] <= thr[k] + _COVER_TOL and s[k] < best_cov:
            best_cov, k_cov = s[k], k
        if s[k] < best:
            best, k_best = s[k], k
    if k_cov >= 0:
        return k_cov, True
    return k_best, False


@njit(cache=True)
def select_row(row, ens, sel):
    """(controller, covered, knot): Algorithm 2 with the ensemble's scores."""
    k, covered = _least(scores(row, ens), ens[3])
    return k, covered, ck.nearest_knot(row, k, sel)


@njit(cache=True)
def rule_select(row, prev, prev_knot, flags, ens, sel):
    """The stateful rule (`ReferenceSelection.select_with_rule`): (k, covered, knot)."""
    thr, sizes = ens[3], sel[ck.SIZES]
    sticky, progress = flags[ck.STICKY] == 1, flags[ck.PROGRESS] == 1
    keep = sticky and 0 <= prev < sizes.shape[0]
    s = scores(row, ens)
    if keep and s[prev] <= thr[prev] + _COVER_TOL:
        k, covered, base_k, base_knot = prev, True, -1, -1
    else:
        k, covered = _least(s, thr)
        base_k, base_knot = k, ck.nearest_knot(row, k, sel)
        if keep and not covered:
            k = prev  # none covers: keep the current one
        elif not covered and flags[ck.NEAREST_FALLBACK] == 1:
            k, base_knot = ck.nearest_controller(row, sel, ())
            base_k = k
    if progress and k == prev:
        knot = min(prev_knot + 1, sizes[k] - 1)
    elif k == base_k:
        knot = base_knot
    else:
        knot = ck.nearest_knot(row, k, sel)
    return k, covered, knot


@njit(cache=True)
def _row(x, c, feat):
    dx = x.shape[0]
    row = np.empty(feat.shape[1])
    for i in range(dx):
        row[i] = (x[i] - feat[0, i]) / feat[1, i]
    for i in range(c.shape[0]):
        row[dx + i] = (c[i] - feat[0, dx + i]) / feat[1, dx + i]
    return row


@njit(cache=True)
def act_one(x, c, ens, sel, ctl, reg):
    """Features + Algorithm 2 + nearest knot + feed-forward + feedback + clip: (u, dt, k, covered, knot)."""
    k, covered, knot = select_row(_row(x, c, sel[ck.FEAT]), ens, sel)
    u, dt = ck.control_one(x, c, k, knot, sel, ctl, reg)
    return u, dt, k, covered, knot


@njit(cache=True)
def act_many(X, C, ens, sel, ctl, reg):
    B = X.shape[0]
    du = ctl[ck.FF].shape[2] - 1
    U, DT = np.empty((B, du)), np.empty(B)
    index, knots = np.empty(B, dtype=np.int64), np.empty(B, dtype=np.int64)
    covered = np.empty(B, dtype=np.bool_)
    for i in range(B):
        u, dt, k, cov, knot = act_one(X[i], C[i], ens, sel, ctl, reg)
        U[i], DT[i], index[i], covered[i], knots[i] = u, dt, k, cov, knot
    return U, DT, index, covered, knots


@njit(cache=True)
def rule_step(row, prev, prev_knot, flags, ens, sel, reg, n_out, cond_dim, box):
    """The stateful rule and the chosen controller's feed-forward (at its knot with knot_query),
    clipped to `box` when it has columns: (k, covered, knot, w); w is zeros without a regressor."""
    k, covered, knot = rule_select(row, prev, prev_knot, flags, ens, sel)
    q = row.copy()
    if flags[ck.KNOT_QUERY] == 1:
        data = sel[ck.DATA]
        j = min(knot, sel[ck.SIZES][k] - 1)
        for i in range(q.shape[0] - cond_dim):
            q[i] = data[k, j, i]
    w = ck.predict(q, k, reg, n_out)
    for i in range(box.shape[1]):
        w[i] = min(max(w[i], box[0, i]), box[1, i])
    return k, covered, knot, w


# -- what toil.policy_paths uses ----------------------------------------------------------------
class EnsembleCompiledPolicy:
    """The whole step compiled (a domain with a `HotPathSpec`, the paper's stateless rule)."""

    index = None
    selection_method = "brute_force"

    def __init__(self, controller_set, spec, index: bool | None = None):
        if controller_set.selector.kind != "ensemble":
            raise ck.NotCompilable("not the ensemble detector")
        controllers = controller_set.controllers
        dx = controller_set.domain.state_dim
        self.cond_dim = len(np.asarray(controllers[0].trajectory.condition, float))
        if controller_set.selector.data_np.shape[2] != dx + self.cond_dim:
            raise ck.NotCompilable("features are not [state, condition]")
        self.tables = _knot_tables(controller_set, dx)
        self.control = ck.control_tables(controller_set, spec, dx)
        self.regressor_kind, self.regressor = ck.regressor_tables(controllers)
        self._ens, self._sel = tuple(ensemble_tables(controller_set.selector)), tuple(self.tables)
        self._ctl, self._reg = tuple(self.control), tuple(self.regressor)
        self._du = self.control.bounds.shape[1]  # what `CompiledPath` reads (the paper's rule only here)

    def with_index(self, index: bool) -> "EnsembleCompiledPolicy":
        return self  # no selection index for these scores: always the brute force

    def act(self, x, c):
        u, dt, k, covered, knot = act_one(ck._plain(x), ck._plain(c), self._ens, self._sel, self._ctl, self._reg)
        return u, dt, k, covered, knot

    def act_batch(self, X, C):
        return act_many(np.array(X, dtype=float, order="C"), np.array(C, dtype=float, order="C"),
                        self._ens, self._sel, self._ctl, self._reg)

    def select_row(self, row):
        return select_row(ck._plain(row), self._ens, self._sel)

    def select(self, x, c):
        return self.select_row(_row(ck._plain(x), ck._plain(c), self.tables.feat))

    def control_at(self, x, c, k, knot):
        return ck.control_one(ck._plain(x), ck._plain(c), int(k), int(knot), self._sel, self._ctl, self._reg)


class EnsembleRowKernels:
    """Compiled selection (the paper's rule or the stateful one) and feed-forward on feature rows."""

    index = None
    selection_method = "brute_force"

    def __init__(self, controller_set, rule, index: bool | None = None):
        if controller_set.selector.kind != "ensemble":
            raise ck.NotCompilable("not the ensemble detector")
        controllers = controller_set.controllers
        domain = controller_set.domain
        self.cond_dim = cond_dim = len(np.atleast_1d(controllers[0].trajectory.condition))
        d = controller_set.selector.data_np.shape[2]
        self.tables = _knot_tables(controller_set, d - cond_dim)
        self.regressor_kind, self.regressor = ck.regressor_tables(controllers)
        self._ens, self._sel, self._reg = tuple(ensemble_tables(controller_set.selector)), tuple(self.tables), \
            tuple(self.regressor)
        self.n_out = controllers[0].trajectory.controls.shape[1] + 1
        row_fn = domain.feature_row_kernel() if isinstance(domain, FeatureRowKernel) else None
        scaler = controller_set.scaler
        mean, scale = np.array(scaler.mean_, dtype=float), np.array(scaler.scale_, dtype=float)
        self.feature_row = None if row_fn is None else (lambda x, c: row_fn(x, c, mean, scale))
        no_feedback = all(c.gains is None for c in controllers)
        self.box = (np.ascontiguousarray(domain.control_box(), dtype=float)
                    if isinstance(domain, ControlBox) and no_feedback and self.regressor_kind else np.zeros((2, 0)))
        self.clips = self.box.shape[1] > 0
        self.flags = np.array(ck.RuleFlags(sticky=int(rule.sticky), progress=int(rule.progress),
                                           knot_query=int(rule.knot_query),
                                           nearest_fallback=int(rule.fallback == "nearest_knot")), np.int64)

    def with_index(self, index: bool) -> "EnsembleRowKernels":
        return self

    def nearest_controller(self, row):
        return ck.nearest_controller(ck._plain(row), self._sel, ())

    def rule_step(self, row, prev: int, prev_knot: int):
        k, covered, knot, w = rule_step(ck._plain(row), int(prev), int(prev_knot), self.flags, self._ens, self._sel,
                                        self._reg, self.n_out, self.cond_dim, self.box)
        return k, covered, knot, (w if self.regressor_kind else None)

    def select_row(self, row):
        return select_row(ck._plain(row), self._ens, self._sel)

    def score(self, row, k: int) -> float:
        return float(scores(ck._plain(row), self._ens)[int(k)])

    def nearest_knot(self, row, k: int) -> int:
        return ck.nearest_knot(ck._plain(row), int(k), self._sel)

    def predict(self, row, k: int):
        if not self.regressor_kind:
            return None
        return ck.predict(ck._plain(row), int(k), self._reg, self.n_out)
