"""Baseline 3 of the paper: DAgger (Ross, Gordon and Bagnell 2011) with the trajectory
optimizer as the expert.

Iteration i rolls out (all training tasks in lock-step) the mixture beta_i * expert + (1 - beta_i) * learner on every training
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
from toil.domain import KnotBudget
from toil.generator import FeatureScaler
from toil.oracle_store import CallSpec
from toil.rollout import rollout
from toil.streams import Stream, rng

log = logging.getLogger(__name__)


def mixture_rollouts(ctx, learner, beta, min_intervals, iteration, task_indices=None):
    """Execute the beta-mixture on every training task in lock-step; label every visited state.

    At each step the labels of all still-running tasks are independent oracle calls, solved
    together (concurrently with a parallel backend). Each task draws its expert/learner coins
    from its own stream, so results do not depend on how calls are batched.
    """
    domain, cfg = ctx.domain, ctx.cfg
    # an oracle with a knot budget (`KnotBudget`) labels with the remaining budget; one whose
    # plans have their own structure (e.g. families of motions) plans as it would
    oracle = ctx.ledger.oracle
    n_intervals = oracle.n_knots - 1 if isinstance(oracle, KnotBudget) else None
    tasks = ctx.train_tasks
    states = [np.asarray(domain.x0, float) for _ in tasks]
    coins = [rng(cfg.seed, Stream.DAGGER_COINS, iteration, k) for k in range(len(tasks))]
    running = list(range(len(tasks))) if task_indices is None else sorted(int(k) for k in task_indices)
    X, Y = [], []
    for step in range(cfg.max_steps):
        if not running:
            break
        n_knots = None if n_intervals is None else max(n_intervals - step, min_intervals) + 1
        labels = ctx.ledger.solve_many([CallSpec(states[k], tasks[k], "dagger_label",
                                                 {"task_index": k, "step": step, "iteration": iteration},
                                                 n_knots=n_knots) for k in running])
        still = []
        for k, label in zip(running, labels):
            condition = tasks[k].condition
            if label:
                X.append(domain.features(states[k][None], condition)[0])
                Y.append(np.concatenate([label.controls[0], label.durations[:1]]))
            use_expert = bool(label) and (learner is None or coins[k].random() < beta)
            if use_expert:
                u, dt = label.controls[0], float(label.durations[0])
            elif learner is not None:
                u, dt, _ = learner(states[k], condition, step)
            else:  # the expert failed and there is no learner yet: nothing to execute
                continue
            result = domain.step(states[k], u, dt, tasks[k].params)
            states[k] = result.next_state
            if result.status is None:
                still.append(k)
        running = still
    return X, Y


def validation_success(ctx, policy) -> float:
    return float(np.mean([rollout(ctx.domain, policy, t, ctx.cfg.max_steps).success for t in ctx.val_tasks]))


def run(ctx):
    from hydra.utils import instantiate

    algo = ctx.cfg.algo  # its keys' types and ranges: toil/config_schema.py DaggerAlgo, checked in prepare
    per_iteration = algo.get("tasks_per_iteration")
    t0 = time.perf_counter()
    prototype = instantiate(algo.regressor, _convert_="all")
    # D0: the initial trajectories, as the supervised baseline
    X, Y = trajectory_pairs(ctx.domain, initial_trajectories(ctx))
    scaler = FeatureScaler().fit(X)  # fixed after D0, like TOIL's
    learner = fit_policy(ctx.domain, scaler, prototype, X, Y)
    candidates = [(validation_success(ctx, learner), 0, learner)]
    for i in range(algo.iterations):
        beta = algo.beta0 * algo.beta_decay ** i
        # a label is a full oracle call: where each costs seconds, an iteration may
        # roll out a random subset of the training tasks (`algo.tasks_per_iteration`)
        subset = None
        if per_iteration is not None and per_iteration < len(ctx.train_tasks):
            subset = rng(ctx.cfg.seed, Stream.DAGGER_SUBSET, i).choice(len(ctx.train_tasks), per_iteration, replace=False)
        Xi, Yi = mixture_rollouts(ctx, learner, beta, algo.min_intervals, i, subset)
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
