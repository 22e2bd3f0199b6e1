"""A look-up-table baseline the paper omits: keep the oracle plans and execute, open loop, the one
whose condition (dynamics parameter, or observation) is nearest the test instance's. Given
`algo.answers_from` (a benchmark gives it TOIL's run) it holds every whole plan among TOIL's own
answers; else the initial ones. If TOIL cannot beat this, users need to know.
"""

from __future__ import annotations

import time

import numpy as np

from toil.algorithms.supervised import given_answers
from toil.progress import Progress
from toil.rollout import Policy, plan_policy, rollout


class NearestPlanPolicy:
    def __init__(self, trajectories):
        self.trajectories = trajectories
        conds = np.stack([t.condition for t in trajectories])
        self.mean, self.scale = conds.mean(0), np.where(conds.std(0) > 0, conds.std(0), 1.0)
        self.conds = (conds - self.mean) / self.scale

    def plan_for(self, condition):
        d = np.sum(((np.asarray(condition) - self.mean) / self.scale - self.conds) ** 2, axis=1)
        return self.trajectories[int(np.argmin(d))]

    def policy(self) -> Policy:
        """The table as a policy: at step 0 the plan nearest the condition it is given, then that
        plan open loop. The look-up is inside the policy call, so a rollout times it as generation
        (its whole cost); in a start's frame (`in_start_frame`) it looks up the frame's condition."""
        replay = None

        def table(state, condition, step):
            nonlocal replay
            if step == 0:
                plan = self.plan_for(condition)
                replay = plan_policy(plan.controls, plan.durations)
            return replay(state, condition, step)
        return table


def run(ctx):
    t0 = time.perf_counter()
    trajs, calls, solve_time = given_answers(ctx, whole_plans=True)
    library = NearestPlanPolicy(trajs)
    metrics = {"learner": None, "training_time_s": time.perf_counter() - t0 + solve_time - ctx.ledger.solve_time_s,
               "oracle_calls": calls, "oracle_answers_used": len(trajs), "oracle_failures": ctx.ledger.failures,
               "oracle_solve_time_s": solve_time, "n_controllers": len(library.trajectories), "policy_path": "lookup_table"}
    rollouts = []
    for task in Progress("evaluation rollouts", total=len(ctx.test_tasks)).iterate(ctx.test_tasks):
        rollouts.append(rollout(ctx.domain, library.policy(), task, ctx.cfg.max_steps))
    return rollouts, metrics, None
