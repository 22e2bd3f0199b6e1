"""The compiled hot path (toil/compiled.py) gives what the reference path gives."""

import numpy as np
import pytest

from toil.detectors import KNNDistance
from toil.generator import ControllerSpec, FeatureScaler, TrajectoryGenerator, build_local_controller
from toil.learners.forest import RandomForest
from toil.learners.mlp import MLPEnsemble
from toil.rollout import generator_policy, rollout, rollout_batch

SPECS = {"tvlqr": ControllerSpec("tvlqr", None, True),
         "rf": ControllerSpec("rf", RandomForest(5, bootstrap=False), True),
         "rf_paper": ControllerSpec("rf_paper", RandomForest(5, bootstrap=True), False),
         "mlp": ControllerSpec("mlp", MLPEnsemble(3, hidden=8, depth=2, max_iter=60), True),
         "mlp_tube": ControllerSpec("mlp", MLPEnsemble(3, hidden=8, depth=1, max_iter=60), True, fit_on="tube",
                                    tube_samples=3)}
DETECTORS = {"mmd": None, "knn": KNNDistance(1), "knn3": KNNDistance(3)}


def make_generator(domain, trajectories, spec, detector=None, bandwidth=0.1):
    trajs = [t for t in trajectories if t]
    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajs]))
    fb = (0,) if spec.feedback else ()
    gen = TrajectoryGenerator(domain, scaler, None if detector is not None else bandwidth, spec, fb,
                              detector=detector)
    for t in trajs:
        gen.add(build_local_controller(domain, t, scaler, spec, fb))
    return gen


def probe_states(gen, n, seed=0):
    """States on, near and far from the controllers' knots, at nearby and far conditions."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        c = gen.controllers[rng.integers(len(gen))].trajectory
        state = c.states[rng.integers(c.n_knots)].copy()
        cond = c.condition.copy()
        if i % 4:
            state += rng.normal(0, [0.3, 0.3, 0.1, 0.1][: len(state)]) * (1 + 10 * (i % 4 == 3))
            cond += rng.normal(0, 1.0 if i % 4 == 3 else 0.3, len(cond))
        out.append((state, cond))
    return out


@pytest.fixture(scope="module", params=sorted(SPECS))
def learner(request):
    return request.param


@pytest.mark.parametrize("detector", sorted(DETECTORS))
@pytest.mark.slow
def test_compiled_act_equals_reference_act(airplane, small_trajectories, learner, detector):
    gen = make_generator(airplane, small_trajectories, SPECS[learner], DETECTORS[detector])
    assert gen.compiled_policy is not None  # the airplane opts in (domains/airplane/hot_path.py)
    n_uncovered = 0
    for state, cond in probe_states(gen, 120):
        u, dt, sel = gen.act(state, cond)
        u_ref, dt_ref, ref = gen.act_reference(state, cond, with_scores=True)
        assert (sel.index, sel.covered, sel.knot) == (ref.index, ref.covered, ref.knot)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)
        assert abs(dt - dt_ref) <= 1e-12
        fast_select = gen.select(gen.feature_row(state, cond))
        assert tuple(fast_select[:3]) == tuple(ref[:3])
        n_uncovered += not ref.covered
    assert 0 < n_uncovered < 120  # both branches of the selection were exercised


def test_pruning_never_changes_the_pick_even_when_every_controller_is_far(airplane, small_trajectories):
    gen = make_generator(airplane, small_trajectories, SPECS["tvlqr"])
    for state, cond in probe_states(gen, 40, seed=3):
        for shift in (0.0, 3.0, 40.0):  # far in speed: bounds prune, far in state: nothing covers
            u, dt, sel = gen.act(state + shift, cond + shift)
            u_ref, dt_ref, ref = gen.act_reference(state + shift, cond + shift)
            assert tuple(sel[:3]) == tuple(ref[:3]) and abs(dt - dt_ref) <= 1e-12


@pytest.mark.slow
def test_act_batch_rows_equal_single_acts(airplane, small_trajectories, learner):
    gen = make_generator(airplane, small_trajectories, SPECS[learner])
    probes = probe_states(gen, 50, seed=1)
    X, C = np.array([p[0] for p in probes]), np.array([p[1] for p in probes])
    for g in (gen, gen.with_compiled(False)):
        U, DT, sel = g.act_batch(X, C)
        for r, (x, c) in enumerate(probes):
            u, dt, s = g.act(x, c)
            np.testing.assert_array_equal(U[r], u)
            assert DT[r] == dt and (sel.index[r], sel.covered[r], sel.knot[r]) == tuple(s[:3])


@pytest.mark.parametrize("compiled", [True, False])
def test_rollout_batch_equals_one_by_one(airplane, small_trajectories, compiled):
    gen = make_generator(airplane, small_trajectories, SPECS["rf"]).with_compiled(compiled)
    tasks = airplane.sample_tasks(7, np.random.default_rng(9))
    single = [rollout(airplane, generator_policy(gen), t, 30) for t in tasks]
    batch = rollout_batch(airplane, gen, tasks, 30)
    for a, b in zip(single, batch):
        for key in ("states", "controls", "durations", "selected", "covered"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        assert (a.outcome, a.n_steps, a.success) == (b.outcome, b.n_steps, b.success)
    assert any(r.success for r in single)


def test_fast_and_reference_rollouts_have_the_same_verdicts(airplane, small_trajectories):
    gen = make_generator(airplane, small_trajectories, SPECS["tvlqr"])
    tasks = airplane.sample_tasks(6, np.random.default_rng(4))
    fast = [rollout(airplane, generator_policy(gen), t, 30) for t in tasks]
    ref = [rollout(airplane, generator_policy(gen.with_compiled(False)), t, 30) for t in tasks]
    for a, b in zip(fast, ref):
        assert a.outcome == b.outcome and np.array_equal(a.selected, b.selected)
        np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-9)


def test_a_domain_without_a_spec_or_breaking_its_promise_uses_the_reference_path(airplane, small_trajectories):
    from domains.airplane.domain import AirplaneDomain

    class Unlisted(AirplaneDomain):  # offers no HotPath capability
        hot_path_spec = None

    class Liar(AirplaneDomain):  # promises the airplane's clip, clips differently
        def hot_path_spec(self):
            from domains.airplane.hot_path import hot_path_spec
            return hot_path_spec(self)

        def clip_control(self, control, duration, nominal_duration):
            return np.clip(control, -1.0, 1.0), float(duration)

    for cls in (Unlisted, Liar):
        domain = cls(obstacles=[list(o) for o in airplane.obstacles])
        gen = make_generator(domain, small_trajectories, SPECS["tvlqr"])
        assert gen.compiled_policy is None and gen.policy_path != "compiled"
        x, c = probe_states(gen, 1)[0]
        u, dt, sel = gen.act(x, c)
        u_ref, dt_ref, ref = gen.act_reference(x, c)
        assert sel.index == ref.index and dt == dt_ref


@pytest.mark.parametrize("detector", ["mmd", "knn"])
def test_save_load_round_trip_mlp_and_knn(airplane, small_trajectories, tmp_path, detector):
    gen = make_generator(airplane, small_trajectories, SPECS["mlp"], DETECTORS[detector])
    path = tmp_path / "g.npz"
    gen.save(path)
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    loaded = TrajectoryGenerator.load(path, airplane)
    assert type(loaded.detector) is type(gen.detector) and loaded.detector.get_params() == gen.detector.get_params()
    assert loaded.spec.regressor.get_params() == gen.spec.regressor.get_params() and loaded.spec.fit_on == gen.spec.fit_on
    for state, cond in probe_states(gen, 30, seed=2):
        for a, b in ((gen.act(state, cond), loaded.act(state, cond)),
                     (gen.act_reference(state, cond), loaded.act_reference(state, cond))):
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1] == b[1] and tuple(a[2][:3]) == tuple(b[2][:3])


def _ball_airplane(radius_promised, radius_used):
    """The airplane with a norm-bounded control: boxed to +-u_max, then into a ball."""
    from domains.airplane.domain import AirplaneDomain
    from toil.types import HotPathSpec

    class BallAirplane(AirplaneDomain):
        def hot_path_spec(self):
            u = float(self.u_max)
            return HotPathSpec(wrap_columns=(2,), control_low=(-u,), control_high=(u,),
                               duration_clip=tuple(float(v) for v in self.dt_clip),
                               control_norm_bound=radius_promised * u)

        def clip_control(self, control, duration, nominal_duration):
            u, dt = super().clip_control(control, duration, nominal_duration)
            norm = float(np.linalg.norm(u))
            r = radius_used * float(self.u_max)
            return (u * (r / norm) if norm > r else u), dt
    return BallAirplane


def test_a_norm_bounded_control_takes_the_compiled_path(airplane, small_trajectories):
    domain = _ball_airplane(0.5, 0.5)(obstacles=[list(o) for o in airplane.obstacles])
    gen = make_generator(domain, small_trajectories, SPECS["tvlqr"])
    assert gen.policy_path == "compiled"
    clipped = 0
    for state, cond in probe_states(gen, 80, seed=3):
        u, dt, sel = gen.act(state, cond)
        u_ref, dt_ref, ref = gen.act_reference(state, cond)
        assert (sel.index, sel.covered, sel.knot) == (ref.index, ref.covered, ref.knot)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-9)
        assert abs(dt - dt_ref) <= 1e-9
        clipped += bool(abs(abs(u_ref[0]) - 0.5 * domain.u_max) < 1e-12)
    assert clipped  # some probes hit the ball, not only the box
    liar = _ball_airplane(0.5, 0.4)(obstacles=[list(o) for o in airplane.obstacles])  # a ball it does not keep
    assert make_generator(liar, small_trajectories, SPECS["tvlqr"]).policy_path != "compiled"


def test_the_kernels_ball_clip_is_the_specs_in_several_dimensions():
    from toil.compiled import ControlTables, _feedback_and_clip
    from toil.policy_paths import reference_clip
    from toil.types import HotPathSpec

    spec = HotPathSpec(wrap_columns=(), control_low=(-1.0, -2.0, -np.inf), control_high=(1.0, 2.0, np.inf),
                       duration_clip=(0.5, 2.0), control_norm_bound=1.5)
    du, dx = 3, 2
    ctl = ControlTables(states=np.zeros((1, 2, dx)), ff=np.ones((1, 1, du + 1)), horizons=np.ones(1, np.int64),
                        gains=np.zeros((1, 1, du + 1, dx)), has_gains=0, n_fb=0, traj_cond=np.zeros((1, 1)),
                        wrap=np.zeros(dx, np.bool_), bounds=np.array([spec.control_low, spec.control_high]),
                        dt_clip=np.array(spec.duration_clip), norm_bound=spec.control_norm_bound)
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = rng.normal(0, 3, du + 1)
        u, dt = _feedback_and_clip(np.zeros(dx), np.zeros(1), 0, 0, w.copy(), tuple(ctl))
        u_ref, dt_ref = reference_clip(spec, w[:du], w[du], 1.0)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)
        assert np.linalg.norm(u) <= 1.5 + 1e-12 and abs(dt - dt_ref) <= 1e-12


@pytest.mark.parametrize("learner_name", ["tvlqr", "mlp"])
@pytest.mark.parametrize("index", [False, True])
@pytest.mark.slow
def test_the_direct_step_equals_the_dispatched_one(airplane, small_trajectories, learner_name, index):
    """`CompiledPolicy.act` passes one `StepTables` to its compiled specialization, called without
    the dispatcher: the same (u, dt, controller, covered, knot) as `act_one` on the tables' tuples,
    whatever the inputs' flavour (lists, read-only, strided, integers); a fresh u each call; other
    shapes go to the dispatcher, which refuses them."""
    import toil.compiled as compiled

    gen = make_generator(airplane, small_trajectories, SPECS[learner_name])
    policy = gen.compiled_policy.with_index(index)
    assert policy.selection_method == ("indexed" if index else "brute_force")
    args = policy._sel, policy._ctl, policy._reg, policy._idx
    controls = []
    for i, (state, cond) in enumerate(probe_states(gen, 40)):
        flavours = [state, list(state), np.repeat(state, 2)[::2], state.astype(np.float32).astype(int)]
        x = flavours[i % len(flavours)]
        if i % 5 == 0:
            x = np.asarray(x, float).copy()
            x.flags.writeable = False
        got = policy.act(x, cond)
        want = compiled.act_one(np.array(x, float), np.array(cond, float), *args)
        np.testing.assert_array_equal(got[0], want[0])
        assert got[1:] == tuple(want[1:])
        controls.append(got[0])
    assert len({id(u) for u in controls}) == len(controls)  # never a buffer handed out twice
    with pytest.raises(Exception):  # a matrix of states is not one state: numba's typing error
        policy.act(np.zeros((2, airplane.state_dim)), np.zeros(1))

# One process of `test_cached_dispatch_kernels_never_swap_bodies`: numba names a compiled function
# by qualname, argument types and a per-process counter. Two processes whose compile histories
# line up (as two pytest-xdist workers' often do; here the counter is set to the same value before
# each compile) give equal counter values to the functions they compile; where two different
# bodies get one name, a third use of the cache links one of them for both.
_CACHE_CHILD = r"""
import itertools, sys
import numpy as np
from numba.core.bytecode import FunctionIdentity
import toil.compiled as compiled
from toil.selection_index import build_selection_index

rng = np.random.default_rng(0)
K, n, d, gamma = 30, 5, 3, 2.0
data = rng.normal(0.0, 1.0, (K, n, d)) + 3.0 * rng.normal(0.0, 1.0, (K, 1, d))
d2 = ((data[:, :, None, :] - data[:, None, :, :]) ** 2).sum(-1)
gram = np.exp(-gamma * d2).mean(axis=(1, 2))
sizes, thr = np.full(K, n), np.full(K, 0.5)
box = np.stack([data[:, :, 2:].min(axis=1), data[:, :, 2:].max(axis=1)])
sel = (np.vstack([np.zeros(d), np.ones(d)]), data, sizes, 0, 0, gamma, gram, thr, np.array([2]), box)
idx = tuple(build_selection_index(data, sizes, gram, thr, 1e-12))
q = data[7, 2] + 5.0  # far from every plan: nothing covers


def truth(name):  # numpy: the least score (nothing covers q), or the nearest knot overall
    dq = ((data - q) ** 2).sum(-1)
    if name == "select_row":
        k = int(np.argmin(np.sqrt(np.maximum(1.0 - 2.0 * np.exp(-gamma * dq).mean(1) + gram, 0.0))))
        return k, False, int(np.argmin(dq[k]))
    k = int(np.argmin(dq.min(1)))
    return k, int(np.argmin(dq[k]))


compile_first = sys.argv[1]
for name in (compile_first, "select_row"):
    for uid, tables in ((1000, ()), (2000, idx)):
        if name == compile_first:  # a cache miss: compiled now
            FunctionIdentity._unique_ids = itertools.count(uid)
        got = getattr(compiled, name)(q, sel, tables)
        print(name, "indexed" if tables else "brute force", got, "numpy", truth(name))
        assert tuple(got) == truth(name), (name, tables != ())
"""


@pytest.mark.slow
def test_cached_dispatch_kernels_never_swap_bodies(tmp_path):
    """Select and nearest-controller dispatch compiled in two processes on one fresh numba cache
    (the second loads the first's select_row after compiling its own nearest_controller) both
    answer as numpy does: no two kernels share a compiled name (the CI failure of a fallback
    `rule_step` that returned the least-score controller as the nearest knot's)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"),
               PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))
    for first in ("select_row", "nearest_controller"):
        done = subprocess.run([sys.executable, "-c", _CACHE_CHILD, first], env=env, capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, done.stdout + done.stderr


def test_the_prefetch_hint_compiles_and_changes_nothing():
    """`_prefetch` (llvm.prefetch, used by the index search) builds on this llvmlite and is only a
    hint: the data it names reads back the same, whatever range it is given."""
    from numba import njit

    from toil.compiled import _prefetch

    @njit
    def prefetched_sum(a, start, nbytes):
        _prefetch(a, start, nbytes)
        s = 0.0
        for v in a.ravel():
            s += v
        return s

    a = np.arange(300.0).reshape(10, 30)
    expected = float(np.sum(a))
    for start, nbytes in ((0, a.nbytes), (3 * a.strides[0], a.strides[0]), (a.nbytes - 8, 8), (0, 0)):
        assert prefetched_sum(a, start, nbytes) == expected
