import zipfile

import numpy as np
import pytest

from toil.errors import GeneratorFileError
from toil.generator import ControllerSpec, FeatureScaler, TrajectoryGenerator, build_local_controller
from toil.learners.forest import RandomForest


def make_generator(domain, trajectories, spec, bandwidth=0.1):
    trajs = [t for t in trajectories if t]
    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajs]))
    fb = (0,) if spec.feedback else ()
    gen = TrajectoryGenerator(domain, scaler, bandwidth, spec, fb)
    for t in trajs:
        gen.add(build_local_controller(domain, t, scaler, spec, fb))
    return gen


def test_scaler_keeps_constant_columns_finite():
    X = np.column_stack([np.arange(5.0), np.ones(5)])
    s = FeatureScaler().fit(X)
    assert np.all(np.isfinite(s.transform(X))) and s.scale_[1] == 1.0


def test_selection_picks_the_covering_controller_with_least_mmd(airplane, small_trajectories):
    gen = make_generator(airplane, small_trajectories, ControllerSpec("tvlqr", None, True))
    for k, c in enumerate(gen.controllers):
        sel = gen.select(c.features[5], with_scores=True)
        assert sel.covered and sel.index == k and sel.knot == 5
        covered = sel.scores <= gen.selector.thresholds + 1e-12
        assert sel.index == int(np.argmin(np.where(covered, sel.scores, np.inf)))


def test_uncovered_state_falls_back_to_least_mmd_and_says_so(airplane, small_trajectories):
    gen = make_generator(airplane, small_trajectories, ControllerSpec("tvlqr", None, True))
    far = gen.controllers[0].features[3] + 5.0
    sel = gen.select(far, with_scores=True)
    assert not sel.covered and sel.index == int(np.argmin(sel.scores))


@pytest.mark.parametrize("spec", [ControllerSpec("tvlqr", None, True),
                                  ControllerSpec("rf", RandomForest(5, bootstrap=False), True),
                                  ControllerSpec("rf_paper", RandomForest(5, bootstrap=True), False)],
                         ids=lambda s: s.name)
def test_save_load_round_trip_predicts_the_same_controls(airplane, small_trajectories, spec, tmp_path):
    gen = make_generator(airplane, small_trajectories, spec)
    path = tmp_path / "generator.npz"
    gen.save(path)
    loaded = TrajectoryGenerator.load(path, airplane)
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = gen.controllers[rng.integers(len(gen))]
        state = c.trajectory.states[rng.integers(c.trajectory.n_knots)] + rng.normal(0, 0.3, 4)
        cond = c.trajectory.condition + rng.normal(0, 0.5, 1)
        a, b = gen.act(state, cond), loaded.act(state, cond)
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1] and a[2].index == b[2].index


def test_tampered_truncated_and_foreign_files_are_rejected(airplane, small_trajectories, tmp_path):
    gen = make_generator(airplane, small_trajectories, ControllerSpec("tvlqr", None, True))
    path = tmp_path / "g.npz"
    gen.save(path)
    data = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(GeneratorFileError, match="truncated or corrupt"):
        TrajectoryGenerator.load(tmp_path / "trunc.npz", airplane)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["c0_gains"] = arrays["c0_gains"] * 2
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(GeneratorFileError, match="checksum"):
        TrajectoryGenerator.load(tmp_path / "tampered.npz", airplane)
    np.savez(tmp_path / "pickled.npz", meta=np.array([object()], dtype=object))
    with pytest.raises(GeneratorFileError):
        TrajectoryGenerator.load(tmp_path / "pickled.npz", airplane)
    assert zipfile.is_zipfile(path)
