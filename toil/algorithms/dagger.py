"""Baseline 3 of the paper: DAgger (Ross, Gordon and Bagnell 2011) with the trajectory
optimizer as the expert.

Iteration i rolls out the mixture beta_i * expert + (1 - beta_i) * learner on every training
task, calls the oracle at every visited state to label it with the first control and duration
of its plan, aggregates the labels and refits one global regressor. beta_i = beta0 * decay^i
(beta_0 = 1: the first iteration follows the expert). Every label is one oracle call.

Labels come from a plan with the *remaining* knot budget (N - t knots at step t, at least
`min_intervals`): labelling with the first step of a fresh N-knot plan shrinks each step
geometrically, so the learned policy would never arrive. The returned policy is the iterate
with the best validation success (as Ross et al. choose), which costs no oracle call.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from toil.algorithms.supervised import fit_policy, initial_trajectories, trajectory_pairs
from toil.errors import ConfigError
from toil.generator import FeatureScaler
from toil.rollout import rollout

log = logging.getLogger(__name__)


class KnotBudgetOracles:
    """The configured oracle, built once per knot count on first use."""

    def __init__(self, oracle_cfg, domain):
        self.oracle_cfg, self.domain, self._cache = oracle_cfg, domain, {}
        self.n_intervals = int(oracle_cfg.n_knots) - 1

    def for_intervals(self, n: int):
        if n not in self._cache:
            from hydra.utils import instantiate

            self._cache[n] = instantiate(self.oracle_cfg, domain=self.domain, n_knots=n + 1, _convert_="all")
        return self._cache[n]


def mixture_rollout(ctx, task, task_index, learner, oracles, beta, min_intervals, rng, iteration):
    """Execute the beta-mixture on one task; label every visited state with the oracle."""
    X, Y = [], []

    def policy(state, condition, step):
        n = max(oracles.n_intervals - step, min_intervals)
        label = ctx.ledger.solve(state, task, reason="dagger_label", oracle=oracles.for_intervals(n),
                                 task_index=task_index, step=step, iteration=iteration)
        if label:
            X.append(ctx.domain.features(np.asarray(state)[None], condition)[0])
            Y.append(np.concatenate([label.controls[0], label.durations[:1]]))
        if label and (learner is None or rng.random() < beta):
            return label.controls[0], float(label.durations[0]), None
        if learner is None:  # the expert failed and there is no learner yet: nothing to execute
            return None, None, None
        return learner(state, condition, step)

    rollout(ctx.domain, policy, task, ctx.cfg.max_steps)
    return X, Y


def validation_success(ctx, policy) -> float:
    return float(np.mean([rollout(ctx.domain, policy, t, ctx.cfg.max_steps).success for t in ctx.val_tasks]))


def run(ctx):
    from hydra.utils import instantiate

    algo = ctx.cfg.algo
    if algo.iterations < 1 or not 0 <= algo.beta0 <= 1 or not 0 <= algo.beta_decay <= 1:
        raise ConfigError("algo", dict(algo), "need iterations >= 1 and beta0, beta_decay in [0, 1]")
    t0 = time.perf_counter()
    rng = np.random.default_rng([ctx.cfg.seed, 3])
    prototype = instantiate(algo.regressor, _convert_="all")
    oracles = KnotBudgetOracles(ctx.cfg.oracle, ctx.domain)
    # D0: the initial trajectories, as the supervised baseline
    X, Y = trajectory_pairs(ctx.domain, initial_trajectories(ctx))
    scaler = FeatureScaler().fit(X)  # fixed after D0, like TOIL's
    learner = fit_policy(ctx.domain, scaler, prototype, X, Y)
    candidates = [(validation_success(ctx, learner), 0, learner)]
    for i in range(algo.iterations):
        beta = algo.beta0 * algo.beta_decay ** i
        for k, task in enumerate(ctx.train_tasks):
            Xi, Yi = mixture_rollout(ctx, task, k, learner, oracles, beta, algo.min_intervals, rng, i)
            if Xi:
                X, Y = np.vstack([X, Xi]), np.vstack([Y, Yi])
        learner = fit_policy(ctx.domain, scaler, prototype, X, Y)
        candidates.append((validation_success(ctx, learner), i + 1, learner))
        log.info("dagger iteration %d: beta %.3f, %d pairs, %d oracle calls, validation success %.2f",
                 i + 1, beta, len(X), ctx.ledger.calls, candidates[-1][0])
    best_val, best_iter, policy = max(candidates, key=lambda c: (c[0], c[1]))
    metrics = {"learner": algo.regressor_name, "training_time_s": time.perf_counter() - t0,
               "oracle_calls": ctx.ledger.calls, "oracle_failures": ctx.ledger.failures,
               "oracle_solve_time_s": ctx.ledger.solve_time_s, "n_controllers": 1, "n_pairs": len(X),
               "dagger_iterations": algo.iterations, "dagger_chosen_iteration": best_iter,
               "dagger_validation_success": [c[0] for c in candidates]}
    rollouts = [rollout(ctx.domain, policy, task, ctx.cfg.max_steps) for task in ctx.test_tasks]
    return rollouts, metrics, None
