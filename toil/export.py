"""Export a trained generator's stateless selection rule as one ONNX graph (deployment).

    from toil.export import export_onnx
    export_onnx(generator, "generator.onnx")     # or: python scripts/export.py run_dir=DIR

The graph is Algorithm 2 plus one control, for a batch, in float64, exactly the reference
path's math (`TrajectoryGenerator.select_reference` / `act_reference`):

    row      = ([state, condition] - mean) / scale                    (the FeatureScaler)
    d2[k, i] = |row - knot_i of controller k|^2                        (every knot, every controller)
    score_k  = sqrt(max(1 - 2 sum_i w_ki exp(-gamma d2[k, i]) + gram_k, 0))   (MMD, cached Gram terms)
             | sqrt(kk-th smallest d2[k, :])                           (k-NN distance)
    covered  = score_k <= threshold_k + 1e-12
    k*       = argmin over covered controllers, else argmin over all   (first of equals)
    knot     = argmin_i d2[k*, i];  j = min(knot, horizon_k* - 1)
    w        = [u_j, dt_j] (tvlqr) | the MLP ensemble's mean at row (mlp)
    w       -= K_j [x - x_j (heading wrapped); condition - condition*]  (TVLQR feedback, if any)
    control  = clip(w[:du], low, high) (then into the ball |u| <= r of a norm-bounded control)
    duration = clip(w[du], lo dt_j, hi dt_j)

Inputs `state` (B, state_dim) and `condition` (B, condition_dim), float64; outputs
`control` (B, control_dim) float64, `duration` (B,) float64 and `controller` (B,) int64.

What it cannot represent is refused with an `ExportError` naming it (the CLI exits 2):
a domain without a `HotPathSpec` (its features are not `[state, condition]`, or its clip is
not a box), a stateful selection rule (sticky / progress / knot_query /
fallback=nearest_knot / identify), detectors other than mmd / knn, forest regressors.
onnx is imported here only (`pip install -e ".[export]"`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

OPSET = 17
INPUTS = ("state", "condition")
OUTPUTS = ("control", "duration", "controller")
_COVER_TOL = 1e-12  # the reference path's `score <= threshold + 1e-12`


class ExportError(ValueError):
    """The generator has a part the exported graph cannot represent (the message says which)."""


def export_problems(generator) -> list[str]:
    """Why `generator` cannot be exported (empty when it can)."""
    from toil.compiled import find_hot_path_spec
    from toil.learners.mlp import MLPEnsemble

    problems = []
    if not generator.controllers:
        return ["the generator has no controllers"]
    domain = generator.domain
    if find_hot_path_spec(domain) is None:
        problems.append(f"domain {domain.name!r} describes no HotPathSpec (its features are not "
                        "[state, condition] with a box clip), so the graph cannot compute its features and clip")
    if generator.rule.stateful:
        r = generator.rule
        problems.append(f"the selection rule is stateful (sticky={r.sticky}, progress={r.progress}, "
                        f"knot_query={r.knot_query}, fallback={r.fallback}, identify={r.identify}); only the paper's stateless "
                        "rule (Algorithm 2) is exported")
    if generator.recovery:
        problems.append(f"the generator has {len(generator.recovery)} recovery plans (toil/recovery.py), "
                        "which run per episode outside the per-step graph")
    if generator.start_rating is not None:
        problems.append(f"the generator has a start rating of {len(generator.start_rating.candidates)} plans "
                        "(toil/start_rating.py), which chooses each episode's plan outside the per-step graph")
    kind = generator.selector.kind  # every stacked detector names its kind (toil/detectors contract)
    if kind not in ("mmd", "knn"):
        problems.append(f"detector {type(generator.detector).__name__} (kind {kind!r}): only mmd and knn are exported")
    regs = {type(c.regressor).__name__ for c in generator.controllers if c.regressor is not None}
    if regs - {MLPEnsemble.__name__}:
        problems.append(f"regressor {sorted(regs - {MLPEnsemble.__name__})}: only tvlqr (no regressor) and mlp "
                        "learners are exported")
    if any(c.regressor is None for c in generator.controllers) and regs:
        problems.append("controllers mix a regressor with none")
    mlps = [c.regressor for c in generator.controllers if isinstance(c.regressor, MLPEnsemble)]
    if mlps and (len({tuple(W.shape for W in m.weights_) for m in mlps}) != 1
                 or len({m.activation for m in mlps}) != 1):
        problems.append("MLP ensembles of different shapes or activations")
    if len({c.gains is not None for c in generator.controllers}) > 1 or len(
            {len(c.feedback_params) for c in generator.controllers}) > 1:
        problems.append("controllers differ in their feedback")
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
    """The ONNX ModelProto of `generator`'s stateless rule (raises ExportError if it cannot)."""
    import onnx
    from onnx import TensorProto, helper

    from toil.compiled import find_hot_path_spec

    check_exportable(generator)
    spec = find_hot_path_spec(generator.domain)
    T = _tables(generator)
    K, Nc, du, dx = T["K"], T["Nc"], T["du"], T["dx"]
    dc = T["traj_cond"].shape[1]
    _, n_max, d = T["data"].shape
    g = _Graph(onnx)
    i64 = lambda v: g.const(np.asarray(v, np.int64), "i")  # noqa: E731

    # features: the scaler's standardization of [state, condition] -----------------------------
    feat = g.op("Concat", "state", "condition", axis=1, hint="features")
    scaler = generator.scaler
    row = g.op("Div", g.op("Sub", feat, g.const(scaler.mean_, "mean")), g.const(scaler.scale_, "scale"), hint="row")

    # squared distances to every knot of every controller: (B, K, n_max) ---------------------------
    diff = g.op("Sub", g.op("Unsqueeze", row, i64([1])), g.const(T["data"].reshape(K * n_max, d), "knots"))
    d2 = g.op("ReduceSum", g.op("Mul", diff, diff), i64([2]), keepdims=0)
    batch = g.op("Gather", g.op("Shape", "state"), i64(0), axis=0, hint="B")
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
    else:  # k-NN: the kk-th smallest squared distance, kk = min(n_neighbors, size) per controller
        n_nb = int(sel.n_neighbors)
        kk = np.minimum(n_nb, T["sizes"]) - 1
        if n_nb == 1:
            kth = g.op("ReduceMin", d2_padded, axes=[2], keepdims=0)
        else:
            top = min(n_nb, n_max)
            values, _ = g.op("TopK", d2_padded, i64([top]), axis=2, largest=0, sorted=1, n_out=2)
            idx = g.op("Expand", g.const(kk.reshape(1, K, 1), "kk"), g.op("Concat", g.op("Unsqueeze", batch, i64([0])),
                                                                          i64([K, 1]), axis=0))
            kth = g.op("Squeeze", g.op("GatherElements", values, idx, axis=2), i64([2]))
        score = g.op("Sqrt", kth, hint="score")

    # Algorithm 2: least-score covered controller, else least-score overall -----------------------
    covered = g.op("LessOrEqual", score, g.const(T["thr"], "thresholds"), hint="covered_mask")
    inf = g.const(np.inf)
    any_cov = g.op("ReduceMax", g.op("Cast", covered, to=TensorProto.DOUBLE), axes=[1], keepdims=1)
    masked = g.op("Where", covered, score, inf)
    choice = g.op("Where", g.op("Greater", any_cov, g.const(0.0)), masked, score)
    k_sel = g.op("ArgMin", choice, axis=1, keepdims=0, select_last_index=0, hint="k")

    # nearest knot of the chosen controller, the step index j ----------------------------------------
    idx = g.op("Expand", g.op("Unsqueeze", k_sel, i64([1, 2])),
               g.op("Concat", g.op("Unsqueeze", batch, i64([0])), i64([1, n_max]), axis=0))
    d2_k = g.op("GatherElements", d2_padded, idx, axis=1)  # (B, 1, n_max)
    knot = g.op("Squeeze", g.op("ArgMin", d2_k, axis=2, keepdims=1, select_last_index=0), i64([1, 2]))
    j = g.op("Min", knot, g.op("Gather", i64(T["horizon_m1"]), k_sel, axis=0), hint="j")
    flat = g.op("Add", g.op("Mul", k_sel, i64(Nc)), j, hint="kj")

    # feed-forward: the nominal control, or the MLP ensemble's mean at the feature row --------------
    mlp = generator.controllers[0].regressor
    if mlp is None:
        w = g.op("Gather", g.const(T["ff"], "feed_forward"), flat, axis=0)
    else:
        w = _mlp_graph(g, generator, row, k_sel, i64)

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

    # the domain's box clip ----------------------------------------------------------------------
    u = g.op("Slice", w, i64([0]), i64([du]), i64([1]), i64([1]))
    lo_u, hi_u = np.asarray(spec.control_low, float), np.asarray(spec.control_high, float)
    u = g.op("Min", g.op("Max", u, g.const(lo_u, "u_low")), g.const(hi_u, "u_high"))
    if spec.control_norm_bound is not None:  # a norm-bounded control: into the ball after the box
        norm = g.op("Sqrt", g.op("ReduceSum", g.op("Mul", u, u), i64([1]), keepdims=1))
        radius = g.const(float(spec.control_norm_bound), "u_radius")
        scale = g.op("Min", g.const(1.0), g.op("Div", radius, g.op("Max", norm, g.const(1e-300))))
        u = g.op("Mul", u, scale, hint="u_ball")
    g.nodes.append(helper.make_node("Identity", [u], ["control"]))
    dt = g.op("Squeeze", g.op("Slice", w, i64([du]), i64([du + 1]), i64([1]), i64([1])), i64([1]))
    nominal = g.op("Gather", g.const(T["nominal_dt"], "nominal_dt"), flat, axis=0)
    lo, hi = spec.duration_clip
    dt = g.op("Min", g.op("Max", dt, g.op("Mul", g.const(float(lo)), nominal)), g.op("Mul", g.const(float(hi)), nominal))
    g.nodes.append(helper.make_node("Identity", [dt], ["duration"]))
    g.nodes.append(helper.make_node("Identity", [k_sel], ["controller"]))

    dbl = TensorProto.DOUBLE
    graph = helper.make_graph(
        g.nodes, "toil_generator",
        [helper.make_tensor_value_info("state", dbl, ["B", dx]), helper.make_tensor_value_info("condition", dbl, ["B", dc])],
        [helper.make_tensor_value_info("control", dbl, ["B", du]), helper.make_tensor_value_info("duration", dbl, ["B"]),
         helper.make_tensor_value_info("controller", TensorProto.INT64, ["B"])],
        initializer=g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="toil",
                              doc_string="TOIL trajectory generator: stateless selection rule (Algorithm 2) + control")
    model.ir_version = min(model.ir_version, 8)  # readable by onnxruntime >= 1.10
    meta = {"domain": generator.domain.name, "learner": generator.spec.name, "detector": sel.kind,
            "n_controllers": str(K), "state_dim": str(dx), "condition_dim": str(dc), "control_dim": str(du),
            "dtype": "float64"}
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


def export_onnx(generator, path) -> str:
    """Write `generator`'s stateless rule to `path` (.onnx); returns the path."""
    from toil.oracle_store import atomic_write_bytes

    model = build_model(generator)
    atomic_write_bytes(Path(path), model.SerializeToString())
    return str(path)


def onnx_session(path_or_model):
    """An onnxruntime session on one thread (the per-step latency a deployment sees)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    source = str(path_or_model) if isinstance(path_or_model, (str, Path)) else path_or_model.SerializeToString()
    return ort.InferenceSession(source, opts, providers=["CPUExecutionProvider"])


def onnx_act(session, states, conditions):
    """(control (B, du), duration (B,), controller (B,)) from an exported generator."""
    X = np.ascontiguousarray(np.atleast_2d(states), dtype=np.float64)
    C = np.ascontiguousarray(conditions, dtype=np.float64).reshape(len(X), -1)
    return tuple(session.run(list(OUTPUTS), {"state": X, "condition": C}))


def parity(generator, session, states, conditions) -> dict:
    """The exported graph against `generator.act` on each (state, condition): max abs differences
    of control and duration, and the number of rows whose controller differs."""
    U, DT, K = onnx_act(session, states, conditions)
    du_max, dt_max, k_diff = 0.0, 0.0, 0
    for i, (x, c) in enumerate(zip(states, conditions)):
        u, dt, s = generator.act(x, c)
        du_max = max(du_max, float(np.max(np.abs(np.asarray(u, float).reshape(-1) - U[i]))))
        dt_max = max(dt_max, abs(float(dt) - float(DT[i])))
        k_diff += int(s.index != int(K[i]))
    return {"n_states": len(states), "max_abs_control": du_max, "max_abs_duration": dt_max,
            "controller_mismatches": k_diff}


def rollout_queries(rollouts_path) -> tuple[np.ndarray, np.ndarray]:
    """Every (state, condition) a run's test rollouts acted on (rollouts.npz)."""
    with np.load(rollouts_path, allow_pickle=False) as z:
        states, n_steps, cond = z["states"], z["n_steps"], z["condition"]
    X = np.concatenate([states[i, :max(int(n), 1)] for i, n in enumerate(n_steps)])
    C = np.concatenate([np.repeat(np.atleast_1d(cond[i])[None], max(int(n), 1), axis=0)
                        for i, n in enumerate(n_steps)])
    return X, C.reshape(len(X), -1)
