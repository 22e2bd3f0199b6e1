"""A look-up-table baseline the paper omits: keep the initial oracle plans and execute, open
loop, the one whose condition (dynamics parameter, or observation) is nearest the test
instance's. If TOIL cannot beat this, users need to know.
"""

from __future__ import annotations

import time

import numpy as np

from toil.algorithms.supervised import initial_trajectories
from toil.progress import Progress
from toil.rollout import plan_policy, rollout


class NearestPlanPolicy:
    def __init__(self, trajectories):
        self.trajectories = trajectories
        conds = np.stack([t.condition for t in trajectories])
        self.mean, self.scale = conds.mean(0), np.where(conds.std(0) > 0, conds.std(0), 1.0)
        self.conds = (conds - self.mean) / self.scale

    def plan_for(self, condition):
        d = np.sum(((np.asarray(condition) - self.mean) / self.scale - self.conds) ** 2, axis=1)
        return self.trajectories[int(np.argmin(d))]


def run(ctx):
    t0 = time.perf_counter()
    library = NearestPlanPolicy(initial_trajectories(ctx))
    metrics = {"learner": None, "training_time_s": time.perf_counter() - t0, "oracle_calls": ctx.ledger.calls,
               "oracle_failures": ctx.ledger.failures, "oracle_solve_time_s": ctx.ledger.solve_time_s,
               "n_controllers": len(library.trajectories), "policy_path": "lookup_table"}
    rollouts = []
    for task in Progress("evaluation rollouts", total=len(ctx.test_tasks)).iterate(ctx.test_tasks):
        t1 = time.perf_counter()
        plan = library.plan_for(task.condition)  # the look-up is the whole generation cost
        lookup = time.perf_counter() - t1
        r = rollout(ctx.domain, plan_policy(plan.controls, plan.durations), task, ctx.cfg.max_steps)
        rollouts.append(type(r)(**{**r.__dict__, "control_time_s": r.control_time_s + lookup}))
    return rollouts, metrics, None
