"""Baseline 2 of the paper: one regressor on all (features, control) pairs of the initial
oracle trajectories; no MMD, no further oracle calls. Also the policy DAgger refits.
"""

from __future__ import annotations

import time

import numpy as np
from sklearn.base import clone

from toil.generator import FeatureScaler
from toil.progress import Progress


class RegressorPolicy:
    """A single global regressor (x, condition) -> (u, dt), clipped to what the system accepts."""

    def __init__(self, domain, scaler: FeatureScaler, regressor, duration_range: tuple[float, float]):
        self.domain = domain
        self.scaler = scaler
        self.regressor = regressor
        self.duration_range = duration_range

    def __call__(self, state, condition, step):
        row = self.scaler.transform(self.domain.features(np.asarray(state)[None], condition))
        w = np.asarray(self.regressor.predict(row), float).reshape(-1)
        dt = float(np.clip(w[-1], *self.duration_range))
        u, dt = self.domain.clip_control(w[:-1], dt, dt)
        return u, dt, None


def trajectory_pairs(domain, trajectories):
    """(features, [u, dt]) rows of every knot that has a control."""
    X = np.vstack([domain.features(t.states[:-1], t.condition) for t in trajectories])
    Y = np.vstack([np.column_stack([t.controls, t.durations]) for t in trajectories])
    return X, Y


def initial_trajectories(ctx):
    """One oracle call from x0 per training task (failures counted, not used)."""
    from toil.oracle_store import CallSpec

    from toil.rollout import start_state  # a training task's own start (train_disturbance_level > 0)

    results = ctx.ledger.solve_many([CallSpec(start_state(ctx.domain, task), task, "initial", {"task_index": i})
                                     for i, task in enumerate(ctx.train_tasks)])
    trajs = [t for t in results if t]
    if not trajs:
        raise RuntimeError("the oracle failed on every training task; nothing to learn from")
    return trajs


def fit_policy(domain, scaler, prototype, X, Y) -> RegressorPolicy:
    regressor = clone(prototype).fit(scaler.transform(X), Y)
    return RegressorPolicy(domain, scaler, regressor, (float(Y[:, -1].min()), float(Y[:, -1].max())))


def run(ctx):
    from hydra.utils import instantiate

    from toil.rollout import rollout

    t0 = time.perf_counter()
    trajs = initial_trajectories(ctx)
    X, Y = trajectory_pairs(ctx.domain, trajs)
    scaler = FeatureScaler().fit(X)
    policy = fit_policy(ctx.domain, scaler, instantiate(ctx.cfg.algo.regressor, _convert_="all"), X, Y)
    metrics = {"learner": ctx.cfg.algo.regressor_name, "training_time_s": time.perf_counter() - t0,
               "oracle_calls": ctx.ledger.calls, "oracle_failures": ctx.ledger.failures,
               "oracle_solve_time_s": ctx.ledger.solve_time_s, "n_controllers": 1, "n_pairs": len(X), "policy_path": "regressor"}
    rollouts = [rollout(ctx.domain, policy, task, ctx.cfg.max_steps)
                for task in Progress("evaluation rollouts", total=len(ctx.test_tasks)).iterate(ctx.test_tasks)]
    return rollouts, metrics, None
