import dataclasses

import numpy as np

from toil.learners.tvlqr import linearize_step, tvlqr_gains
from toil.rollout import rollout
from toil.domain import Task


def test_linearization_matches_a_finite_difference_of_the_simulator(airplane):
    x, u, dt, p = np.array([1.0, 5.0, 0.2, 0.1]), np.array([0.3]), 0.6, np.array([14.0, 1.0])
    A, B = linearize_step(airplane, x, u, dt, p, feedback_params=(0,))
    n = airplane.n_substeps(dt)
    eps = 1e-4
    base = lambda xx, uu, dd, pp: airplane.step_batch(xx[None], uu[None], np.array([dd]), pp[None], n)[0]  # noqa: E731
    for i in range(4):
        e = np.zeros(4); e[i] = eps
        np.testing.assert_allclose(A[:4, i], (base(x + e, u, dt, p) - base(x - e, u, dt, p)) / (2 * eps), atol=1e-6)
    np.testing.assert_allclose(B[:4, 1], (base(x, u, dt + eps, p) - base(x, u, dt - eps, p)) / (2 * eps), atol=1e-6)
    dp = np.array([eps, 0.0])
    np.testing.assert_allclose(A[:4, 4], (base(x, u, dt, p + dp) - base(x, u, dt, p - dp)) / (2 * eps), atol=1e-6)
    assert A[4, 4] == 1.0 and np.all(B[4] == 0)


def test_feedback_corrects_a_perturbed_start(airplane, small_trajectories):
    from toil.generator import ControllerSpec, FeatureScaler, TrajectoryGenerator, build_local_controller

    traj = small_trajectories[0]
    scaler = FeatureScaler().fit(airplane.features(traj.states, traj.condition))
    results = {}
    for feedback in (True, False):
        spec = ControllerSpec("t", None, feedback)
        gen = TrajectoryGenerator(airplane, scaler, 0.1, spec, (0,) if feedback else ())
        gen.add(build_local_controller(airplane, traj, scaler, spec, (0,) if feedback else ()))
        task = Task(traj.params, traj.condition)
        x0 = airplane.x0 + np.array([0.6, 0.0, 0.03, 0.0])
        r = rollout(airplane, lambda s, c, t: gen.act(s, c), task, 40, x0=x0)
        results[feedback] = r
    assert results[True].success
    gains = tvlqr_gains(airplane, traj, (0,))
    assert gains.shape == (traj.horizon, 2, 5) and np.all(np.isfinite(gains))


def test_multiple_model_gains_reduce_to_tvlqr_for_one_model_and_differ_for_a_spread(airplane, small_trajectories):
    traj = small_trajectories[0]
    single = tvlqr_gains(airplane, traj)
    np.testing.assert_allclose(tvlqr_gains(airplane, traj, (), [traj.params]), single)
    np.testing.assert_allclose(tvlqr_gains(airplane, traj, (), [traj.params, traj.params]), single)
    low, high = traj.params * np.array([1.0, 0.5]), traj.params * np.array([1.0, 2.0])
    shared = tvlqr_gains(airplane, traj, (), [low, high])
    assert shared.shape == single.shape and np.all(np.isfinite(shared))
    for params in (low, high):  # one law for both gains: neither one's own TVLQR
        own = tvlqr_gains(airplane, dataclasses.replace(traj, params=params))
        assert np.abs(shared - own).max() > 1e-3
