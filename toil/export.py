"""Export a trained generator as one ONNX graph (deployment): its selection rule and the control.

    from toil.export import export_onnx
    export_onnx(generator, "generator.onnx")     # or: python scripts/export.py run_dir=DIR

The graph is Algorithm 2 (or its stateful variant) plus one control, for a batch, in float64,
exactly the reference path's math (`TrajectoryGenerator.act_reference`):

    row      = (features(state, condition) - mean) / scale    ([state, condition], or the domain's
                                                               own graph: the `OnnxFeatures` capability)
    d2[k, i] = |row - knot_i of controller k|^2                (every knot, every controller)
    score_k  = MMD with the cached Gram terms | the kk-th nearest knot distance (k-NN)
             | the members' spread (ensemble: shared random features x each plan's members)
    covered  = score_k <= threshold_k + 1e-12
    k*       = argmin over covered controllers, else argmin over all   (first of equals)
             (stateful rule: sticky / progress / nearest-knot fallback, as `SelectionRule` says,
              from the per-episode state `memory_index`, `memory_knot` given as inputs)
    knot     = argmin_i d2[k*, i]  (progress: the kept controller's previous knot + 1)
    j        = min(knot, horizon_k* - 1)
    w        = [u_j, dt_j] (tvlqr) | the MLP ensemble's mean | the forest's mean leaf, at the row
               (knot_query: at the knot's own row with the current condition columns)
    w       -= K_j [x - x_j (heading wrapped); condition - condition*]  (TVLQR feedback, if any)
    control, duration = the domain's clip (a `HotPathSpec`'s, or its `ControlBox`)

Inputs `state` (B, state_dim) and `condition` (B, condition_dim) float64, and for a stateful rule
`memory_index`, `memory_knot` (B,) int64 (-1, -1 at an episode's first step); outputs `control`
(B, control_dim), `duration` (B,), `controller` (B,) int64, `knot` (B,) int64 and `covered` (B,)
bool: a stateful rule's next per-episode state is (`controller`, `knot`), fed back as
(`memory_index`, `memory_knot`) at the next step. The batch axis is dynamic.

What it cannot represent is refused with an `ExportError` naming it (the CLI exits 2): a
domain whose features the graph cannot compute, feedback on a domain without a `HotPathSpec`,
`identify` (it simulates every plan member's dynamics), recovery plans, a start rating.
onnx is imported here only (`pip install -e ".[export]"`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

OPSET = 17
INPUTS = ("state", "condition")
MEMORY_INPUTS = ("memory_index", "memory_knot")
OUTPUTS = ("control", "duration", "controller", "knot", "covered")
_COVER_TOL = 1e-12  # the reference path's `score <= threshold + 1e-12`


class ExportError(ValueError):
    """The generator has a part the exported graph cannot represent (the message says which)."""


@runtime_checkable
class OnnxFeatures(Protocol):
    """A domain whose `features` the exported graph can compute: `onnx_features(graph, state,
    condition)` adds nodes to `graph` (`graph.op(op_type, *inputs, **attributes)` -> output name,
    `graph.const(array)` -> name) that map the (B, state_dim) and (B, condition_dim) float64
    inputs named `state` and `condition` to the (B, d) unscaled features, and returns that
    output's name, or None where this configuration's features are not expressible."""

    def onnx_features(self, graph, state: str, condition: str) -> str | None:
        """The name of the (B, d) features output, or None."""


def export_problems(generator) -> list[str]:
    """Why `generator` cannot be exported (empty when it can)."""
    from toil.compiled import find_hot_path_spec
    from toil.domain import ControlBox
    from toil.learners.forest import RandomForest
    from toil.learners.mlp import MLPEnsemble

    problems = []
    if not generator.controllers:
        return ["the generator has no controllers"]
    domain = generator.domain
    spec = find_hot_path_spec(domain)
    if spec is None and not isinstance(domain, OnnxFeatures):
        problems.append(f"domain {domain.name!r} describes neither a HotPathSpec (features [state, condition], a box "
                        "clip) nor onnx_features (the OnnxFeatures capability)")
    if spec is None and not isinstance(domain, ControlBox):
        problems.append(f"domain {domain.name!r} has no HotPathSpec and no ControlBox: its clip is not a box")
    r = generator.rule
    if r.identify != "none":
        problems.append(f"detector.identify={r.identify} scores every plan member by simulating its dynamics at each "
                        "step; the graph has no simulator")
    if generator.recovery:
        problems.append(f"the generator has {len(generator.recovery)} recovery plans (toil/recovery.py), "
                        "which run per episode outside the per-step graph")
    if generator.start_rating is not None:
        problems.append(f"the generator has a start rating of {len(generator.start_rating.candidates)} plans "
                        "(toil/start_rating.py), which chooses each episode's plan outside the per-step graph")
    kind = generator.selector.kind  # every stacked detector names its kind (toil/detectors contract)
    if kind not in ("mmd", "knn", "ensemble"):
        problems.append(f"detector {type(generator.detector).__name__} (kind {kind!r}) is not exported")
    regs = [c.regressor for c in generator.controllers]
    kinds = {type(x).__name__ for x in regs if x is not None}
    if kinds - {MLPEnsemble.__name__, RandomForest.__name__}:
        problems.append(f"regressor {sorted(kinds)}: only tvlqr (none), mlp and forest learners are exported")
    if len(kinds) > 1 or (kinds and any(x is None for x in regs)):
        problems.append("controllers mix regressor kinds")
    mlps = [x for x in regs if isinstance(x, MLPEnsemble)]
    if mlps and (len({tuple(W.shape for W in m.weights_) for m in mlps}) != 1
                 or len({m.activation for m in mlps}) != 1):
        problems.append("MLP ensembles of different shapes or activations")
    forests = [x for x in regs if isinstance(x, RandomForest)]
    if forests and len({x.arrays_["feature"].shape[0] for x in forests}) != 1:
        problems.append("forests of different sizes")
    if len({c.gains is not None for c in generator.controllers}) > 1 or len(
            {len(c.feedback_params) for c in generator.controllers}) > 1:
        problems.append("controllers differ in their feedback")
    if spec is None and any(c.gains is not None for c in generator.controllers):
        problems.append("feedback gains on a domain without a HotPathSpec (its state difference is its own)")
    if len({len(np.atleast_1d(c.trajectory.condition)) for c in generator.controllers}) > 1:
        problems.append("controllers differ in their condition's length")
    return problems


def check_exportable(generator):
    problems = export_problems(generator)
    if problems:
        raise ExportError("cannot export this generator: " + "; ".join(problems))


class _Graph:
    """A small builder over onnx.helper: constants, nodes with fresh names."""

    def __init__(self, onnx):
        self.onnx, self.h = onnx, onnx.helper
        self.nodes, self.inits, self._n = [], [], 0

    def name(self, hint):
        self._n += 1
        return f"{hint}_{self._n}"

    def const(self, value, hint="c", dtype=None):
        kind = np.asarray(value).dtype.kind
        arr = np.asarray(value, dtype=dtype if dtype is not None else
                         (bool if kind == "b" else np.int64 if kind in "iu" else np.float64))
        name = self.name(hint)
        self.inits.append(self.onnx.numpy_helper.from_array(np.array(arr, order="C"), name))
        return name

    def op(self, op_type, *inputs, hint=None, n_out=1, **attrs):
        outs = [self.name(hint or op_type.lower()) for _ in range(n_out)]
        self.nodes.append(self.h.make_node(op_type, list(inputs), outs, name=outs[0], **attrs))
        return outs[0] if n_out == 1 else outs


def _tables(generator):
    """The generator's controllers as padded float64 / int64 arrays (the graph's constants)."""
    ctrls = generator.controllers
    sel = generator.selector
    dx = generator.domain.state_dim
    trajs = [c.trajectory for c in ctrls]
    K = len(ctrls)
    du = trajs[0].controls.shape[1]
    Nc = max(t.horizon for t in trajs)
    states = np.zeros((K, Nc, dx))
    ff = np.ones((K, Nc, du + 1))
    nominal_dt = np.ones((K, Nc))
    for k, t in enumerate(trajs):
        states[k, :t.horizon] = t.states[:t.horizon]
        ff[k, :t.horizon, :du], ff[k, :t.horizon, du] = t.controls, t.durations
        nominal_dt[k, :t.horizon] = t.durations
    out = {"K": K, "Nc": Nc, "du": du, "dx": dx, "states": states.reshape(K * Nc, dx),
           "ff": ff.reshape(K * Nc, du + 1), "nominal_dt": nominal_dt.reshape(K * Nc),
           "horizon_m1": np.array([t.horizon - 1 for t in trajs], np.int64),
           "data": np.asarray(sel.data_np, float), "sizes": np.asarray(sel.sizes, np.int64),
           "thr": np.asarray(sel.thresholds, float) + _COVER_TOL,
           "traj_cond": np.array([np.atleast_1d(t.condition) for t in trajs], float)}
    if ctrls[0].gains is not None:
        dz = ctrls[0].gains.shape[2]
        gains = np.zeros((K, Nc, du + 1, dz))
        for k, c in enumerate(ctrls):
            gains[k, :c.trajectory.horizon] = c.gains
        out["gains"] = gains.reshape(K * Nc, du + 1, dz)
        out["n_fb"] = len(ctrls[0].feedback_params)
    return out


def build_model(generator):
    """The ONNX ModelProto of `generator`'s rule and control (raises ExportError if it cannot)."""
    import onnx
    from onnx import TensorProto, helper

    from toil.compiled import find_hot_path_spec

    check_exportable(generator)
    spec = find_hot_path_spec(generator.domain)
    rule = generator.rule
    stateful = rule.stateful
    T = _tables(generator)
    K, Nc, du, dx = T["K"], T["Nc"], T["du"], T["dx"]
    dc = T["traj_cond"].shape[1]
    _, n_max, d = T["data"].shape
    g = _Graph(onnx)
    i64 = lambda v: g.const(np.asarray(v, np.int64), "i")  # noqa: E731

    # features: [state, condition] or the domain's own graph, then the scaler ------------------
    if spec is not None:
        feat = g.op("Concat", "state", "condition", axis=1, hint="features")
    else:
        feat = generator.domain.onnx_features(g, "state", "condition")
        if feat is None:
            raise ExportError(f"cannot export this generator: domain {generator.domain.name!r} says its features "
                              "are not expressible in this configuration (onnx_features returned None)")
    scaler = generator.scaler
    row = g.op("Div", g.op("Sub", feat, g.const(scaler.mean_, "mean")), g.const(scaler.scale_, "scale"), hint="row")

    # squared distances to every knot of every controller: (B, K, n_max) ---------------------------
    diff = g.op("Sub", g.op("Unsqueeze", row, i64([1])), g.const(T["data"].reshape(K * n_max, d), "knots"))
    d2 = g.op("ReduceSum", g.op("Mul", diff, diff), i64([2]), keepdims=0)
    batch = g.op("Gather", g.op("Shape", "state"), i64(0), axis=0, hint="B")
    batch1 = g.op("Unsqueeze", batch, i64([0]))
    d2 = g.op("Reshape", d2, i64([-1, K, n_max]), hint="d2")
    pad = np.where(np.arange(n_max)[None, :] < T["sizes"][:, None], 0.0, np.inf)
    d2_padded = g.op("Add", d2, g.const(pad, "pad"), hint="d2_padded")

    # scores against every controller (B, K) -------------------------------------------------------
    sel = generator.selector
    if sel.kind == "mmd":
        gamma, gram = sel.kernel_terms()
        weights = np.zeros((K, n_max))
        for k, n in enumerate(T["sizes"]):
            weights[k, :n] = 1.0 / n
        kern = g.op("Mul", g.op("Exp", g.op("Mul", d2, g.const(-float(gamma), "neg_gamma"))), g.const(weights, "w"))
        mean_k = g.op("ReduceSum", kern, i64([2]), keepdims=0)
        v = g.op("Add", g.op("Sub", g.const(1.0), g.op("Mul", g.const(2.0), mean_k)), g.const(np.asarray(gram, float), "gram"))
        score = g.op("Sqrt", g.op("Max", v, g.const(0.0)), hint="score")
    elif sel.kind == "ensemble":  # shared random features x each plan's centred members
        F, M = sel.members.shape[1], sel.members.shape[2]
        phase = g.op("Add", g.op("MatMul", row, g.const(sel.W, "rff_W")), g.const(sel.b, "rff_b"))
        phi = g.op("Mul", g.op("Cos", phase), g.const(math.sqrt(2.0 / F)), hint="phi")
        members = np.ascontiguousarray(np.transpose(sel.members, (1, 0, 2)).reshape(F, K * M))
        out = g.op("Reshape", g.op("MatMul", phi, g.const(members, "members")), i64([-1, K, M]))
        score = g.op("Sqrt", g.op("ReduceMean", g.op("Mul", out, out), axes=[2], keepdims=0), hint="score")
    else:  # k-NN: the kk-th smallest squared distance, kk = min(n_neighbors, size) per controller
        n_nb = int(sel.n_neighbors)
        kk = np.minimum(n_nb, T["sizes"]) - 1
        if n_nb == 1:
            kth = g.op("ReduceMin", d2_padded, axes=[2], keepdims=0)
        else:
            top = min(n_nb, n_max)
            values, _ = g.op("TopK", d2_padded, i64([top]), axis=2, largest=0, sorted=1, n_out=2)
            idx = g.op("Expand", g.const(kk.reshape(1, K, 1), "kk"), g.op("Concat", batch1, i64([K, 1]), axis=0))
            kth = g.op("Squeeze", g.op("GatherElements", values, idx, axis=2), i64([2]))
        score = g.op("Sqrt", kth, hint="score")

    # Algorithm 2: least-score covered controller, else least-score overall -----------------------
    covered_mask = g.op("LessOrEqual", score, g.const(T["thr"], "thresholds"), hint="covered_mask")
    any_cov = g.op("Cast", g.op("ReduceMax", g.op("Cast", covered_mask, to=TensorProto.DOUBLE), axes=[1], keepdims=0),
                   to=TensorProto.BOOL, hint="any_covered")
    masked = g.op("Where", covered_mask, score, g.const(np.inf))
    choice = g.op("Where", g.op("Unsqueeze", any_cov, i64([1])), masked, score)
    k_sel = g.op("ArgMin", choice, axis=1, keepdims=0, select_last_index=0, hint="k_paper")
    covered = any_cov

    def nearest_knot_of(k):
        idx = g.op("Expand", g.op("Unsqueeze", k, i64([1, 2])), g.op("Concat", batch1, i64([1, n_max]), axis=0))
        d2_k = g.op("GatherElements", d2_padded, idx, axis=1)  # (B, 1, n_max)
        return g.op("Squeeze", g.op("ArgMin", d2_k, axis=2, keepdims=1, select_last_index=0), i64([1, 2]))

    if stateful:  # the per-episode state in, the rule's variant (ReferenceSelection.select_with_rule)
        prev, prev_knot = MEMORY_INPUTS
        if rule.sticky:
            valid = g.op("And", g.op("GreaterOrEqual", prev, i64(0)), g.op("Less", prev, i64(K)), hint="keep")
        else:
            valid = g.op("Expand", g.const(np.zeros(1, bool), "false"), batch1)
        prev_c = g.op("Max", g.op("Min", prev, i64(K - 1)), i64(0))
        prev_covers = g.op("Squeeze", g.op("GatherElements", covered_mask, g.op("Unsqueeze", prev_c, i64([1])), axis=1),
                           i64([1]))
        prev_cov = g.op("And", valid, prev_covers, hint="prev_covers")
        none_cov = g.op("Not", any_cov)
        if rule.fallback == "nearest_knot":
            flat_near = g.op("ArgMin", g.op("Reshape", d2_padded, i64([-1, K * n_max])), axis=1, keepdims=0,
                             select_last_index=0)
            k_near = g.op("Div", flat_near, i64(n_max), hint="k_nearest")
            k_sel = g.op("Where", none_cov, k_near, k_sel)
        k_sel = g.op("Where", g.op("And", valid, none_cov), prev_c, k_sel)
        k_sel = g.op("Where", prev_cov, prev_c, k_sel, hint="k")
        covered = g.op("Or", prev_cov, any_cov, hint="covered")
        knot = nearest_knot_of(k_sel)
        if rule.progress:
            advanced = g.op("Min", g.op("Add", prev_knot, i64(1)),
                            g.op("Sub", g.op("Gather", i64(T["sizes"]), k_sel, axis=0), i64(1)))
            knot = g.op("Where", g.op("Equal", k_sel, prev), advanced, knot, hint="knot")
    else:
        knot = nearest_knot_of(k_sel)
    j = g.op("Min", knot, g.op("Gather", i64(T["horizon_m1"]), k_sel, axis=0), hint="j")
    flat = g.op("Add", g.op("Mul", k_sel, i64(Nc)), j, hint="kj")

    # feed-forward: the nominal control, or the regressor at the row (knot_query: at its knot) -------
    reg = generator.controllers[0].regressor
    query = row
    if reg is not None and stateful and rule.knot_query:
        at = g.op("Min", knot, g.op("Sub", g.op("Gather", i64(T["sizes"]), k_sel, axis=0), i64(1)))
        knot_row = g.op("Gather", g.const(T["data"].reshape(K * n_max, d), "knot_rows"),
                        g.op("Add", g.op("Mul", k_sel, i64(n_max)), at), axis=0)
        query = g.op("Concat", g.op("Slice", knot_row, i64([0]), i64([d - dc]), i64([1])),
                     g.op("Slice", row, i64([d - dc]), i64([d]), i64([1])), axis=1, hint="knot_query")
    if reg is None:
        w = g.op("Gather", g.const(T["ff"], "feed_forward"), flat, axis=0)
    elif type(reg).__name__ == "RandomForest":
        w = _forest_graph(g, generator, query, k_sel, i64, TensorProto)
    else:
        w = _mlp_graph(g, generator, query, k_sel, i64)

    # TVLQR feedback ---------------------------------------------------------------------------------
    if "gains" in T:
        ref = g.op("Gather", g.const(T["states"], "knot_states"), flat, axis=0)
        dz = g.op("Sub", "state", ref)
        wrap = np.zeros(dx, bool)
        wrap[list(spec.wrap_columns)] = True
        if wrap.any():  # Python's (d + pi) % 2pi - pi: C fmod, then + 2pi where negative
            two_pi = g.const(2.0 * math.pi)
            shifted = g.op("Add", dz, g.const(math.pi))
            m = g.op("Mod", shifted, two_pi, fmod=1)
            m = g.op("Where", g.op("Less", m, g.const(0.0)), g.op("Add", m, two_pi), m)
            dz = g.op("Where", g.const(wrap, "wrap"), g.op("Sub", m, g.const(math.pi)), dz)
        n_fb = T["n_fb"]
        if n_fb:
            c_fb = g.op("Slice", "condition", i64([0]), i64([n_fb]), i64([1]), i64([1]))
            cond_ref = g.op("Gather", g.const(T["traj_cond"][:, :n_fb], "plan_condition"), k_sel, axis=0)
            dz = g.op("Concat", dz, g.op("Sub", c_fb, cond_ref), axis=1)
        G = g.op("Gather", g.const(T["gains"], "gains"), flat, axis=0)  # (B, du+1, dz)
        corr = g.op("Squeeze", g.op("MatMul", G, g.op("Unsqueeze", dz, i64([2]))), i64([2]))
        w = g.op("Sub", w, corr, hint="w")

    # the domain's clip ----------------------------------------------------------------------------
    u = g.op("Slice", w, i64([0]), i64([du]), i64([1]), i64([1]))
    dt = g.op("Squeeze", g.op("Slice", w, i64([du]), i64([du + 1]), i64([1]), i64([1])), i64([1]))
    if spec is not None:
        lo_u, hi_u = np.asarray(spec.control_low, float), np.asarray(spec.control_high, float)
        u = g.op("Min", g.op("Max", u, g.const(lo_u, "u_low")), g.const(hi_u, "u_high"))
        if spec.control_norm_bound is not None:  # a norm-bounded control: into the ball after the box
            norm = g.op("Sqrt", g.op("ReduceSum", g.op("Mul", u, u), i64([1]), keepdims=1))
            radius = g.const(float(spec.control_norm_bound), "u_radius")
            scale = g.op("Min", g.const(1.0), g.op("Div", radius, g.op("Max", norm, g.const(1e-300))))
            u = g.op("Mul", u, scale, hint="u_ball")
        nominal = g.op("Gather", g.const(T["nominal_dt"], "nominal_dt"), flat, axis=0)
        lo, hi = spec.duration_clip
        dt = g.op("Min", g.op("Max", dt, g.op("Mul", g.const(float(lo)), nominal)),
                  g.op("Mul", g.const(float(hi)), nominal))
    else:  # the domain's ControlBox: [u..., dt] clipped to a fixed box
        box = np.asarray(generator.domain.control_box(), float)
        u = g.op("Min", g.op("Max", u, g.const(box[0, :du], "u_low")), g.const(box[1, :du], "u_high"))
        dt = g.op("Min", g.op("Max", dt, g.const(float(box[0, du]))), g.const(float(box[1, du])))
    for name, value in zip(OUTPUTS, (u, dt, k_sel, knot, covered)):
        g.nodes.append(helper.make_node("Identity", [value], [name]))

    dbl, i64t = TensorProto.DOUBLE, TensorProto.INT64
    inputs = [helper.make_tensor_value_info("state", dbl, ["B", dx]),
              helper.make_tensor_value_info("condition", dbl, ["B", dc])]
    if stateful:
        inputs += [helper.make_tensor_value_info(name, i64t, ["B"]) for name in MEMORY_INPUTS]
    graph = helper.make_graph(
        g.nodes, "toil_generator", inputs,
        [helper.make_tensor_value_info("control", dbl, ["B", du]), helper.make_tensor_value_info("duration", dbl, ["B"]),
         helper.make_tensor_value_info("controller", i64t, ["B"]), helper.make_tensor_value_info("knot", i64t, ["B"]),
         helper.make_tensor_value_info("covered", TensorProto.BOOL, ["B"])],
        initializer=g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="toil",
                              doc_string="TOIL trajectory generator: selection rule (Algorithm 2) + control")
    model.ir_version = min(model.ir_version, 8)  # readable by onnxruntime >= 1.10
    meta = {"domain": generator.domain.name, "learner": generator.spec.name, "detector": sel.kind,
            "n_controllers": str(K), "state_dim": str(dx), "condition_dim": str(dc), "control_dim": str(du),
            "dtype": "float64", "stateful": str(bool(stateful)).lower(),
            "rule": f"sticky={rule.sticky} progress={rule.progress} knot_query={rule.knot_query} "
                    f"fallback={rule.fallback}"}
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    return model


def _mlp_graph(g, generator, row, k_sel, i64):
    """The chosen controller's MLP ensemble at `row`: (B, n_out), the members' mean."""
    mlps = [c.regressor for c in generator.controllers]
    stack = lambda get: np.stack([get(m) for m in mlps]).astype(float)  # noqa: E731
    pick = lambda arr, hint: g.op("Gather", g.const(arr, hint), k_sel, axis=0)  # noqa: E731
    x_mean, x_scale = pick(stack(lambda m: m.x_mean_), "x_mean"), pick(stack(lambda m: m.x_scale_), "x_scale")
    h = g.op("Div", g.op("Sub", row, x_mean), x_scale)
    h = g.op("Unsqueeze", h, i64([1, 2]))  # (B, 1, 1, d): broadcast over the members
    n_layers = len(mlps[0].weights_)
    act = "Tanh" if mlps[0].activation == "tanh" else "Relu"
    for layer in range(n_layers):
        W = pick(stack(lambda m: m.weights_[layer]), f"W{layer}")  # (B, M, in, out)
        b = g.op("Unsqueeze", pick(stack(lambda m: m.biases_[layer]), f"b{layer}"), i64([2]))  # (B, M, 1, out)
        h = g.op("Add", g.op("MatMul", h, W), b)
        if layer < n_layers - 1:
            h = g.op(act, h)
    y_scale = g.op("Unsqueeze", pick(stack(lambda m: m.y_scale_), "y_scale"), i64([1, 2]))
    y_mean = g.op("Unsqueeze", pick(stack(lambda m: m.y_mean_), "y_mean"), i64([1, 2]))
    out = g.op("Add", g.op("Mul", h, y_scale), y_mean)  # (B, M, 1, n_out)
    return g.op("Squeeze", g.op("ReduceMean", out, axes=[1], keepdims=0), i64([1]), hint="feed_forward")


def _forest_graph(g, generator, row, k_sel, i64, TensorProto):
    """The chosen controller's forest at `row`: (B, n_out), the mean of its trees' leaves.

    The flattened trees (toil/learners/forest.py) of every controller are one node table; each
    tree's walk is `depth` steps of gather-compare-select (leaves point to themselves), from the
    chosen controller's roots, on the row rounded to float32 as scikit-learn compares it."""
    arrays = [c.regressor.arrays_ for c in generator.controllers]
    K, T = len(arrays), arrays[0]["feature"].shape[0]
    n = max(a["feature"].shape[1] for a in arrays)
    n_out = arrays[0]["value"].shape[2]
    feature, threshold = np.zeros((K, T, n), np.int64), np.zeros((K, T, n))
    left, right, value = np.zeros((K, T, n), np.int64), np.zeros((K, T, n), np.int64), np.zeros((K, T, n, n_out))
    base = (np.arange(K * T, dtype=np.int64) * n).reshape(K, T)
    for k, a in enumerate(arrays):
        m = a["feature"].shape[1]
        feature[k, :, :m], threshold[k, :, :m] = a["feature"], a["threshold"]
        left[k, :, :m], right[k, :, :m] = a["left"] + base[k][:, None], a["right"] + base[k][:, None]
        value[k, :, :m] = a["value"]
    depth = max(int(a["depth"]) for a in arrays)
    x = g.op("Cast", g.op("Cast", row, to=TensorProto.FLOAT), to=TensorProto.DOUBLE, hint="row_f32")
    node = g.op("Gather", g.const(base, "tree_roots"), k_sel, axis=0, hint="node")  # (B, T)
    feature_c, threshold_c = g.const(feature.reshape(-1), "tree_feature"), g.const(threshold.reshape(-1), "tree_threshold")
    left_c, right_c = g.const(left.reshape(-1), "tree_left"), g.const(right.reshape(-1), "tree_right")
    for _ in range(depth):
        xv = g.op("GatherElements", x, g.op("Gather", feature_c, node, axis=0), axis=1)
        go_left = g.op("LessOrEqual", xv, g.op("Gather", threshold_c, node, axis=0))
        node = g.op("Where", go_left, g.op("Gather", left_c, node, axis=0), g.op("Gather", right_c, node, axis=0))
    leaves = g.op("Gather", g.const(value.reshape(K * T * n, n_out), "tree_value"), node, axis=0)  # (B, T, n_out)
    return g.op("ReduceMean", leaves, axes=[1], keepdims=0, hint="feed_forward")


def export_onnx(generator, path) -> str:
    """Write `generator`'s stateless rule to `path` (.onnx); returns the path."""
    from toil.oracle_store import atomic_write_bytes

    model = build_model(generator)
    atomic_write_bytes(Path(path), model.SerializeToString())
    return str(path)


USAGE = '''"""Running {name} with onnxruntime alone (written by scripts/export.py).

{what}
"""
import numpy as np
import onnxruntime as ort

session = ort.InferenceSession("{name}", providers=["CPUExecutionProvider"])
print(session.get_modelmeta().custom_metadata_map)  # domain, learner, detector, dims, rule

B = 4                                   # any batch size: the batch axis is dynamic
state = np.zeros((B, {dx}))             # (B, state_dim) float64: the states to act in
condition = np.zeros((B, {dc}))         # (B, condition_dim) float64: each one's condition
{feed}
control, duration, controller, knot, covered = session.run(None, feed)
print(control.shape, duration.shape, controller, knot, covered)
{loop}'''
_STATELESS_FEED = '''feed = {"state": state, "condition": condition}'''
_STATEFUL_FEED = '''# the per-episode state: -1, -1 at an episode's first step, then what the last step returned
memory_index = np.full(B, -1, np.int64)
memory_knot = np.full(B, -1, np.int64)
feed = {"state": state, "condition": condition, "memory_index": memory_index, "memory_knot": memory_knot}'''
_STATEFUL_LOOP = '''
# stepping episodes: feed (controller, knot) back as (memory_index, memory_knot)
for step in range(3):
    # ... apply control[b] for duration[b] to episode b, observe its new state into state[b] ...
    feed = {"state": state, "condition": condition, "memory_index": controller, "memory_knot": knot}
    control, duration, controller, knot, covered = session.run(None, feed)
# a new episode in row b: set memory_index[b] = memory_knot[b] = -1 before its first step
'''


def write_usage(generator, onnx_path) -> Path:
    """A short runnable example beside the .onnx file (<stem>_usage.py)."""
    from toil.oracle_store import atomic_write_bytes

    onnx_path = Path(onnx_path)
    stateful = generator.rule.stateful
    what = ("The rule is stateful: each episode's selection state (the controller it used and its knot) is an "
            "input and an output of the graph, so the caller steps it." if stateful else
            "The rule is the paper's stateless Algorithm 2: each call is one step for B states.")
    text = USAGE.format(name=onnx_path.name, what=what, dx=generator.domain.state_dim,
                        dc=len(np.atleast_1d(generator.controllers[0].trajectory.condition)),
                        feed=_STATEFUL_FEED if stateful else _STATELESS_FEED,
                        loop=_STATEFUL_LOOP if stateful else "")
    path = onnx_path.with_name(f"{onnx_path.stem}_usage.py")
    atomic_write_bytes(path, text.encode())
    return path


def onnx_session(path_or_model):
    """An onnxruntime session on one thread (the per-step latency a deployment sees)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    source = str(path_or_model) if isinstance(path_or_model, (str, Path)) else path_or_model.SerializeToString()
    return ort.InferenceSession(source, opts, providers=["CPUExecutionProvider"])


def onnx_act(session, states, conditions, memory_index=None, memory_knot=None):
    """(control (B, du), duration (B,), controller (B,), knot (B,), covered (B,)) from an exported
    generator; a stateful graph also takes the per-episode state (-1 at an episode's start)."""
    X = np.ascontiguousarray(np.atleast_2d(states), dtype=np.float64)
    C = np.ascontiguousarray(conditions, dtype=np.float64).reshape(len(X), -1)
    feed = {"state": X, "condition": C}
    if any(i.name == MEMORY_INPUTS[0] for i in session.get_inputs()):
        minus = np.full(len(X), -1, np.int64)
        feed[MEMORY_INPUTS[0]] = minus if memory_index is None else np.asarray(memory_index, np.int64)
        feed[MEMORY_INPUTS[1]] = minus if memory_knot is None else np.asarray(memory_knot, np.int64)
    return tuple(session.run(list(OUTPUTS), feed))


def parity(generator, session, episodes, conditions=None) -> dict:
    """The exported graph against `generator.act` on every step of `episodes` (a list of (states
    (n, dx), condition)): both step their per-episode state along the recorded states (a fresh
    `SelectionMemory` per episode for `act`; the graph's `controller`, `knot` fed back, all
    episodes in one batch per step). Max abs differences of control and duration, and the number
    of steps whose controller or knot differs. `conditions` given: `episodes` are states, each
    with its condition an episode of one step."""
    if conditions is not None:  # (states, conditions): each state an episode of its own
        episodes = [(np.asarray(x, float)[None], np.atleast_1d(c)) for x, c in zip(episodes, conditions)]
    stateful = generator.rule.stateful
    n = max(len(s) for s, _ in episodes)
    index = np.full(len(episodes), -1, np.int64)
    knot = np.full(len(episodes), -1, np.int64)
    memories = [generator.new_memory() if stateful else None for _ in episodes]
    du_max, dt_max, k_diff, steps = 0.0, 0.0, 0, 0
    for t in range(n):
        alive = np.array([i for i, (s, _) in enumerate(episodes) if len(s) > t])
        X = np.array([episodes[i][0][t] for i in alive])
        C = np.array([np.atleast_1d(episodes[i][1]) for i in alive])
        U, DT, K, KN, _ = onnx_act(session, X, C, index[alive], knot[alive])
        index[alive], knot[alive] = K, KN
        for r, i in enumerate(alive):
            u, dt, s = generator.act(X[r], C[r], memory=memories[i])
            du_max = max(du_max, float(np.max(np.abs(np.asarray(u, float).reshape(-1) - U[r]))))
            dt_max = max(dt_max, abs(float(dt) - float(DT[r])))
            k_diff += int(s.index != int(K[r]) or (stateful and s.knot != int(KN[r])))
            steps += 1
    return {"n_states": steps, "n_episodes": len(episodes), "max_abs_control": du_max, "max_abs_duration": dt_max,
            "controller_mismatches": k_diff}


def rollout_episodes(rollouts_path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every test rollout of a run (rollouts.npz) as (the states it acted on (n, dx), condition)."""
    with np.load(rollouts_path, allow_pickle=False) as z:
        states, n_steps, cond = z["states"], z["n_steps"], z["condition"]
    return [(states[i, :max(int(n), 1)], np.atleast_1d(cond[i])) for i, n in enumerate(n_steps)]


def rollout_queries(rollouts_path) -> tuple[np.ndarray, np.ndarray]:
    """Every (state, condition) a run's test rollouts acted on (rollouts.npz)."""
    with np.load(rollouts_path, allow_pickle=False) as z:
        states, n_steps, cond = z["states"], z["n_steps"], z["condition"]
    X = np.concatenate([states[i, :max(int(n), 1)] for i, n in enumerate(n_steps)])
    C = np.concatenate([np.repeat(np.atleast_1d(cond[i])[None], max(int(n), 1), axis=0)
                        for i, n in enumerate(n_steps)])
    return X, C.reshape(len(X), -1)
