"""Online trajectory optimization: solve from the start state (x0, or a disturbed task's own
start) for each test task and execute the plan.

The plan is executed open loop through the same simulator that judges every method; a
solve that fails (or whose plan fails when re-simulated) is a failed test instance.
Generation time is the solve's wall time.
"""

from __future__ import annotations

import time

from toil.progress import Progress
from toil.rollout import plan_policy, rollout, start_state
from toil.types import Rollout


def run_trajopt(domain, ledger, tasks, max_steps: int) -> list[Rollout]:
    rollouts = []
    with Progress("online oracle calls", total=len(tasks)) as bar:
        for i, task in enumerate(tasks):
            t0 = time.perf_counter()
            plan = ledger.solve(start_state(domain, task), task, "online", local=True, task_index=i)
            solve_time = time.perf_counter() - t0
            if plan:
                r = rollout(domain, plan_policy(plan.controls, plan.durations), task, max_steps)
            else:
                r = rollout(domain, lambda s, c, t: (None, None, None), task, max_steps)
                r = Rollout(**{**r.__dict__, "outcome": "oracle_failure", "success": False})
            rollouts.append(Rollout(**{**r.__dict__, "control_time_s": solve_time}))
            bar.advance()
    return rollouts


def run(ctx):
    """`algo=trajopt`: (test rollouts, metrics, None); no training, every call is online."""
    rollouts = run_trajopt(ctx.domain, ctx.ledger, ctx.test_tasks, ctx.cfg.max_steps)
    metrics = {"learner": None, "training_time_s": 0.0, "oracle_calls": 0,
               "online_oracle_calls": ctx.ledger.calls, "oracle_failures": ctx.ledger.failures,
               "n_controllers": 0, "policy_path": "online_oracle"}
    return rollouts, metrics, None
