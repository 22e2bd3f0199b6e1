"""Baseline 2 of the paper: one regressor on all (features, control) pairs of the initial
oracle trajectories; no MMD, no further oracle calls. Also the policy DAgger refits.
"""

from __future__ import annotations

import time

from pathlib import Path

import numpy as np
from omegaconf import OmegaConf
from sklearn.base import clone

from toil.errors import ConfigError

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


def given_answers(ctx, whole_plans: bool):
    """The oracle answers a baseline is given, and how many TOIL's run had. With `algo.answers_from`
    (a TOIL run directory; scripts/benchmark.py names the benchmark's own TOIL row) the same answers
    TOIL had, each charged as a reused call (its solve time added to training); `whole_plans`
    keeps only those solved from the domain's start (a look-up table cannot use a mid-rollout
    plan). Without it: one initial call per training task. Returns (trajectories, calls, time_s)."""
    from toil.oracle_store import load_saved_calls

    run = OmegaConf.select(ctx.cfg, "algo.answers_from", default=None)
    if run is None:
        trajs = initial_trajectories(ctx)
        return trajs, ctx.ledger.calls, ctx.ledger.solve_time_s
    folder = Path(run) if Path(run).name == "oracle" else Path(run) / "oracle"
    saved = [entry for _, entry in sorted(load_saved_calls(folder).items())]
    if not saved:
        raise ConfigError("algo.answers_from", str(run), "holds no oracle answers (expected a TOIL run directory)")
    x0 = np.asarray(ctx.domain.x0, float)
    trajs = [t for t, event in saved if t and (not whole_plans or np.array_equal(np.asarray(event["x0"], float), x0))]
    if not trajs:
        raise ConfigError("algo.answers_from", str(run), "holds no successful plan this baseline can use")
    return trajs, len(saved), float(sum(float(event.get("time_s") or 0.0) for _, event in saved))


def fit_policy(domain, scaler, prototype, X, Y) -> RegressorPolicy:
    regressor = clone(prototype).fit(scaler.transform(X), Y)
    return RegressorPolicy(domain, scaler, regressor, (float(Y[:, -1].min()), float(Y[:, -1].max())))


def run(ctx):
    from hydra.utils import instantiate

    from toil.rollout import rollout

    t0 = time.perf_counter()
    trajs, calls, solve_time = given_answers(ctx, whole_plans=False)
    X, Y = trajectory_pairs(ctx.domain, trajs)
    scaler = FeatureScaler().fit(X)
    policy = fit_policy(ctx.domain, scaler, instantiate(ctx.cfg.algo.regressor, _convert_="all"), X, Y)
    metrics = {"learner": ctx.cfg.algo.regressor_name, "training_time_s": time.perf_counter() - t0 + solve_time
               - ctx.ledger.solve_time_s, "oracle_calls": calls, "oracle_answers_used": len(trajs),
               "oracle_failures": ctx.ledger.failures, "oracle_solve_time_s": solve_time, "n_controllers": 1,
               "n_pairs": len(X), "policy_path": "regressor"}
    rollouts = [rollout(ctx.domain, policy, task, ctx.cfg.max_steps)
                for task in Progress("evaluation rollouts", total=len(ctx.test_tasks)).iterate(ctx.test_tasks)]
    return rollouts, metrics, None
