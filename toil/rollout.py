"""Closed-loop execution (Algorithm 3): a policy acts, the true dynamics answer.

Only the policy call is timed (`control_time_s`); simulation and judging are not.
Every verdict comes from the domain's simulator applied to the executed controls.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from toil.domain import Task
from toil.types import Rollout

# policy(state, condition, step) -> (control, duration, selection or None)
Policy = Callable[[np.ndarray, np.ndarray, int], tuple]


def rollout(domain, policy: Policy, task: Task, max_steps: int, x0=None,
            record_scores: bool = False) -> Rollout:
    x = np.asarray(domain.x0 if x0 is None else x0, dtype=float)
    H, du = int(max_steps), domain.control_dim
    states = np.repeat(x[None], H + 1, axis=0)
    controls = np.zeros((H, du))
    durations = np.zeros(H)
    selected = np.full(H, -1, dtype=np.int64)
    covered = np.zeros(H, dtype=bool)
    scores = [] if record_scores else None
    outcome, n_steps, control_time = "timeout", 0, 0.0
    for t in range(H):
        t0 = time.perf_counter()
        u, dt, selection = policy(x, task.condition, t)
        control_time += time.perf_counter() - t0
        if u is None:  # the policy has nothing more to do (an open-loop plan ran out)
            break
        result = domain.step(x, u, dt, task.params)
        controls[t], durations[t] = u, dt
        if selection is not None:
            selected[t], covered[t] = selection.index, selection.covered
            if record_scores:
                scores.append(selection.scores)
        x = result.next_state
        states[t + 1:] = x
        n_steps = t + 1
        if result.status is not None:
            outcome = result.status
            break
    mmd = None
    if record_scores and scores:
        K = max(len(s) for s in scores)
        mmd = np.full((H, K), np.nan)
        for t, s in enumerate(scores):
            mmd[t, :len(s)] = s
    return Rollout(states=states, controls=controls, durations=durations, selected=selected,
                   covered=covered, success=outcome == "goal", outcome=outcome, n_steps=n_steps,
                   control_time_s=control_time, params=np.asarray(task.params),
                   condition=np.asarray(task.condition), mmd=mmd)


def generator_policy(generator, record_scores: bool = False) -> Policy:
    def policy(state, condition, step):
        return generator.act(state, condition, with_scores=record_scores)
    return policy


def plan_policy(controls: np.ndarray, durations: np.ndarray) -> Policy:
    """Replays an open-loop plan knot by knot (online trajopt's execution)."""
    def policy(state, condition, step):
        if step >= len(durations):
            return None, None, None
        return controls[step], float(durations[step]), None
    return policy
