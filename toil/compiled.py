"""The per-step hot path compiled with numba: features, selection (Alg. 2), control, in one call.

`TrajectoryGenerator.act` runs these kernels when its domain describes its hot path (a
`HotPathSpec`, below) and the detector and regressor are kinds the kernels know; otherwise it
runs the reference path (torch MMD + the domain's own methods). Both give the same
controller and the same control (tests/test_compiled.py checks this on many states), and a
generator checks the two against each other on probe states before it uses the kernels.

Selection is exact, with pruning: a controller's score is bounded below by the distance in
the condition columns alone (the speed, in the observable airplane), which costs O(K). A
controller whose bound exceeds its threshold cannot cover the query and is not scored; if
no controller covers it, the least-score one is found by scoring only those whose bound is
not above the best score so far. Ties resolve to the lowest index, as `torch.argmin` does.
The bound is made smaller by 1e-9 (relative) so rounding can never prune a possible pick.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from toil.types import HotPathSpec  # the record lives with the other records; re-exported here

KIND_CODES = {"mmd": 0, "knn": 1}
_COVER_TOL = 1e-12  # the reference path's `score <= threshold + 1e-12`


def find_hot_path_spec(domain) -> HotPathSpec | None:
    if hasattr(domain, "hot_path_spec"):
        return domain.hot_path_spec()
    package = type(domain).__module__.rpartition(".")[0]
    if not package:
        return None
    try:
        module = importlib.import_module(f"{package}.hot_path")
    except ImportError:
        return None
    return module.hot_path_spec(domain) if hasattr(module, "hot_path_spec") else None


_EMPTY_FOREST = (np.zeros((0, 1, 1, 4)), np.zeros((0, 1, 1, 1)), np.zeros(0, np.int64))
_EMPTY_MLP = (np.zeros((0, 1, 1, 1)), np.zeros((0, 1, 1)), np.zeros((0, 1, 0, 1, 1)), np.zeros((0, 1, 0, 1)),
              np.zeros((0, 1, 1, 1)), np.zeros((0, 1, 1)), np.zeros((0, 2, 1)), np.zeros((0, 2, 1)),
              np.zeros(1, np.int64))


# -- kernels ------------------------------------------------------------------------------------
@njit(cache=True)
def _feature_row(x, c, feat, row):
    dx = x.shape[0]
    for i in range(dx):
        row[i] = (x[i] - feat[0, i]) / feat[1, i]
    for i in range(c.shape[0]):
        row[dx + i] = (c[i] - feat[0, dx + i]) / feat[1, dx + i]


@njit(cache=True)
def _d2(row, data, k, i):
    s = 0.0
    for j in range(row.shape[0]):
        t = data[k, i, j] - row[j]
        s += t * t
    return s


@njit(cache=True)
def _score(row, k, data, sizes, kind, gamma, n_nb, gram, buf):
    n = sizes[k]
    if kind == 0:  # Gaussian MMD with its cached Gram term
        m = 0.0
        w = 1.0 / n
        for i in range(n):
            m += math.exp(-gamma * _d2(row, data, k, i)) * w
        v = 1.0 - 2.0 * m + gram[k]
        return math.sqrt(v) if v > 0.0 else 0.0
    kk = min(n_nb, n)  # k-NN distance: the kk-th smallest squared distance
    for i in range(n):
        buf[i] = _d2(row, data, k, i)
    for r in range(kk):
        best = r
        for i in range(r + 1, n):
            if buf[i] < buf[best]:
                best = i
        buf[r], buf[best] = buf[best], buf[r]
    return math.sqrt(buf[kk - 1])


@njit(cache=True)
def _lower_bound(row, k, cond_cols, cond_box, kind, gamma, gram):
    s = 0.0
    for a in range(cond_cols.shape[0]):
        q = row[cond_cols[a]]
        lo, hi = cond_box[0, k, a], cond_box[1, k, a]
        g = lo - q if q < lo else (q - hi if q > hi else 0.0)
        s += g * g
    if kind == 0:
        v = 1.0 - 2.0 * math.exp(-gamma * s) + gram[k]
        lb = math.sqrt(v) if v > 0.0 else 0.0
    else:
        lb = math.sqrt(s)
    return lb - 1e-9 * (1.0 + lb)


@njit(cache=True)
def _select(row, sel):
    feat, data, sizes, det_i, det_f, gram, thr, cond_cols, cond_box = sel
    kind, n_nb, gamma = det_i[0], det_i[1], det_f[0]
    K = sizes.shape[0]
    buf = np.empty(data.shape[1])
    lbs = np.empty(K)
    done = np.zeros(K, dtype=np.bool_)
    best_cov, k_cov, best, k_best = np.inf, -1, np.inf, -1
    for k in range(K):
        lbs[k] = _lower_bound(row, k, cond_cols, cond_box, kind, gamma, gram)
        if lbs[k] <= thr[k] + _COVER_TOL:  # only these can cover the query
            s = _score(row, k, data, sizes, kind, gamma, n_nb, gram, buf)
            done[k] = True
            if s <= thr[k] + _COVER_TOL and s < best_cov:
                best_cov, k_cov = s, k
            if s < best:
                best, k_best = s, k
    if k_cov >= 0:
        return k_cov, True
    for k in range(K):  # none covers: the least score overall, skipping those bounded above it
        if not done[k] and lbs[k] <= best:
            s = _score(row, k, data, sizes, kind, gamma, n_nb, gram, buf)
            if s < best or (s == best and k < k_best):
                best, k_best = s, k
    return k_best, False


@njit(cache=True)
def _nearest_knot(row, k, data, sizes):
    best, j = np.inf, 0
    for i in range(sizes[k]):
        s = _d2(row, data, k, i)
        if s < best:
            best, j = s, i
    return j


@njit(cache=True)
def _feedback_and_clip(x, c, k, j, w, ctl):
    states, ff, horizons, gains, ctrl_i, traj_cond, wrap, bounds, dt_clip = ctl
    dx, du = x.shape[0], w.shape[0] - 1
    if ctrl_i[0] == 1:  # u = w - K_j [x - x_j; c - c*]
        n_fb = ctrl_i[1]
        dz = np.empty(dx + n_fb)
        for i in range(dx):
            d = x[i] - states[k, j, i]
            if wrap[i]:
                d = (d + math.pi) % (2.0 * math.pi) - math.pi
            dz[i] = d
        for i in range(n_fb):
            dz[dx + i] = c[i] - traj_cond[k, i]
        for r in range(du + 1):
            s = 0.0
            for q in range(dx + n_fb):
                s += gains[k, j, r, q] * dz[q]
            w[r] -= s
    u = np.empty(du)
    for i in range(du):
        u[i] = min(max(w[i], bounds[0, i]), bounds[1, i])
    nominal = ff[k, j, du]
    dt = min(max(w[du], dt_clip[0] * nominal), dt_clip[1] * nominal)
    return u, dt


@njit(cache=True)
def _forest_predict(row, k, reg, w):
    nodes, value, depth = reg
    T, n_out = nodes.shape[1], value.shape[3]
    for r in range(n_out):
        w[r] = 0.0
    for t in range(T):
        node = 0
        for _ in range(depth[k]):
            split = nodes[k, t, node]  # (feature, threshold, left, right): one cache line
            xv = np.float64(np.float32(row[int(split[0])]))  # scikit-learn compares in float32
            node = int(split[2]) if xv <= split[1] else int(split[3])
        for r in range(n_out):
            w[r] += value[k, t, node, r]
    for r in range(n_out):
        w[r] /= T


@njit(cache=True)
def _dense(h_in, W, b, act, h_out):
    """h_out = act(h_in @ W + b); the rows of W are contiguous, so the inner loop vectorizes."""
    H = W.shape[1]
    for a in range(H):
        h_out[a] = 0.0
    for i in range(W.shape[0]):
        hi = h_in[i]
        row = W[i]
        for a in range(H):
            h_out[a] += hi * row[a]
    for a in range(H):
        v = h_out[a] + b[a]
        h_out[a] = _tanh(v) if act == 0 else max(v, 0.0)


@njit(cache=True)
def _tanh(v):
    # tanh through one exp: about 3x faster than libm's tanh here, within 1e-16 of np.tanh
    if v > 20.0:
        return 1.0
    if v < -20.0:
        return -1.0
    return 1.0 - 2.0 / (math.exp(2.0 * v) + 1.0)


@njit(cache=True)
def _mlp_predict(row, k, reg, w):
    W0, b0, Wh, bh, Wo, bo, xn, yn, act = reg
    M, d, H = W0.shape[1], W0.shape[2], W0.shape[3]
    L, n_out = Wh.shape[2], Wo.shape[3]
    xs = np.empty(d)
    for i in range(d):
        xs[i] = (row[i] - xn[k, 0, i]) / xn[k, 1, i]
    h, h2 = np.empty(H), np.empty(H)
    for r in range(n_out):
        w[r] = 0.0
    for m in range(M):
        _dense(xs, W0[k, m], b0[k, m], act[0], h)
        for layer in range(L):
            _dense(h, Wh[k, m, layer], bh[k, m, layer], act[0], h2)
            h, h2 = h2, h
        Wout = Wo[k, m]
        for r in range(n_out):
            s = 0.0
            for i in range(H):
                s += h[i] * Wout[i, r]
            w[r] += (s + bo[k, m, r]) * yn[k, 1, r] + yn[k, 0, r]
    for r in range(n_out):
        w[r] /= M


@njit(cache=True)
def _feed_forward(row, k, j, ctl, reg_kind, forest, mlp):
    ff = ctl[1]
    w = ff[k, j].copy()
    if reg_kind == 1:
        _forest_predict(row, k, forest, w)
    elif reg_kind == 2:
        _mlp_predict(row, k, mlp, w)
    return w


@njit(cache=True)
def _act_row(x, c, sel, ctl, reg_kind, forest, mlp):
    row = np.empty(sel[0].shape[1])
    _feature_row(x, c, sel[0], row)
    k, covered = _select(row, sel)
    knot = _nearest_knot(row, k, sel[1], sel[2])
    j = min(knot, ctl[2][k] - 1)
    w = _feed_forward(row, k, j, ctl, reg_kind, forest, mlp)
    u, dt = _feedback_and_clip(x, c, k, j, w, ctl)
    return u, dt, k, covered, knot


# Entry points, one per regressor kind, so a call passes only the arrays it uses (numba's
# dispatch costs about 70 ns per array argument).
@njit(cache=True)
def _act_many(X, C, sel, ctl, reg_kind, forest, mlp):
    B = X.shape[0]
    du = ctl[1].shape[2] - 1
    U, DT = np.empty((B, du)), np.empty(B)
    index, knots = np.empty(B, dtype=np.int64), np.empty(B, dtype=np.int64)
    covered = np.empty(B, dtype=np.bool_)
    for b in range(B):  # the same kernel row by row: each row identical to a single act
        u, dt, k, cov, knot = _act_row(X[b], C[b], sel, ctl, reg_kind, forest, mlp)
        U[b], DT[b], index[b], covered[b], knots[b] = u, dt, k, cov, knot
    return U, DT, index, covered, knots


@njit(cache=True)
def _control(x, c, k, knot, sel, ctl, reg_kind, forest, mlp):
    row = np.empty(sel[0].shape[1])
    _feature_row(x, c, sel[0], row)
    j = min(knot, ctl[2][k] - 1)
    w = _feed_forward(row, k, j, ctl, reg_kind, forest, mlp)
    return _feedback_and_clip(x, c, k, j, w, ctl)


@njit(cache=True)
def act_plain(x, c, sel, ctl):
    return _act_row(x, c, sel, ctl, 0, _EMPTY_FOREST, _EMPTY_MLP)


@njit(cache=True)
def act_forest(x, c, sel, ctl, forest):
    return _act_row(x, c, sel, ctl, 1, forest, _EMPTY_MLP)


@njit(cache=True)
def act_mlp(x, c, sel, ctl, mlp):
    return _act_row(x, c, sel, ctl, 2, _EMPTY_FOREST, mlp)


@njit(cache=True)
def act_many_plain(X, C, sel, ctl):
    return _act_many(X, C, sel, ctl, 0, _EMPTY_FOREST, _EMPTY_MLP)


@njit(cache=True)
def act_many_forest(X, C, sel, ctl, forest):
    return _act_many(X, C, sel, ctl, 1, forest, _EMPTY_MLP)


@njit(cache=True)
def act_many_mlp(X, C, sel, ctl, mlp):
    return _act_many(X, C, sel, ctl, 2, _EMPTY_FOREST, mlp)


@njit(cache=True)
def control_plain(x, c, k, knot, sel, ctl):
    """Feed-forward + feedback + clip for a selection (the benchmark's 'regression' part)."""
    return _control(x, c, k, knot, sel, ctl, 0, _EMPTY_FOREST, _EMPTY_MLP)


@njit(cache=True)
def control_forest(x, c, k, knot, sel, ctl, forest):
    return _control(x, c, k, knot, sel, ctl, 1, forest, _EMPTY_MLP)


@njit(cache=True)
def control_mlp(x, c, k, knot, sel, ctl, mlp):
    return _control(x, c, k, knot, sel, ctl, 2, _EMPTY_FOREST, mlp)


@njit(cache=True)
def select_one(x, c, sel):
    """Features + selection + nearest knot only (the benchmark's 'selection' part)."""
    row = np.empty(sel[0].shape[1])
    _feature_row(x, c, sel[0], row)
    k, covered = _select(row, sel)
    return k, covered, _nearest_knot(row, k, sel[1], sel[2])


@njit(cache=True)
def select_row(row, sel):
    """Selection for a feature row the caller already has (`TrajectoryGenerator.select`)."""
    k, covered = _select(row, sel)
    return k, covered, _nearest_knot(row, k, sel[1], sel[2])


@njit(cache=True)
def score_one(row, k, sel):
    """Controller k's detector score of one feature row."""
    feat, data, sizes, det_i, det_f, gram, thr, cond_cols, cond_box = sel
    buf = np.empty(data.shape[1])
    return _score(row, k, data, sizes, det_i[0], det_f[0], det_i[1], gram, buf)


@njit(cache=True)
def nearest_knot(row, k, sel):
    return _nearest_knot(row, k, sel[1], sel[2])


@njit(cache=True)
def nearest_controller(row, sel):
    """(controller, knot) of the knot nearest the row over all controllers (first of equals)."""
    data, sizes = sel[1], sel[2]
    best, kb, jb = np.inf, 0, 0
    for k in range(sizes.shape[0]):
        for i in range(sizes[k]):
            s = _d2(row, data, k, i)
            if s < best:
                best, kb, jb = s, k, i
    return kb, jb


@njit(cache=True)
def _rule_select(row, prev, prev_knot, flags, sel):
    """The stateful selection rule (`SelectionRule`: sticky, progress, fallback) in one call;
    the same decisions as `TrajectoryGenerator._select_with_rule`. (k, covered, knot)."""
    data, sizes, thr = sel[1], sel[2], sel[6]
    sticky, progress, nearest_fallback = flags[0] == 1, flags[1] == 1, flags[3] == 1
    keep = sticky and 0 <= prev < sizes.shape[0]
    if keep and score_one(row, prev, sel) <= thr[prev] + _COVER_TOL:
        k, covered, base_k, base_knot = prev, True, -1, -1
    else:
        k, covered = _select(row, sel)
        base_k, base_knot = k, _nearest_knot(row, k, data, sizes)
        if keep and not covered:
            k = prev  # none covers: keep the current one
        elif not covered and nearest_fallback:
            k, base_knot = nearest_controller(row, sel)
            base_k = k
    if progress and k == prev:
        knot = min(prev_knot + 1, sizes[k] - 1)
    elif k == base_k:
        knot = base_knot
    else:
        knot = _nearest_knot(row, k, data, sizes)
    return k, covered, knot


@njit(cache=True)
def _knot_query_row(row, k, knot, sel, cond_dim):
    """Controller k's feature row at its knot with the current condition columns."""
    data, sizes = sel[1], sel[2]
    q = data[k, min(knot, sizes[k] - 1)].copy()
    d = q.shape[0]
    for i in range(d - cond_dim, d):
        q[i] = row[i]
    return q


# one entry point per regressor kind, as for act_*: a single kernel taking both regressors'
# tables measured 1.2 ms against 0.4 ms per hand trajectory (its dispatch unboxes every table)
@njit(cache=True)
def _box_clip(w, box):
    """w = [u..., dt] clipped to the domain's box (2, du + 1), as its clip_control does; a box
    with no columns leaves w as it is."""
    for i in range(box.shape[1]):
        w[i] = min(max(w[i], box[0, i]), box[1, i])


@njit(cache=True)
def rule_step_forest(row, prev, prev_knot, flags, sel, forest, n_out, cond_dim, box):
    """Stateful selection + the selected forest's feed-forward (at its knot with `knot_query`),
    clipped to `box` when the domain gives one and there is no feedback to add first."""
    k, covered, knot = _rule_select(row, prev, prev_knot, flags, sel)
    q = _knot_query_row(row, k, knot, sel, cond_dim) if flags[2] == 1 else row
    w = np.zeros(n_out)
    _forest_predict(q, k, forest, w)
    _box_clip(w, box)
    return k, covered, knot, w


@njit(cache=True)
def rule_step_mlp(row, prev, prev_knot, flags, sel, mlp, n_out, cond_dim, box):
    k, covered, knot = _rule_select(row, prev, prev_knot, flags, sel)
    q = _knot_query_row(row, k, knot, sel, cond_dim) if flags[2] == 1 else row
    w = np.zeros(n_out)
    _mlp_predict(q, k, mlp, w)
    _box_clip(w, box)
    return k, covered, knot, w


@njit(cache=True)
def rule_step_plain(row, prev, prev_knot, flags, sel):
    k, covered, knot = _rule_select(row, prev, prev_knot, flags, sel)
    return k, covered, knot, np.zeros(0)


@njit(cache=True)
def predict_forest(row, k, forest, n_out):
    w = np.zeros(n_out)
    _forest_predict(row, k, forest, w)
    return w


@njit(cache=True)
def predict_mlp(row, k, mlp, n_out):
    w = np.zeros(n_out)
    _mlp_predict(row, k, mlp, w)
    return w


_ENTRY_POINTS = {0: (act_plain, act_many_plain, control_plain), 1: (act_forest, act_many_forest, control_forest),
                 2: (act_mlp, act_many_mlp, control_mlp)}


# -- tables: the generator's controllers as padded arrays ---------------------------------------
class NotCompilable(Exception):
    """The generator has a part the kernels do not know; the reference path is used."""


def _compilable_parts(generator):
    """(controllers, stacked detector) of a generator the kernels can serve, or NotCompilable."""
    if not generator.controllers:
        raise NotCompilable("no controllers")
    selector = generator.selector
    if getattr(selector, "kind", None) not in KIND_CODES:
        raise NotCompilable(f"detector kind {getattr(selector, 'kind', None)!r}")
    return generator.controllers, selector


class CompiledPolicy:
    """A generator's controllers as padded arrays, and the kernels that act on them."""

    def __init__(self, generator, spec: HotPathSpec):
        controllers, selector = _compilable_parts(generator)
        domain = generator.domain
        dx = domain.state_dim
        conds = [np.asarray(c.trajectory.condition, float) for c in controllers]
        self.cond_dim = len(conds[0])
        d = dx + self.cond_dim
        if selector.data_np.shape[2] != d:
            raise NotCompilable("features are not [state, condition]")
        self.sel = self._selection_tables(generator, selector, d, dx)
        self.ctl = self._control_tables(generator, spec, dx)
        self.reg_kind, forest, mlp = _regressor_tables(controllers)
        self._reg = ((), (forest,), (mlp,))[self.reg_kind]  # only the arrays its kernels use
        self._act, self._act_many, self._control = _ENTRY_POINTS[self.reg_kind]

    @staticmethod
    def _selection_tables(generator, selector, d, dx):
        scaler = generator.scaler
        feat = np.ascontiguousarray(np.vstack([scaler.mean_, scaler.scale_]), dtype=float)
        data = np.ascontiguousarray(selector.data_np, dtype=float)
        sizes = np.ascontiguousarray(selector.sizes, dtype=np.int64)
        gamma_or_k, gram = selector.kernel_terms()
        kind = KIND_CODES[selector.kind]
        det_i = np.array([kind, int(gamma_or_k) if kind == 1 else 0], dtype=np.int64)
        det_f = np.array([gamma_or_k if kind == 0 else 0.0])
        cond_cols = np.arange(dx, d, dtype=np.int64)  # the condition's feature columns
        box = np.empty((2, len(sizes), len(cond_cols)))
        for k, n in enumerate(sizes):
            box[0, k] = data[k, :n, dx:].min(axis=0)
            box[1, k] = data[k, :n, dx:].max(axis=0)
        thr = np.ascontiguousarray(selector.thresholds, dtype=float)
        return (feat, data, sizes, det_i, det_f, np.ascontiguousarray(gram, float), thr, cond_cols, box)

    @staticmethod
    def _control_tables(generator, spec, dx):
        controllers = generator.controllers
        K = len(controllers)
        n_max = max(c.trajectory.n_knots for c in controllers)
        du = controllers[0].trajectory.controls.shape[1]
        states = np.zeros((K, n_max, dx))
        ff = np.ones((K, n_max - 1, du + 1))
        horizons = np.zeros(K, np.int64)
        has_gains = [c.gains is not None for c in controllers]
        if len(set(has_gains)) > 1 or len({len(c.feedback_params) for c in controllers}) > 1:
            raise NotCompilable("controllers differ in their feedback")
        n_fb = len(controllers[0].feedback_params) if has_gains[0] else 0
        gains = np.zeros((K, n_max - 1, du + 1, dx + n_fb))
        traj_cond = np.zeros((K, max(len(c.trajectory.condition) for c in controllers)))
        for k, c in enumerate(controllers):
            t = c.trajectory
            states[k, :t.n_knots] = t.states
            ff[k, :t.horizon, :du], ff[k, :t.horizon, du] = t.controls, t.durations
            horizons[k] = t.horizon
            traj_cond[k, :len(t.condition)] = t.condition
            if c.gains is not None:
                gains[k, :t.horizon] = c.gains
        wrap = np.zeros(dx, np.bool_)
        wrap[list(spec.wrap_columns)] = True
        bounds = np.array([spec.control_low, spec.control_high], dtype=float).reshape(2, du)
        return (states, ff, horizons, gains, np.array([int(has_gains[0]), n_fb], np.int64), traj_cond, wrap,
                bounds, np.asarray(spec.duration_clip, dtype=float))

    # -- the calls the generator makes ---------------------------------------------------------
    # Inputs are made writable and contiguous: numba compiles one specialization per array
    # flavour, and a read-only input (a Trajectory's states) would otherwise compile a second
    # one inside a timed step.
    def act(self, x, c):
        return self._act(_plain(x), _plain(c), self.sel, self.ctl, *self._reg)

    def act_batch(self, X, C):
        return self._act_many(np.array(X, dtype=float, order="C"), np.array(C, dtype=float, order="C"),
                              self.sel, self.ctl, *self._reg)

    def select(self, x, c):
        return select_one(_plain(x), _plain(c), self.sel)

    def select_row(self, row):
        return select_row(_plain(row), self.sel)

    def control(self, x, c, k, knot):
        return self._control(_plain(x), _plain(c), k, knot, self.sel, self.ctl, *self._reg)


class RowKernels:
    """Compiled selection and feed-forward on feature rows, for any domain's features.

    The full `CompiledPolicy` also compiles the features and the feedback, which needs a
    domain whose features are `[state, condition]` (a `HotPathSpec`). A domain with its own
    features (the hand's: tilt, servo targets, ...) still gets the expensive parts compiled:
    the domain computes the row, these kernels score the controllers (Alg. 2, with the same
    pruning on the condition columns, the last `cond_dim` ones), find the nearest knot and
    evaluate a forest or MLP; the stateful selection variants (sticky / progress) call them.
    """

    def __init__(self, generator):
        controllers, selector = _compilable_parts(generator)
        cond_dim = len(np.atleast_1d(controllers[0].trajectory.condition))
        d = selector.data_np.shape[2]
        self.sel = CompiledPolicy._selection_tables(generator, selector, d, d - cond_dim)
        self.reg_kind, forest, mlp = _regressor_tables(controllers)
        self._reg = (None, forest, mlp)[self.reg_kind]
        self._predict = (None, predict_forest, predict_mlp)[self.reg_kind]
        du = controllers[0].trajectory.controls.shape[1]
        self.n_out = du + 1
        self.cond_dim = cond_dim
        # the domain's own compiled feature row, if it has one (checked against the reference)
        hook = getattr(generator.domain, "feature_row_kernel", None)
        row_fn = hook() if callable(hook) else None
        scaler = generator.scaler
        mean, scale = np.array(scaler.mean_, dtype=float), np.array(scaler.scale_, dtype=float)
        self.feature_row = None if row_fn is None else (lambda x, c: row_fn(x, c, mean, scale))
        # a domain whose clip_control is a box clip may say so (`control_box()`): then, where no
        # controller adds feedback after the feed-forward, the kernel clips and returns (u, dt)
        box = getattr(generator.domain, "control_box", None)
        no_feedback = all(c.gains is None for c in controllers)
        self.box = (np.ascontiguousarray(box(), dtype=float) if callable(box) and no_feedback and self.reg_kind
                    else np.zeros((2, 0)))
        self.clips = self.box.shape[1] > 0
        rule = generator.rule
        self.flags = np.array([int(rule.sticky), int(rule.progress), int(rule.knot_query),
                               int(rule.fallback == "nearest_knot")], np.int64)

    def rule_step(self, row, prev: int, prev_knot: int):
        """(k, covered, knot, feed-forward or None): one step of the stateful rule, compiled; with
        `clips`, the feed-forward is already the clipped [u..., dt]."""
        row = _plain(row)
        if self.reg_kind == 0:
            k, covered, knot, _ = rule_step_plain(row, int(prev), int(prev_knot), self.flags, self.sel)
            return k, covered, knot, None
        step = rule_step_forest if self.reg_kind == 1 else rule_step_mlp
        return step(row, int(prev), int(prev_knot), self.flags, self.sel, self._reg, self.n_out, self.cond_dim,
                    self.box)

    def select_row(self, row):
        return select_row(_plain(row), self.sel)

    def score(self, row, k: int) -> float:
        return score_one(_plain(row), int(k), self.sel)

    def nearest_knot(self, row, k: int) -> int:
        return nearest_knot(_plain(row), int(k), self.sel)

    def predict(self, row, k: int):
        """Controller k's regressor at `row` ([u..., dt]), or None when it has none."""
        if self._predict is None:
            return None
        return self._predict(_plain(row), int(k), self._reg, self.n_out)


def _plain(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    flags = a.flags
    return a if flags.writeable and flags.c_contiguous else np.array(a, order="C")


def _regressor_tables(controllers):
    from toil.learners.forest import RandomForest
    from toil.learners.mlp import MLPEnsemble

    regs = [c.regressor for c in controllers]
    if all(r is None for r in regs):
        return 0, _EMPTY_FOREST, _EMPTY_MLP
    if all(isinstance(r, RandomForest) for r in regs):
        return 1, _forest_tables(regs), _EMPTY_MLP
    if all(isinstance(r, MLPEnsemble) for r in regs):
        return 2, _EMPTY_FOREST, _mlp_tables(regs)
    raise NotCompilable(f"regressors {sorted({type(r).__name__ for r in regs})}")


def _forest_tables(forests):
    arrays = [f.arrays_ for f in forests]
    K = len(arrays)
    T = {a["feature"].shape[0] for a in arrays}
    if len(T) != 1:
        raise NotCompilable("forests of different sizes")
    T = T.pop()
    n = max(a["feature"].shape[1] for a in arrays)
    n_out = arrays[0]["value"].shape[2]
    # a node's split packed in one row (feature and children as exact small floats): a walk
    # touches one cache line per node instead of four, which counts when the tables are cold
    nodes, value = np.zeros((K, T, n, 4)), np.zeros((K, T, n, n_out))
    depth = np.zeros(K, np.int64)
    for k, a in enumerate(arrays):
        m = a["feature"].shape[1]
        nodes[k, :, :m, 0], nodes[k, :, :m, 1] = a["feature"], a["threshold"]
        nodes[k, :, :m, 2], nodes[k, :, :m, 3] = a["left"], a["right"]
        value[k, :, :m] = a["value"]
        depth[k] = int(a["depth"])
    return nodes, value, depth


def _mlp_tables(mlps):
    shapes = {tuple(W.shape for W in m.weights_) for m in mlps}
    if len(shapes) != 1 or len({m.activation for m in mlps}) != 1:
        raise NotCompilable("MLPs of different shapes")
    stack = lambda get: np.ascontiguousarray(np.stack([get(m) for m in mlps]), dtype=float)  # noqa: E731
    W0, b0 = stack(lambda m: m.weights_[0]), stack(lambda m: m.biases_[0])
    M, H = W0.shape[1], W0.shape[3]
    if len(mlps[0].weights_) > 2:
        Wh = stack(lambda m: np.stack(m.weights_[1:-1], axis=1))
        bh = stack(lambda m: np.stack(m.biases_[1:-1], axis=1))
    else:
        Wh, bh = np.zeros((len(mlps), M, 0, H, H)), np.zeros((len(mlps), M, 0, H))
    Wo, bo = stack(lambda m: m.weights_[-1]), stack(lambda m: m.biases_[-1])
    xn = stack(lambda m: np.vstack([m.x_mean_, m.x_scale_]))
    yn = stack(lambda m: np.vstack([m.y_mean_, m.y_scale_]))
    act = np.array([0 if mlps[0].activation == "tanh" else 1], np.int64)
    return W0, b0, Wh, bh, Wo, bo, xn, yn, act
