"""The per-step hot path compiled with numba: features, selection (Alg. 2), control, in one call.

A generator's policy path (toil/policy_paths.py) runs these kernels when its domain describes
its hot path (the `HotPath` capability: a `HotPathSpec`) and the detector and regressor are
kinds the kernels know; otherwise the row kernels (`RowKernels`: any domain's feature rows)
or the reference path (torch MMD + the domain's own methods). All give the same controller
and the same control (tests/test_compiled.py checks this on many states), and a generator
checks the kernels against the reference on probe states before it uses them.

Selection is exact, with pruning: a controller's score is bounded below by the distance in
the condition columns alone (e.g. a single observed parameter), which costs O(K). A
controller whose bound exceeds its threshold cannot cover the query and is not scored; if
no controller covers it, the least-score one is found by scoring only those whose bound is
not above the best score so far. Ties resolve to the lowest index, as `torch.argmin` does.
The bound is made smaller by 1e-9 (relative) so rounding can never prune a possible pick.

The kernels' tables are named records (`SelectionTables`, `ControlTables`, `ForestTables`,
`MLPTables`). They reach numba as plain tuples (`tuple(record)`, made once when the tables
are built): numba types a NamedTuple argument in Python on every call, which costs more than
a whole step, while a plain tuple is typed by its C fast path. Inside the kernels a field is
read by its name's index (`sel[THRESHOLDS]`, the constants below, derived from the records).
One entry point serves every regressor kind: `reg` is `()` (none), a forest's or an MLP's
table tuple, and numba compiles one specialization per kind (`_predict_into`).
The per-step call (`CompiledPolicy.act`) goes further: even on its C fast path the dispatcher
checks the type of every array in the tuples at every call, so the four tuples travel in one
`StepTables` (a structref, one pointer) and the step calls its compiled specialization directly
(`_direct`), with inputs made the exact vectors it was compiled for. Inside the step the
helpers are inlined (`inline="always"`): a call between compiled functions passes each array as
a struct by value and counts its references, which cost more than a bound over a node's hull.
The index search also asks the CPU to fetch a node's boxes when it enters the heap and a leaf's
knots before they are scored (`_prefetch`), since a new task's first step finds them out of cache.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, typeof, types
from numba.core import cgutils
from numba.experimental import structref
from numba.extending import intrinsic, overload

from toil.domain import ControlBox, FeatureRowKernel, HotPath
from toil.selection_index import INDEX_MIN_CONTROLLERS, build_selection_index
from toil.types import HotPathSpec  # the record lives with the other records; re-exported here

KIND_CODES = {"mmd": 0, "knn": 1}
_COVER_TOL = 1e-12  # the reference path's `score <= threshold + 1e-12`
# a bound's squared MMD is lowered by this before its square root: rounding in 1 - 2 m + G is
# far smaller, and near a score of 0 a relative slack on the root alone would not cover it
_SQUARED_SLACK = 1e-12
# a kernel value exp(-x) with x >= _FAR is bounded by _EXP_FAR (>= exp(-_FAR)) without an exp
_FAR = 30.0
_EXP_FAR = math.exp(-_FAR) * (1.0 + 1e-9)
# exp(-x) is exactly 0.0 in float64 for x at least this (it underflows below the least subnormal)
_EXP_ZERO = 746.0
# a warm-start leaf whose kernel-mean bound is at most this has every knot that far from the row
_FAR_LEAF = 2.0 * _EXP_FAR


def find_hot_path_spec(domain) -> HotPathSpec | None:
    """The domain's `HotPathSpec` where it offers the `HotPath` capability, else None."""
    return domain.hot_path_spec() if isinstance(domain, HotPath) else None


# -- the tables: named records ----------------------------------------------------------------
class SelectionTables(NamedTuple):
    """What selection reads: the scaler, every controller's knots and its detector's terms."""

    feat: np.ndarray  # (2, d): the scaler's mean and scale
    data: np.ndarray  # (K, n_max, d): standardized knot features, padded
    sizes: np.ndarray  # (K,) int64: knots per controller
    kind: int  # KIND_CODES: 0 Gaussian MMD, 1 k-NN distance
    n_neighbors: int  # k-NN: the k (0 for MMD)
    gamma: float  # MMD: the kernel's 1 / (2 h^2) (0 for k-NN)
    gram: np.ndarray  # (K,): MMD's cached Gram term per controller
    thresholds: np.ndarray  # (K,): the coverage threshold per controller
    cond_cols: np.ndarray  # (n_c,) int64: the condition's feature columns
    cond_box: np.ndarray  # (2, K, n_c): each controller's [min; max] over its knots' condition columns


class ControlTables(NamedTuple):
    """What the control after a selection reads: plans, gains, the domain's clip."""

    states: np.ndarray  # (K, n_max, dx): knot states
    ff: np.ndarray  # (K, n_max - 1, du + 1): nominal [u..., dt] per knot interval
    horizons: np.ndarray  # (K,) int64: knot intervals per plan
    gains: np.ndarray  # (K, n_max - 1, du + 1, dx + n_fb): TVLQR gains (zeros without feedback)
    has_gains: int  # 1: u = w - K_j [x - x_j; c - c*]
    n_fb: int  # feedback parameters (the first n_fb condition entries)
    traj_cond: np.ndarray  # (K, dc): each plan's condition
    wrap: np.ndarray  # (dx,) bool: state columns wrapped to [-pi, pi) in the difference
    bounds: np.ndarray  # (2, du): the control box
    dt_clip: np.ndarray  # (2,): duration clip, times the knot's nominal duration
    norm_bound: float  # radius of the control's Euclidean ball after the box (inf: none)


class ForestTables(NamedTuple):
    """Every controller's random forest, its trees padded to one size."""

    nodes: np.ndarray  # (K, T, n, 4): (feature, threshold, left, right) per node
    value: np.ndarray  # (K, T, n, n_out)
    depth: np.ndarray  # (K,) int64


class MLPTables(NamedTuple):
    """Every controller's MLP ensemble (members stacked)."""

    W0: np.ndarray  # (K, M, d, H)
    b0: np.ndarray  # (K, M, H)
    Wh: np.ndarray  # (K, M, L, H, H)
    bh: np.ndarray  # (K, M, L, H)
    Wo: np.ndarray  # (K, M, H, n_out)
    bo: np.ndarray  # (K, M, n_out)
    xn: np.ndarray  # (K, 2, d): input mean, scale
    yn: np.ndarray  # (K, 2, n_out): output mean, scale
    act: np.ndarray  # (1,) int64: 0 tanh, 1 relu


class RuleFlags(NamedTuple):
    """The stateful rule's switches (`SelectionRule`), as the kernels read them."""

    sticky: int
    progress: int
    knot_query: int
    nearest_fallback: int


def rule_flags(rule) -> np.ndarray:
    """A `SelectionRule`'s switches as the kernels read them: `RuleFlags` as an int64 vector."""
    return np.array(RuleFlags(sticky=int(rule.sticky), progress=int(rule.progress), knot_query=int(rule.knot_query),
                              nearest_fallback=int(rule.fallback == "nearest_knot")), np.int64)


# field indices the kernels read by name (numba folds module-level ints into constants)
FEAT, DATA, SIZES, KIND, N_NEIGHBORS, GAMMA, GRAM, THRESHOLDS, COND_COLS, COND_BOX = (
    SelectionTables._fields.index(f) for f in SelectionTables._fields)
STATES, FF, HORIZONS, GAINS, HAS_GAINS, N_FB, TRAJ_COND, WRAP, BOUNDS, DT_CLIP, NORM_BOUND = (
    ControlTables._fields.index(f) for f in ControlTables._fields)
STICKY, PROGRESS, KNOT_QUERY, NEAREST_FALLBACK = (RuleFlags._fields.index(f) for f in RuleFlags._fields)
NO_REGRESSOR = ()
_N_FOREST, _N_MLP = len(ForestTables._fields), len(MLPTables._fields)


# -- one step's tables as one compiled object ---------------------------------------------------
@structref.register
class StepTablesType(types.StructRef):
    """numba's type of a `StepTables`."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class StepTables(structref.StructRefProxy):
    """The four table tuples a step reads (selection, control, regressor, index) in one compiled
    object, made once per policy. A call with the tuples has numba type-check each of their
    twenty-odd arrays and unbox it, which costs more than the selection of a typical step; this
    object is one pointer to pass, and `_direct` skips the type check altogether."""

    def __new__(cls, sel, ctl, reg, idx):
        return _new_step_tables(sel, ctl, reg, idx)  # cached, unlike structref's own constructor


structref.define_proxy(StepTables, StepTablesType, ["sel", "ctl", "reg", "idx"])


@njit(cache=True)
def _new_step_tables(sel, ctl, reg, idx):
    return StepTables(sel, ctl, reg, idx)


def _direct(dispatcher, *args):
    """The compiled specialization of `dispatcher` for exactly these arguments' types (compiled or
    loaded from the cache now), called without the dispatcher's per-call type check. Its callers
    pass arguments of those types only: float64 vectors made by `_plain`, the same tables."""
    return dispatcher.compile(tuple(typeof(a) for a in args))


@intrinsic
def _prefetch(typingctx, arr, start, nbytes):
    """Ask the CPU to fetch the cache lines of `arr`'s bytes [start, start + nbytes) (from its data
    pointer) ahead of their use; a hint only: it changes no value and never faults."""
    if not isinstance(arr, types.Array):
        return None
    sig = types.void(arr, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        data = builder.bitcast(context.make_array(signature.args[0])(context, builder, args[0]).data, cgutils.voidptr_t)
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [cgutils.voidptr_t, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch." + cgutils.voidptr_t.intrinsic_name)
        start, nbytes = args[1], args[2]
        with cgutils.for_range_slice(builder, start, builder.add(start, nbytes), ir.Constant(start.type, 64)) as (off, _):
            # read access, high temporal locality, data cache
            builder.call(fn, [builder.gep(data, [off]), ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()
    return sig, codegen


# -- kernels ------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _feature_row(x, c, feat, row):
    dx = x.shape[0]
    for i in range(dx):
        row[i] = (x[i] - feat[0, i]) / feat[1, i]
    for i in range(c.shape[0]):
        row[dx + i] = (c[i] - feat[0, dx + i]) / feat[1, dx + i]


@njit(cache=True, inline="always")
def _d2(row, data, k, i):
    s = 0.0
    for j in range(row.shape[0]):
        t = data[k, i, j] - row[j]
        s += t * t
    return s


@njit(cache=True, inline="always")
def _score(row, k, sel, buf):
    data, sizes, gram = sel[DATA], sel[SIZES], sel[GRAM]
    n = sizes[k]
    if sel[KIND] == 0:  # Gaussian MMD with its cached Gram term
        gamma = sel[GAMMA]
        m = 0.0
        w = 1.0 / n
        for i in range(n):
            x = gamma * _d2(row, data, k, i)
            if x < _EXP_ZERO:  # beyond it exp(-x) is exactly 0.0 (and its slow path costs 4x)
                m += math.exp(-x) * w
        v = 1.0 - 2.0 * m + gram[k]
        return math.sqrt(v) if v > 0.0 else 0.0
    kk = min(sel[N_NEIGHBORS], n)  # k-NN distance: the kk-th smallest squared distance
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
def _lower_bound(row, k, sel):
    cond_cols, cond_box = sel[COND_COLS], sel[COND_BOX]
    s = 0.0
    for a in range(cond_cols.shape[0]):
        q = row[cond_cols[a]]
        lo, hi = cond_box[0, k, a], cond_box[1, k, a]
        g = lo - q if q < lo else (q - hi if q > hi else 0.0)
        s += g * g
    if sel[KIND] == 0:
        v = 1.0 - 2.0 * math.exp(-sel[GAMMA] * s) + sel[GRAM][k] - _SQUARED_SLACK
        lb = math.sqrt(v) if v > 0.0 else 0.0
    else:
        lb = math.sqrt(s)
    return lb - 1e-9 * (1.0 + lb)


@njit(cache=True, inline="always")
def _select(row, sel):
    thr, sizes = sel[THRESHOLDS], sel[SIZES]
    K = sizes.shape[0]
    buf = np.empty(sel[DATA].shape[1])
    lbs = np.empty(K)
    done = np.zeros(K, dtype=np.bool_)
    best_cov, k_cov, best, k_best = np.inf, -1, np.inf, -1
    for k in range(K):
        lbs[k] = _lower_bound(row, k, sel)
        if lbs[k] <= thr[k] + _COVER_TOL:  # only these can cover the query
            s = _score(row, k, sel, buf)
            done[k] = True
            if s <= thr[k] + _COVER_TOL and s < best_cov:
                best_cov, k_cov = s, k
            if s < best:
                best, k_best = s, k
    if k_cov >= 0:
        return k_cov, True
    for k in range(K):  # none covers: the least score overall, skipping those bounded above it
        if not done[k] and lbs[k] <= best:
            s = _score(row, k, sel, buf)
            if s < best or (s == best and k < k_best):
                best, k_best = s, k
    return k_best, False


@njit(cache=True, inline="always")
def _nearest_knot(row, k, sel):
    data = sel[DATA]
    best, j = np.inf, 0
    for i in range(sel[SIZES][k]):
        s = _d2(row, data, k, i)
        if s < best:
            best, j = s, i
    return j


# -- the indexed selection (toil/selection_index.py builds the tree) --------------------------
@njit(cache=True, inline="always")
def _heap_push(keys, items, n, key, node, upper, cover):
    """Push onto the binary min-heap of `keys` (capacity,) and `items` (capacity, 3): node,
    upper bound, may cover; a full heap is doubled. (keys, items, new size)."""
    if n == keys.shape[0]:
        grown_keys, grown_items = np.empty(2 * n), np.empty((2 * n, 3))
        grown_keys[:n], grown_items[:n] = keys, items
        keys, items = grown_keys, grown_items
    i = n
    while i > 0:  # sift up: move parents down into the hole, then fill it once
        parent = (i - 1) >> 1
        if keys[parent] <= key:
            break
        keys[i] = keys[parent]
        items[i, 0], items[i, 1], items[i, 2] = items[parent, 0], items[parent, 1], items[parent, 2]
        i = parent
    keys[i] = key
    items[i, 0], items[i, 1], items[i, 2] = node, upper, cover
    return keys, items, n + 1


@njit(cache=True, inline="always")
def _heap_pop(keys, items, n):
    """(key, node, upper bound, may cover, new size) of the least key."""
    key, node, upper, cover = keys[0], int(items[0, 0]), items[0, 1], items[0, 2] > 0.5
    n -= 1
    last, l0, l1, l2 = keys[n], items[n, 0], items[n, 1], items[n, 2]
    i = 0
    while True:  # sift the last entry down from the root
        a = 2 * i + 1
        if a >= n:
            break
        if a + 1 < n and keys[a + 1] < keys[a]:
            a += 1
        if keys[a] >= last:
            break
        keys[i] = keys[a]
        items[i, 0], items[i, 1], items[i, 2] = items[a, 0], items[a, 1], items[a, 2]
        i = a
    keys[i] = last
    items[i, 0], items[i, 1], items[i, 2] = l0, l1, l2
    return key, node, upper, cover, n


@njit(cache=True, inline="always")
def _box_d2(row, node, n, boxes, out):
    """out[i] = squared distance from the row to the box of knot position i < n of a node
    (float32 corners rounded outward when the index was built: never farther than the knots)."""
    for i in range(n):
        out[i] = 0.0
    for j in range(row.shape[0]):  # positions innermost: contiguous, so the loop vectorizes
        q = row[j]
        lo, hi = boxes[node, j, 0], boxes[node, j, 1]
        for i in range(n):
            g = max(lo[i] - q, q - hi[i], 0.0)
            out[i] += g * g


@njit(cache=True, inline="always")
def _node_bound(row, node, nodes, boxes, terms, kind, gamma, n_neighbors, buf):
    """(lower bound on a score in the node, its kernel-mean upper bound (MMD; 0 for k-NN),
    whether some controller of the node may cover the row)."""
    n_min, n_max = nodes[node, 4], nodes[node, 5]
    _box_d2(row, node, n_max, boxes, buf)
    if kind == 0:
        total = 0.0
        if n_min == n_max:
            # most positions are far: their kernel bound is a constant above it, counted apart
            n_near = 0
            for i in range(n_max):
                x = gamma * buf[i]
                buf[n_near] = x
                n_near += x < _FAR
            total = (n_max - n_near) * _EXP_FAR
            for i in range(n_near):
                total += math.exp(-buf[i])
            upper = total / n_max
        else:
            upper = 0.0
            for i in range(n_max):
                x = gamma * buf[i]
                total += math.exp(-x) if x < _FAR else _EXP_FAR
                if i + 1 >= n_min:  # a controller with i + 1 knots: its mean is at most this
                    upper = max(upper, total / (i + 1))
        # 1 - 2 U + G_k <= t_k^2 for some k: the node keeps min(G_k - t_k^2)
        cover = 1.0 - 2.0 * upper + terms[node, 1] - _SQUARED_SLACK <= 0.0
        return _mmd_lower(upper, terms[node, 0]), upper, cover
    kk = min(n_neighbors, n_min)  # k-NN: the kk-th smallest box distance
    for r in range(kk):
        best = r
        for i in range(r + 1, n_max):
            if buf[i] < buf[best]:
                best = i
        buf[r], buf[best] = buf[best], buf[r]
    lb = math.sqrt(buf[kk - 1]) * (1.0 - 1e-9)
    return lb, 0.0, lb <= terms[node, 2]


@njit(cache=True, inline="always")
def _hull_bound(row, node, hull, terms, kind, gamma):
    """`_node_bound` from the node's hull (the box of all its knots, one per column): every knot is
    at least that far from the row, so a bound as valid as the node's own and cheaper (one
    distance, one exponential), though looser; the same (lower bound, kernel-mean upper bound,
    may cover)."""
    s = 0.0
    for j in range(row.shape[0]):
        q = row[j]
        g = max(hull[node, j, 0] - q, q - hull[node, j, 1], 0.0)
        s += g * g
    if kind == 0:
        upper = math.exp(-gamma * s) if gamma * s < _EXP_ZERO else 0.0
        cover = 1.0 - 2.0 * upper + terms[node, 1] - _SQUARED_SLACK <= 0.0
        return _mmd_lower(upper, terms[node, 0]), upper, cover
    lb = math.sqrt(s) * (1.0 - 1e-9)
    return lb, 0.0, lb <= terms[node, 2]


@njit(cache=True, inline="always")
def _push_lazily(row, node, hull, terms, kind, gamma, found, keys, items, n):
    """Push the node keyed by its hull's bound, as `-node - 1` (its own bound is computed when it
    is popped, so a node the search never reaches costs one hull bound), unless that bound rules
    it out already."""
    lb, upper, cov = _hull_bound(row, node, hull, terms, kind, gamma)
    if (cov and lb <= found[0]) or (found[4] < 0.5 and lb <= found[2]):
        return _heap_push(keys, items, n, lb, -node - 1, upper, cov)
    return keys, items, n


@njit(cache=True, inline="always")
def _mmd_lower(upper, gram):
    v = 1.0 - 2.0 * upper + gram - _SQUARED_SLACK
    return (math.sqrt(v) if v > 0.0 else 0.0) * (1.0 - 1e-9)


@njit(cache=True, inline="always")
def _score_leaf(row, node, key, upper, sel, nodes, order, buf, found):
    """Score the leaf's controllers that its bound does not rule out; `found` (5,) holds the
    search's least covering score, its position in `order`, the least score, its position, and
    whether one covers; updated in place (ties: the lowest controller index)."""
    thr, gram = sel[THRESHOLDS], sel[GRAM]
    kind = sel[KIND]
    best_cov, best = found[0], found[2]
    k_cov = order[int(found[1])] if found[4] > 0.5 else -1
    k_best = order[int(found[3])] if found[3] >= 0.0 else -1
    data = sel[DATA]
    for p in range(nodes[node, 0], nodes[node, 1]):  # the members' knots, all in flight at once
        _prefetch(data, order[p] * data.strides[0], data.strides[0])
    for p in range(nodes[node, 0], nodes[node, 1]):
        k = order[p]
        lb_k = _mmd_lower(upper, gram[k]) if kind == 0 else key
        cov = lb_k <= thr[k] + _COVER_TOL
        if not ((cov and lb_k <= best_cov) or (k_cov < 0 and lb_k <= best)):
            continue
        s = _score(row, k, sel, buf)
        if s < best or (s == best and k < k_best):
            best, k_best = s, k
            found[2], found[3] = s, p
        if s <= thr[k] + _COVER_TOL and (s < best_cov or (s == best_cov and k < k_cov)):
            best_cov, k_cov = s, k
            found[0], found[1], found[4] = s, p, 1.0


@njit(cache=True, inline="always")
def _select_indexed(row, sel, idx):
    """`_select` by best-first search over the tree: the same (k, covered), ties included.

    One search serves both of Algorithm 2's cases: until a covering controller is found, a
    node is opened if it may cover the row or may hold a score not above the least found;
    after, only if it may cover with a score not above the least covering one.

    It starts at the leaf of the last choice (`SelectionIndex.state`): consecutive steps
    mostly choose the same controller or a neighbour, and the leaf's siblings on the way up
    to the root (one bound per level, where starting at the root costs two) hold every other
    controller, so the heap holds the whole library from the start and the search stays
    exact whatever the start; the start only changes how soon the best is found. A start leaf
    whose bound shows all its knots kernel-far from the row (a jump to a new task) is dropped
    for the root, as its siblings' bounds would be computed for nothing."""
    nodes, order, boxes, terms, hull, state = idx[0], idx[1], idx[2], idx[3], idx[4], idx[5]
    kind, gamma, n_neighbors = sel[KIND], sel[GAMMA], sel[N_NEIGHBORS]
    K = order.shape[0]
    keys, items = np.empty(64), np.empty((64, 3))
    buf = np.empty(max(sel[DATA].shape[1], boxes.shape[3]))
    path = np.empty(64, np.int64)  # a balanced tree: depth <= log2(K) + 1
    start, depth = 0, 0
    last = state[0]
    if 0 <= last < K:  # descend to the leaf holding that position, remembering the way
        while nodes[start, 2] >= 0:
            path[depth] = start
            depth += 1
            left = nodes[start, 2]
            start = left if last < nodes[left, 1] else nodes[start, 3]
    lb, upper, cov = _node_bound(row, start, nodes, boxes, terms, kind, gamma, n_neighbors, buf)
    if kind == 0 and depth > 0 and upper <= _FAR_LEAF:
        # every knot of that leaf is kernel-far from the row (a jump: a new task): its siblings
        # on the way up would be bounded for nothing, the root's descent finds the region
        start, depth = 0, 0
        lb, upper, cov = _node_bound(row, start, nodes, boxes, terms, kind, gamma, n_neighbors, buf)
    found = np.array([np.inf, -1.0, np.inf, -1.0, 0.0])  # see `_score_leaf`
    n = 0
    if nodes[start, 2] < 0:  # the start leaf first: its scores prune its siblings as they come
        _score_leaf(row, start, lb, upper, sel, nodes, order, buf, found)
    else:
        keys, items, n = _heap_push(keys, items, 0, lb, start, upper, cov)
    child = start
    for a in range(depth - 1, -1, -1):
        parent = path[a]
        sibling = nodes[parent, 2] if nodes[parent, 3] == child else nodes[parent, 3]
        n0 = n
        keys, items, n = _push_lazily(row, sibling, hull, terms, kind, gamma, found, keys, items, n)
        if n > n0:
            _prefetch(boxes, sibling * boxes.strides[0], boxes.strides[0])
        child = parent
    while n > 0:
        key, code, upper, node_covers, n = _heap_pop(keys, items, n)
        if found[4] > 0.5:
            if key > found[0]:
                break  # every node left is bounded above the least covering score
            if not node_covers:
                continue
        elif key > found[2] and not node_covers:
            continue
        if code < 0:  # pushed with its hull's bound: now its own, which may rule it out
            code = -code - 1
            key, upper, node_covers = _node_bound(row, code, nodes, boxes, terms, kind, gamma, n_neighbors, buf)
            if not ((node_covers and key <= found[0]) or (found[4] < 0.5 and key <= found[2])):
                continue
            if n > 0 and key > keys[0]:  # no longer the least: back into the heap
                keys, items, n = _heap_push(keys, items, n, key, code, upper, node_covers)
                continue
        left = nodes[code, 2]
        if left < 0:
            _score_leaf(row, code, key, upper, sel, nodes, order, buf, found)
            continue
        for child in (left, nodes[code, 3]):
            n0 = n
            keys, items, n = _push_lazily(row, child, hull, terms, kind, gamma, found, keys, items, n)
            if n > n0:  # in the heap: its boxes will be read when it comes out
                _prefetch(boxes, child * boxes.strides[0], boxes.strides[0])
    covered = found[4] > 0.5
    p = int(found[1]) if covered else int(found[3])
    state[0] = p
    return order[p], covered


@njit(cache=True)
def _nearest_controller_indexed(row, sel, idx):
    """`nearest_controller` by best-first search on the envelopes' box distances."""
    nodes, order, boxes = idx[0], idx[1], idx[2]
    data = sel[DATA]
    keys, items = np.empty(64), np.empty((64, 3))
    buf = np.empty(boxes.shape[3])
    best, kb, jb = np.inf, 0, 0
    keys, items, n = _heap_push(keys, items, 0, 0.0, 0, 0.0, 0.0)
    while n > 0:
        key, node, _, _, n = _heap_pop(keys, items, n)
        if key > best:
            break
        left = nodes[node, 2]
        if left < 0:
            for p in range(nodes[node, 0], nodes[node, 1]):
                k = order[p]
                for i in range(sel[SIZES][k]):
                    s = _d2(row, data, k, i)
                    if s < best or (s == best and (k < kb or (k == kb and i < jb))):
                        best, kb, jb = s, k, i
            continue
        for child in (left, nodes[node, 3]):
            _box_d2(row, child, nodes[child, 5], boxes, buf)
            lb = np.inf
            for i in range(nodes[child, 5]):
                lb = min(lb, buf[i])
            lb *= 1.0 - 1e-12
            if lb <= best:
                keys, items, n = _heap_push(keys, items, n, lb, child, 0.0, 0.0)
    return kb, jb


# Every function numba compiles here has its own qualified name, so that its name and argument
# types determine its body: a cached library names a callee by qualname, argument types and a
# per-process counter, and two bodies under one such name in two cache files (a factory's
# closures, compiled by two processes, cache=True) link as one, so the wrong one runs (numba
# issue #10486; tests/test_compiled.py::test_cached_dispatch_kernels_never_swap_bodies).
def _select_any(row, sel, idx):
    """(k, covered): `_select(row, sel)` when `idx` is `()`, else `_select_indexed(row, sel, idx)`;
    chosen by idx's type when compiling, one specialization each."""
    raise NotImplementedError("a numba overload: called from compiled code only")


@overload(_select_any)
def _select_any_kind(row, sel, idx):
    if not isinstance(idx, types.BaseTuple):
        return None
    if len(idx) == 0:
        def select_brute_force(row, sel, idx):
            return _select(row, sel)
        return select_brute_force

    def select_by_index(row, sel, idx):
        return _select_indexed(row, sel, idx)
    return select_by_index


@njit(cache=True, inline="always")
def _feedback_and_clip(x, c, k, j, w, ctl):
    dx, du = x.shape[0], w.shape[0] - 1
    if ctl[HAS_GAINS] == 1:  # u = w - K_j [x - x_j; c - c*]
        states, gains, traj_cond, wrap = ctl[STATES], ctl[GAINS], ctl[TRAJ_COND], ctl[WRAP]
        n_fb = ctl[N_FB]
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
    bounds, dt_clip = ctl[BOUNDS], ctl[DT_CLIP]
    u = np.empty(du)
    for i in range(du):
        u[i] = min(max(w[i], bounds[0, i]), bounds[1, i])
    radius = ctl[NORM_BOUND]
    if radius < np.inf:  # a norm-bounded control: scaled into the ball after the box
        n2 = 0.0
        for i in range(du):
            n2 += u[i] * u[i]
        norm = math.sqrt(n2)
        if norm > radius:
            for i in range(du):
                u[i] *= radius / norm
    nominal = ctl[FF][k, j, du]
    dt = min(max(w[du], dt_clip[0] * nominal), dt_clip[1] * nominal)
    return u, dt


@njit(cache=True, inline="always")
def _forest_predict(row, k, reg, w):
    nodes, value, depth = reg  # ForestTables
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
    W0, b0, Wh, bh, Wo, bo, xn, yn, act = reg  # MLPTables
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




def _predict_into(row, k, reg, w):
    """w = controller k's regressor at `row` (compiled per regressor kind; none leaves w)."""
    raise NotImplementedError("a numba overload: called from compiled code only")


@overload(_predict_into)
def _predict_into_kind(row, k, reg, w):
    if not isinstance(reg, types.BaseTuple):
        return None
    if len(reg) == 0:
        def predict_none(row, k, reg, w):
            return None
        return predict_none
    if len(reg) == _N_FOREST:
        def predict_forest(row, k, reg, w):
            _forest_predict(row, k, reg, w)
        return predict_forest
    if len(reg) == _N_MLP:
        def predict_mlp(row, k, reg, w):
            _mlp_predict(row, k, reg, w)
        return predict_mlp
    return None


def _rule_feed_forward(q, k, reg, n_out, box):
    """The rule step's feed-forward: none without a regressor, else its clipped prediction."""
    raise NotImplementedError("a numba overload: called from compiled code only")


@overload(_rule_feed_forward)
def _rule_feed_forward_kind(q, k, reg, n_out, box):
    if not isinstance(reg, types.BaseTuple):
        return None
    if len(reg) == 0:
        def no_feed_forward(q, k, reg, n_out, box):
            return np.zeros(0)
        return no_feed_forward

    def clipped_feed_forward(q, k, reg, n_out, box):
        w = np.zeros(n_out)
        _predict_into(q, k, reg, w)
        _box_clip(w, box)
        return w
    return clipped_feed_forward


@njit(cache=True, inline="always")
def _feed_forward(row, k, j, ctl, reg):
    w = ctl[FF][k, j].copy()  # the plan's own [u, dt] unless a regressor replaces it
    _predict_into(row, k, reg, w)
    return w


@njit(cache=True, inline="always")
def _act_row(x, c, sel, ctl, reg, idx):
    row = np.empty(sel[FEAT].shape[1])
    _feature_row(x, c, sel[FEAT], row)
    k, covered = _select_any(row, sel, idx)
    knot = _nearest_knot(row, k, sel)
    j = min(knot, ctl[HORIZONS][k] - 1)
    w = _feed_forward(row, k, j, ctl, reg)
    u, dt = _feedback_and_clip(x, c, k, j, w, ctl)
    return u, dt, k, covered, knot


# -- entry points (what Python calls) -----------------------------------------------------------
@njit(cache=True)
def act_one(x, c, sel, ctl, reg, idx):
    """Features + selection + nearest knot + feed-forward + feedback + clip for one state:
    (u, dt, controller, covered, knot). `idx`: `()` (brute force) or a `SelectionIndex` tuple."""
    return _act_row(x, c, sel, ctl, reg, idx)


@njit(cache=True)
def act_step(x, c, tables, u):
    """`act_one` with its tables in one `StepTables`, the control written into `u` (du,) (a new
    array made in Python costs less than boxing one made here): (dt, controller, covered, knot)."""
    w, dt, k, covered, knot = _act_row(x, c, tables.sel, tables.ctl, tables.reg, tables.idx)
    u[:] = w
    return dt, k, covered, knot


@njit(cache=True)
def act_many(X, C, sel, ctl, reg, idx):
    """`act_one` row by row over a batch (each row identical to a single call)."""
    B = X.shape[0]
    du = ctl[FF].shape[2] - 1
    U, DT = np.empty((B, du)), np.empty(B)
    index, knots = np.empty(B, dtype=np.int64), np.empty(B, dtype=np.int64)
    covered = np.empty(B, dtype=np.bool_)
    for b in range(B):
        u, dt, k, cov, knot = _act_row(X[b], C[b], sel, ctl, reg, idx)
        U[b], DT[b], index[b], covered[b], knots[b] = u, dt, k, cov, knot
    return U, DT, index, covered, knots


@njit(cache=True)
def control_one(x, c, k, knot, sel, ctl, reg):
    """Feed-forward + feedback + clip for a given selection (the benchmark's 'regression' part)."""
    row = np.empty(sel[FEAT].shape[1])
    _feature_row(x, c, sel[FEAT], row)
    j = min(knot, ctl[HORIZONS][k] - 1)
    w = _feed_forward(row, k, j, ctl, reg)
    return _feedback_and_clip(x, c, k, j, w, ctl)


@njit(cache=True)
def select_one(x, c, sel, idx):
    """Features + selection + nearest knot only (the benchmark's 'selection' part)."""
    row = np.empty(sel[FEAT].shape[1])
    _feature_row(x, c, sel[FEAT], row)
    k, covered = _select_any(row, sel, idx)
    return k, covered, _nearest_knot(row, k, sel)


@njit(cache=True)
def select_row(row, sel, idx):
    """Selection for a feature row the caller already has."""
    k, covered = _select_any(row, sel, idx)
    return k, covered, _nearest_knot(row, k, sel)


@njit(cache=True)
def score_one(row, k, sel):
    """Controller k's detector score of one feature row."""
    return _score(row, k, sel, np.empty(sel[DATA].shape[1]))


@njit(cache=True)
def nearest_knot(row, k, sel):
    return _nearest_knot(row, k, sel)


@njit(cache=True)
def nearest_controller(row, sel, idx):
    """(controller, knot) of the knot nearest the row over all controllers (first of equals)."""
    return _nearest_controller_any(row, sel, idx)


@njit(cache=True)
def _nearest_controller(row, sel):
    data, sizes = sel[DATA], sel[SIZES]
    best, kb, jb = np.inf, 0, 0
    for k in range(sizes.shape[0]):
        for i in range(sizes[k]):
            s = _d2(row, data, k, i)
            if s < best:
                best, kb, jb = s, k, i
    return kb, jb


def _nearest_controller_any(row, sel, idx):
    """(k, knot): `_nearest_controller` when `idx` is `()`, else `_nearest_controller_indexed`."""
    raise NotImplementedError("a numba overload: called from compiled code only")


@overload(_nearest_controller_any)
def _nearest_controller_any_kind(row, sel, idx):
    if not isinstance(idx, types.BaseTuple):
        return None
    if len(idx) == 0:
        def nearest_controller_brute_force(row, sel, idx):
            return _nearest_controller(row, sel)
        return nearest_controller_brute_force

    def nearest_controller_by_index(row, sel, idx):
        return _nearest_controller_indexed(row, sel, idx)
    return nearest_controller_by_index


@njit(cache=True)
def _rule_select(row, prev, prev_knot, flags, sel, idx):
    """The stateful selection rule (`SelectionRule`: sticky, progress, fallback) in one call;
    the same decisions as `ReferenceSelection.select_with_rule`. (k, covered, knot)."""
    sizes, thr = sel[SIZES], sel[THRESHOLDS]
    sticky, progress = flags[STICKY] == 1, flags[PROGRESS] == 1
    keep = sticky and 0 <= prev < sizes.shape[0]
    if keep and score_one(row, prev, sel) <= thr[prev] + _COVER_TOL:
        k, covered, base_k, base_knot = prev, True, -1, -1
    else:
        k, covered = _select_any(row, sel, idx)
        base_k, base_knot = k, _nearest_knot(row, k, sel)
        if keep and not covered:
            k = prev  # none covers: keep the current one
        elif not covered and flags[NEAREST_FALLBACK] == 1:
            k, base_knot = _nearest_controller_any(row, sel, idx)
            base_k = k
    if progress and k == prev:
        knot = min(prev_knot + 1, sizes[k] - 1)
    elif k == base_k:
        knot = base_knot
    else:
        knot = _nearest_knot(row, k, sel)
    return k, covered, knot


@njit(cache=True)
def _knot_query_row(row, k, knot, sel, cond_dim):
    """Controller k's feature row at its knot with the current condition columns."""
    q = sel[DATA][k, min(knot, sel[SIZES][k] - 1)].copy()
    d = q.shape[0]
    for i in range(d - cond_dim, d):
        q[i] = row[i]
    return q


@njit(cache=True)
def _box_clip(w, box):
    """w = [u..., dt] clipped to the domain's box (2, du + 1), as its clip_control does; a box
    with no columns leaves w as it is."""
    for i in range(box.shape[1]):
        w[i] = min(max(w[i], box[0, i]), box[1, i])


@njit(cache=True)
def rule_step(row, prev, prev_knot, flags, sel, reg, n_out, cond_dim, box, idx):
    """Stateful selection + the selected controller's feed-forward (at its knot with
    `knot_query`), clipped to `box` when the domain gives one and there is no feedback to add
    first: (k, covered, knot, w); w is empty without a regressor."""
    k, covered, knot = _rule_select(row, prev, prev_knot, flags, sel, idx)
    q = _knot_query_row(row, k, knot, sel, cond_dim) if flags[KNOT_QUERY] == 1 else row
    return k, covered, knot, _rule_feed_forward(q, k, reg, n_out, box)


@njit(cache=True)
def predict(row, k, reg, n_out):
    """Controller k's regressor at `row`: [u..., dt]."""
    w = np.zeros(n_out)
    _predict_into(row, k, reg, w)
    return w


# -- building the tables from a generator's controllers -----------------------------------------
class NotCompilable(Exception):
    """The generator has a part the kernels do not know; another path is used."""


def _compilable_selector(controller_set):
    """The stacked detector of a controller set the kernels can serve, or NotCompilable."""
    if not controller_set.controllers:
        raise NotCompilable("no controllers")
    selector = controller_set.selector
    kind = selector.kind  # every stacked detector names its kind (toil/detectors contract)
    if kind not in KIND_CODES:
        raise NotCompilable(f"detector kind {kind!r}")
    return selector


def selection_tables(controller_set, selector, d: int, dx: int) -> SelectionTables:
    scaler = controller_set.scaler
    return stacked_selection_tables(selector, np.vstack([scaler.mean_, scaler.scale_]), dx)


def stacked_selection_tables(selector, feat: np.ndarray, dx: int) -> SelectionTables:
    """The tables of a stacked detector (`selector`: its `data_np`, `sizes`, `kernel_terms()`,
    `thresholds`, `kind`), with the scaler's (2, d) mean and scale and `dx` state columns."""
    data = np.ascontiguousarray(selector.data_np, dtype=float)
    d = data.shape[2]
    sizes = np.ascontiguousarray(selector.sizes, dtype=np.int64)
    gamma_or_k, gram = selector.kernel_terms()
    kind = KIND_CODES[selector.kind]
    cond_cols = np.arange(dx, d, dtype=np.int64)  # the condition's feature columns
    box = np.empty((2, len(sizes), len(cond_cols)))
    for k, n in enumerate(sizes):
        box[0, k] = data[k, :n, dx:].min(axis=0)
        box[1, k] = data[k, :n, dx:].max(axis=0)
    return SelectionTables(
        feat=np.ascontiguousarray(feat, dtype=float), data=data, sizes=sizes,
        kind=kind, n_neighbors=int(gamma_or_k) if kind == 1 else 0, gamma=float(gamma_or_k) if kind == 0 else 0.0,
        gram=np.ascontiguousarray(gram, float), thresholds=np.ascontiguousarray(selector.thresholds, dtype=float),
        cond_cols=cond_cols, cond_box=box)


def control_tables(controller_set, spec: HotPathSpec, dx: int) -> ControlTables:
    controllers = controller_set.controllers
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
    return ControlTables(
        states=states, ff=ff, horizons=horizons, gains=gains, has_gains=int(has_gains[0]), n_fb=n_fb,
        traj_cond=traj_cond, wrap=wrap, bounds=np.array([spec.control_low, spec.control_high], dtype=float).reshape(2, du),
        dt_clip=np.asarray(spec.duration_clip, dtype=float),
        norm_bound=float("inf") if spec.control_norm_bound is None else float(spec.control_norm_bound))


class CompiledPolicy:
    """A generator's controllers as padded arrays, and the kernels that act on them: the full
    compiled step for a domain with a `HotPathSpec`."""

    def __init__(self, controller_set, spec: HotPathSpec, index: bool | None = None):
        selector = _compilable_selector(controller_set)
        controllers = controller_set.controllers
        dx = controller_set.domain.state_dim
        self.cond_dim = len(np.asarray(controllers[0].trajectory.condition, float))
        d = dx + self.cond_dim
        if selector.data_np.shape[2] != d:
            raise NotCompilable("features are not [state, condition]")
        self.tables = selection_tables(controller_set, selector, d, dx)
        self.control = control_tables(controller_set, spec, dx)
        self.regressor_kind, self.regressor = regressor_tables(controllers)
        # plain tuples for the kernels, made once (see the module's docstring)
        self._sel, self._ctl, self._reg = tuple(self.tables), tuple(self.control), tuple(self.regressor)
        self._set_index(selection_index(self.tables, index))

    def _set_index(self, index) -> None:
        self.index = index
        self._idx = () if index is None else tuple(index)
        self._step = StepTables(self._sel, self._ctl, self._reg, self._idx)
        self._du = self.control.bounds.shape[1]
        x, c, u = np.zeros(self.control.states.shape[2]), np.zeros(self.cond_dim), np.zeros(self._du)
        self._act = _direct(act_step, x, c, self._step, u)

    selection_method = property(lambda self: "brute_force" if self.index is None else "indexed")

    def with_index(self, index: bool) -> "CompiledPolicy":
        """The same tables with the selection index on or off (for checks and benchmarks)."""
        other = object.__new__(CompiledPolicy)
        other.__dict__.update(self.__dict__)
        other._set_index(self.index if index and self.index is not None else selection_index(self.tables, index))
        return other

    # Inputs are made writable and contiguous: numba compiles one specialization per array
    # flavour, and a read-only input (a Trajectory's states) would otherwise compile a second
    # one inside a timed step.
    def act(self, x, c):
        x, c, u = _plain(x), _plain(c), np.empty(self._du)
        # `_act` was compiled for vectors; the dispatcher gives other shapes its own error
        dt, k, covered, knot = (self._act if x.ndim == 1 and c.ndim == 1 else act_step)(x, c, self._step, u)
        return u, dt, k, covered, knot

    def act_batch(self, X, C):
        return act_many(np.array(X, dtype=float, order="C"), np.array(C, dtype=float, order="C"),
                        self._sel, self._ctl, self._reg, self._idx)

    def select(self, x, c):
        return select_one(_plain(x), _plain(c), self._sel, self._idx)

    def select_row(self, row):
        return select_row(_plain(row), self._sel, self._idx)

    def control_at(self, x, c, k, knot):
        """(u, dt) of controller k at `knot` (the benchmark's 'regression' part)."""
        return control_one(_plain(x), _plain(c), k, knot, self._sel, self._ctl, self._reg)


class RowKernels:
    """Compiled selection and feed-forward on feature rows, for any domain's features.

    The full `CompiledPolicy` also compiles the features and the feedback, which needs a
    domain whose features are `[state, condition]` (a `HotPathSpec`). A domain with its own
    features (e.g. derived quantities such as angles) still gets the expensive parts compiled:
    the domain computes the row (in one compiled call where it offers the `FeatureRowKernel`
    capability), these kernels score the controllers (Alg. 2, with the same pruning on the
    condition columns, the last `cond_dim` ones), find the nearest knot and evaluate a forest
    or MLP; the stateful selection variants (sticky / progress) run in one call (`rule_step`).
    """

    def __init__(self, controller_set, rule, index: bool | None = None):
        selector = _compilable_selector(controller_set)
        controllers = controller_set.controllers
        domain = controller_set.domain
        cond_dim = len(np.atleast_1d(controllers[0].trajectory.condition))
        d = selector.data_np.shape[2]
        self.tables = selection_tables(controller_set, selector, d, d - cond_dim)
        self.regressor_kind, self.regressor = regressor_tables(controllers)
        self._sel, self._reg = tuple(self.tables), tuple(self.regressor)
        self.index = selection_index(self.tables, index)
        self._idx = () if self.index is None else tuple(self.index)
        self.n_out = controllers[0].trajectory.controls.shape[1] + 1
        self.cond_dim = cond_dim
        row_fn = domain.feature_row_kernel() if isinstance(domain, FeatureRowKernel) else None
        scaler = controller_set.scaler
        mean, scale = np.array(scaler.mean_, dtype=float), np.array(scaler.scale_, dtype=float)
        self.feature_row = None if row_fn is None else (lambda x, c: row_fn(x, c, mean, scale))
        # a domain whose clip_control is a box clip says so (`ControlBox`): then, where no
        # controller adds feedback after the feed-forward, the kernel clips and returns (u, dt)
        no_feedback = all(c.gains is None for c in controllers)
        self.box = (np.ascontiguousarray(domain.control_box(), dtype=float)
                    if isinstance(domain, ControlBox) and no_feedback and self.regressor_kind else np.zeros((2, 0)))
        self.clips = self.box.shape[1] > 0
        self.flags = rule_flags(rule)

    selection_method = property(lambda self: "brute_force" if self.index is None else "indexed")

    def with_index(self, index: bool) -> "RowKernels":
        """The same tables with the selection index on or off (for checks and benchmarks)."""
        other = object.__new__(RowKernels)
        other.__dict__.update(self.__dict__)
        other.index = self.index if index and self.index is not None else selection_index(self.tables, index)
        other._idx = () if other.index is None else tuple(other.index)
        return other

    def nearest_controller(self, row):
        """(controller, knot) of the knot nearest the row over every controller."""
        return nearest_controller(_plain(row), self._sel, self._idx)

    def rule_step(self, row, prev: int, prev_knot: int):
        """(k, covered, knot, feed-forward or None): one step of the stateful rule, compiled; with
        `clips`, the feed-forward is already the clipped [u..., dt]."""
        k, covered, knot, w = rule_step(_plain(row), int(prev), int(prev_knot), self.flags, self._sel, self._reg,
                                        self.n_out, self.cond_dim, self.box, self._idx)
        return k, covered, knot, (w if self.regressor_kind else None)

    def select_row(self, row):
        return select_row(_plain(row), self._sel, self._idx)

    def score(self, row, k: int) -> float:
        return score_one(_plain(row), int(k), self._sel)

    def nearest_knot(self, row, k: int) -> int:
        return nearest_knot(_plain(row), int(k), self._sel)

    def predict(self, row, k: int):
        """Controller k's regressor at `row` ([u..., dt]), or None when it has none."""
        if not self.regressor_kind:
            return None
        return predict(_plain(row), int(k), self._reg, self.n_out)


def selection_index(tables: SelectionTables, index: bool | None):
    """The tree for indexed selection, or None for the brute force: `index=None` builds it
    from `INDEX_MIN_CONTROLLERS` controllers on (toil/selection_index.py)."""
    K = len(tables.sizes)
    if index is None:
        index = K >= INDEX_MIN_CONTROLLERS
    if not index:
        return None
    return build_selection_index(tables.data, tables.sizes, tables.gram, tables.thresholds, _COVER_TOL)


_FLOAT = np.dtype(float)


def _plain(a) -> np.ndarray:
    """`a` as a writable C-contiguous float64 array (itself where it is one already, the
    per-step case, checked without `np.asarray`'s conversion machinery)."""
    if type(a) is not np.ndarray or a.dtype is not _FLOAT:
        a = np.asarray(a, dtype=float)
    flags = a.flags
    return a if flags.writeable and flags.c_contiguous else np.array(a, order="C")


def regressor_tables(controllers) -> tuple[int, tuple]:
    """(kind, tables): 0 and `NO_REGRESSOR`, 1 and `ForestTables`, or 2 and `MLPTables`."""
    from toil.learners.forest import RandomForest
    from toil.learners.mlp import MLPEnsemble

    regs = [c.regressor for c in controllers]
    if all(r is None for r in regs):
        return 0, NO_REGRESSOR
    if all(isinstance(r, RandomForest) for r in regs):
        return 1, _forest_tables(regs)
    if all(isinstance(r, MLPEnsemble) for r in regs):
        return 2, _mlp_tables(regs)
    raise NotCompilable(f"regressors {sorted({type(r).__name__ for r in regs})}")


def _forest_tables(forests) -> ForestTables:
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
    return ForestTables(nodes, value, depth)


def _mlp_tables(mlps) -> MLPTables:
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
    return MLPTables(W0, b0, Wh, bh, Wo, bo, xn, yn, act)
