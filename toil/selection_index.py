"""A tree over the controllers for exact selection in time sublinear in the library size.

Algorithm 2 scores every controller against the query. With thousands of controllers most
of them cannot cover the query and cannot have the least score, and a lower bound on their
scores that is cheaper than the scores shows it. The bound here uses every feature column:

- The controllers are split recursively (balanced, at the median along the principal direction
  of their signatures) by a signature of their plan: its knots in order, padded with the last,
  flattened. Controllers in one node therefore have similar knots at the same knot position.
- Each node keeps, per knot position i, the box of its controllers' i-th knots (the knot
  envelope). For any controller k of the node, knot i of k lies in box i, so its kernel value
  exp(-gamma |q - x_i|^2) is at most exp(-gamma D_i^2) with D_i the distance from the query to
  box i; hence the kernel mean, and so the Gaussian MMD score sqrt(1 - 2 mean + Gram term),
  is bounded below by the node's envelope and its least Gram term. For the k-NN distance the
  bound is the k-th smallest D_i.
- The search is best-first on the node bounds: only controllers whose bound admits both
  coverage and a score not above the best found so far are scored, with the same score kernel
  as the brute-force selection (so bit-identical scores and the same ties: lowest index).
  One search serves both of Algorithm 2's cases (some controller covers, or the least score
  overall); the nearest-knot fallback is a second one on the boxes' distances.
- The search starts at the leaf of the previous choice (`SelectionIndex.state`), whose
  siblings on the way up hold the rest of the library: consecutive steps mostly choose the
  same controller or a neighbour, so the best is found at once, at one bound per tree level
  where a start at the root computes two. Where that leaf's bound shows every knot of it far
  from the query (a jump: the first step of a new task), the siblings would be bounded for
  nothing and the search starts at the root. Any start gives the same choice. The start leaf
  is scored first, so its scores already rule out siblings as they are bounded.
- Each node also keeps its hull (one box over all its knots, whatever their position): a
  bound of one distance and one exponential, valid as the envelope's (every knot lies in the
  hull) but looser. A node enters the search keyed by its hull's bound, and its envelope's is
  computed only when it comes out first (lazily): a node the search never reaches, or whose
  hull already rules it out, costs one cheap bound instead of one per knot position.

The bounds are computed so that floating-point rounding can only loosen them: the box corners
and the hull's are float32 (half the memory a search touches), each rounded outward; in `toil.compiled` the
squared score is lowered by 1e-12 and the score by 1e-9 relative; so the indexed choice is
exactly the brute-force one (tests/test_selection_index.py). It pays only
for large libraries: `INDEX_MIN_CONTROLLERS` below which the brute force is kept.
The search kernels live in `toil.compiled` beside the score kernel they must share; this
module builds the tables (numpy) and says when to use them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Below this many controllers the brute-force selection (with its condition-column pruning)
# is kept. The index pays per step from about 50 (`scripts/bench_policy.py --only-scale
# --scale-ks 20,30,50,100,200`, its section 5 docstring names the library; the observable
# setting's development instances, test_seed=1), but a saving of a few µs a step there does not
# repay compiling its own specialization of the step, which a process does for the first library
# this large (then it is cached); from here on the brute force costs several times the index.
INDEX_MIN_CONTROLLERS = 200
LEAF_SIZE = 4  # controllers per leaf: a leaf's bound is shared, then each member is scored

# a node row of `SelectionIndex.nodes`
N_START, N_END, N_LEFT, N_RIGHT, N_MIN_KNOTS, N_MAX_KNOTS = range(6)
I_NODES, I_ORDER, I_BOXES, I_TERMS, I_HULL, I_STATE = range(6)  # fields of `SelectionIndex`
# a node row of `SelectionIndex.terms`
T_GRAM_MIN, T_COVER_MIN, T_THRESHOLD_MAX = range(3)
LO, HI = 0, 1  # the box corners in `SelectionIndex.boxes`


class SelectionIndex(NamedTuple):
    """The tree over K controllers, as the compiled search reads it."""

    nodes: np.ndarray  # (n_nodes, 6) int64: start, end (into `order`), left, right (-1: leaf), min and max knots
    order: np.ndarray  # (K,) int64: controller indices, each node's controllers contiguous
    boxes: np.ndarray  # (n_nodes, d, 2, n_max) float32: per feature column, the [lo; hi] of the node's knots per position
    terms: np.ndarray  # (n_nodes, 3): least Gram term, least (Gram term - inflated threshold^2), largest threshold
    hull: np.ndarray  # (n_nodes, d, 2) float32: per feature column, the [lo, hi] of all the node's knots
    # (1,) int64, written by every search: the position in `order` of its choice (-1: none yet),
    # where the next search starts; any value gives the same choice (only the time differs)
    state: np.ndarray


def inflated_threshold(thresholds: np.ndarray, cover_tol: float) -> np.ndarray:
    """The coverage test's bound `threshold + tol`, raised a little so a rounded bound never
    excludes a controller that covers."""
    return (np.asarray(thresholds, float) + cover_tol) * (1.0 + 1e-9) + 1e-12


def outward_float32(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 corners of boxes that contain the float64 boxes [lo, hi] (each corner rounded
    outward), so a distance to the float32 box is never larger than to the exact one."""
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    lo32 = np.where(lo32.astype(float) > lo, np.nextafter(lo32, np.float32(-np.inf)), lo32)
    hi32 = np.where(hi32.astype(float) < hi, np.nextafter(hi32, np.float32(np.inf)), hi32)
    return lo32, hi32


def signature_split(signature: np.ndarray, ids: np.ndarray, iterations: int = 8) -> np.ndarray:
    """`ids` sorted along the principal direction of their signatures (the split is at the
    middle). Plans vary together along many knot columns at once (a faster plan is ahead at
    every knot), which one direction captures and no single column does, so both halves get
    narrower envelopes at every position. The direction comes from power iteration started at
    the columns' spreads (deterministic; a few iterations order the split well enough, and any
    order keeps the search exact)."""
    S = signature[ids] - signature[ids].mean(axis=0)
    v = S.std(axis=0) + 1e-12
    for _ in range(iterations):
        v = S.T @ (S @ v)
        v /= np.linalg.norm(v) + 1e-300
    return ids[np.argsort(S @ v, kind="stable")]


def build_selection_index(data: np.ndarray, sizes: np.ndarray, gram: np.ndarray, thresholds: np.ndarray,
                          cover_tol: float, leaf_size: int = LEAF_SIZE) -> SelectionIndex:
    """The tree over padded knot features `data` (K, n_max, d) with `sizes` (K,) knots each,
    their detector's Gram terms (zeros for k-NN) and coverage thresholds."""
    data = np.asarray(data, float)
    sizes = np.asarray(sizes, np.int64)
    K, n_max, d = data.shape
    if K == 0 or np.any(sizes < 1) or np.any(sizes > n_max):
        raise ValueError(f"a selection index needs K >= 1 controllers with 1..{n_max} knots each")
    if leaf_size < 1:
        raise ValueError(f"leaf_size must be >= 1, got {leaf_size}")
    signature = data.copy()
    for k in range(K):  # pad with the last knot, so short plans sort beside their prefixes
        signature[k, sizes[k]:] = data[k, sizes[k] - 1]
    signature = signature.reshape(K, n_max * d)
    gram = np.asarray(gram, float)
    t = inflated_threshold(thresholds, cover_tol)
    cover = gram - t * t

    nodes, order = [], np.empty(K, np.int64)

    def build(ids: np.ndarray, start: int) -> int:
        node = len(nodes)
        nodes.append([start, start + len(ids), -1, -1, 0, 0])
        if len(ids) <= leaf_size:
            order[start:start + len(ids)] = ids
            return node
        ids = signature_split(signature, ids)
        half = len(ids) // 2
        nodes[node][2] = build(ids[:half], start)
        nodes[node][3] = build(ids[half:], start + half)
        return node

    build(np.arange(K, dtype=np.int64), 0)
    nodes = np.array(nodes, dtype=np.int64)
    n_nodes = len(nodes)
    env = np.empty((n_nodes, 2, n_max, d))
    terms = np.empty((n_nodes, 3))
    valid = np.arange(n_max)[None, :] < sizes[:, None]  # (K, n_max)
    lo_all = np.where(valid[:, :, None], data, np.inf)
    hi_all = np.where(valid[:, :, None], data, -np.inf)
    for node in range(n_nodes - 1, -1, -1):  # children come after their parent: bottom-up
        start, end, left, right = nodes[node, :4]
        if left < 0:
            ids = order[start:end]
            env[node, 0], env[node, 1] = lo_all[ids].min(axis=0), hi_all[ids].max(axis=0)
        else:
            env[node, 0] = np.minimum(env[left, 0], env[right, 0])
            env[node, 1] = np.maximum(env[left, 1], env[right, 1])
        ids = order[start:end]
        nodes[node, N_MIN_KNOTS], nodes[node, N_MAX_KNOTS] = sizes[ids].min(), sizes[ids].max()
        terms[node] = gram[ids].min(), cover[ids].min(), t[ids].max()
    # positions no controller of a node has (from its largest size on) are never read: zeros
    finite = np.isfinite(env[:, 0])
    lo, hi = outward_float32(np.where(finite, env[:, 0], 0.0), np.where(finite, env[:, 1], 0.0))
    # (n_nodes, d, 2, n_max): per column the corners over contiguous positions, so the
    # kernel's inner loop over positions vectorizes and a node's box is one block of memory
    boxes = np.ascontiguousarray(np.stack([lo, hi], axis=1).transpose(0, 3, 1, 2))
    # the hull: the box of every knot of the node, whatever its position (a cheaper, looser bound)
    hull_lo, hull_hi = outward_float32(env[:, 0].min(axis=1), env[:, 1].max(axis=1))
    hull = np.ascontiguousarray(np.stack([hull_lo, hull_hi], axis=2))
    return SelectionIndex(nodes=nodes, order=order, boxes=boxes, terms=terms, hull=hull,
                          state=np.full(1, -1, np.int64))
