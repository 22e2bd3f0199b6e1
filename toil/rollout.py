"""Closed-loop execution (Algorithm 3): a policy acts, the true dynamics answer.

Only the policy call is timed (`control_time_s`); simulation and judging are not.
Every verdict comes from the domain's simulator applied to the executed controls.
`rollout_batch` runs B instances in lock step with one `act_batch` call per step for all
of them; each instance's record equals what `rollout` gives it alone.

Run-time disturbances (`domain.disturbance`, docs/robustness.md): a task that carries a
`Disturbance` starts in its `start` state and every step is the domain's `step_disturbed` with
that step's shock row, whatever the policy (TOIL, the table, online trajopt, DAgger, supervised:
they all go through here), and the record keeps the shocks applied (`Rollout.shocks`), so a
checker can replay the executed, disturbed controls. The realisations are drawn by
`disturb_tasks` from each test task's own stream (`Stream.TEST_DISTURBANCE`, toil/streams.py),
never from a generator an algorithm shares: every algorithm meets the same disturbances on the
same instance. With `train_disturbance_level` > 0 the training and validation tasks meet them
too, at that level (`Stream.TRAIN_DISTURBANCE`, `Stream.VAL_DISTURBANCE`): a learner's initial
calls plan from each task's own start and its coverage loop sees where the disturbed rollouts
fail. TOIL's recovery phase draws its own (`Stream.RECOVERY`).

Start registration (`StartRegistration`, on where the domain's config says so): the generator's
policy runs in the frame of each episode's start (`in_start_frame`, fixed at step 0), so a plan
made from x0 serves a start elsewhere; states and controls are recorded in the world.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from dataclasses import replace

from toil.domain import BatchedStep, RunTimeDisturbances, StartRegistration, Task
from toil.errors import ConfigError
from toil.recovery import recovers, with_recovery
from toil.policy_paths import stack_steps
from toil.streams import Stream, rng
from toil.types import Rollout

# policy(state, condition, step) -> (control, duration, selection or None)
Policy = Callable[[np.ndarray, np.ndarray, int], tuple]


def disturbance_on(domain) -> bool:
    """Whether this domain disturbs its rollouts (the capability, at a level above 0)."""
    return isinstance(domain, RunTimeDisturbances) and domain.disturbance_level > 0


def disturb_tasks(domain, tasks: list[Task], seed: int, max_steps: int, stream: Stream = Stream.TEST_DISTURBANCE,
                  draw: int | None = None) -> list[Task]:
    """The tasks with their run-time disturbance realisations (instance i from the stream
    [seed, stream, i], or [seed, stream, draw, i] for one of several draws per task); the
    tasks themselves when the domain disturbs nothing."""
    if not disturbance_on(domain):
        return list(tasks)
    draws = () if draw is None else (draw,)
    return [replace(t, disturbance=domain.draw_disturbance(rng(seed, stream, *draws, i), int(max_steps)))
            for i, t in enumerate(tasks)]


def check_train_disturbance(domain, level) -> None:
    """`train_disturbance_level` (a number in [0, 100]: toil/config_schema.py) above 0 only for a
    domain with run-time disturbances (a ConfigError before any oracle call)."""
    if level > 0 and not isinstance(domain, RunTimeDisturbances):
        raise ConfigError("train_disturbance_level", level, f"domain {domain.name} has no run-time disturbances; valid: 0")


def start_state(domain, task: Task) -> np.ndarray:
    """Where the task's episode starts: its disturbance's start, else the domain's x0 (an online
    planner plans from here: it observes the state it starts in)."""
    return np.asarray(domain.x0 if task.disturbance is None else task.disturbance.start, dtype=float)


def _shocks_for(task: Task, max_steps: int):
    d = task.disturbance
    if d is None:
        return None
    if len(d.shocks) < max_steps:
        raise ValueError(f"the task's disturbance has {len(d.shocks)} shock rows, the rollout {max_steps} steps")
    return d.shocks


def _step(domain, x, u, dt, task, shocks, t):
    if shocks is None:
        return domain.step(x, u, dt, task.params)
    return domain.step_disturbed(x, u, dt, task.params, shocks[t])


def rollout(domain, policy: Policy, task: Task, max_steps: int, x0=None,
            record_scores: bool = False) -> Rollout:
    x = start_state(domain, task) if x0 is None else np.asarray(x0, dtype=float)
    H, du = int(max_steps), domain.control_dim
    shocks = _shocks_for(task, H)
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
        result = _step(domain, x, u, dt, task, shocks, t)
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
                   condition=np.asarray(task.condition), mmd=mmd, shocks=_applied(shocks, H, n_steps))


def _applied(shocks, H: int, n_steps: int):
    """The shock rows the steps that ran met, zero rows after the episode ended."""
    if shocks is None:
        return None
    out = np.zeros((H, shocks.shape[1]))
    out[:n_steps] = shocks[:n_steps]
    return out


def _first_steps(generator, seen, conditions, memories, firsts):
    """Step 0 of a batch whose episodes start on given plans (`episode_start`), one by one; an
    episode with no given plan takes the rule's own first pick."""
    return stack_steps([generator.act(x, c, memory=m) if f is None else generator.act_on(f, x, c, m)
                        for x, c, m, f in zip(seen, conditions, memories, firsts)])


def registers_start(domain) -> bool:
    """Whether this domain runs plans in the frame of each episode's start (`StartRegistration`, on)."""
    return isinstance(domain, StartRegistration) and domain.registers_start


def seen_condition(domain, task: Task) -> np.ndarray:
    """A task's condition as the generator sees it at step 0: in its start's frame where the
    domain registers starts (`in_start_frame`), else as it is."""
    condition = np.asarray(task.condition, float)
    if not registers_start(domain):
        return condition
    frame = domain.start_frame(start_state(domain, task))
    return condition if frame is None else np.asarray(frame.plan_condition(condition), float)


def in_start_frame(domain, policy: Policy) -> Policy:
    """`policy` run in the frame of each episode's start (`StartRegistration`), fixed at step 0:
    it sees the state in the plan frame and its control is executed in the world."""
    if not isinstance(domain, StartRegistration):
        raise TypeError(f"domain {domain.name} cannot register starts (no StartRegistration)")
    frame = seen = None

    def registered(state, condition, step):
        nonlocal frame, seen
        if step == 0:
            frame = domain.start_frame(state)
            seen = None if frame is None else frame.plan_condition(condition)
        if frame is None:
            return policy(state, condition, step)
        u, dt, selection = policy(frame.to_plan(state), seen, step)
        return (None if u is None else frame.from_plan(u)), dt, selection
    return registered


def generator_policy(generator, record_scores: bool = False, ran_out: list | None = None,
                     start: int | None = None, commit: bool | None = None) -> Policy:
    """The generator as a policy. With a stateful selection rule (sticky / progress) the policy
    holds one rollout's `SelectionMemory`, reset at step 0: a new rollout starts afresh, on the
    start rating's plan where the generator has one (toil/start_rating.py), or on controller
    `start` where given (the rating phase); where the start commits (`generator.commits_start`,
    or `commit`), on that plan's knots to its last before the rule picks again. Where the domain
    registers starts, in each episode's start frame (`in_start_frame`). With recovery plans,
    those where a kept plan has run out (`toil.recovery.with_recovery`; `ran_out`, for the
    recovery phase: a list that gets each (step, state) where a plan ran out)."""
    memory = generator.new_memory() if generator.rule.stateful else None
    policy = _generator_policy(generator, record_scores, memory, start, commit)
    if registers_start(generator.domain):
        policy = in_start_frame(generator.domain, policy)
    if recovers(generator) or (ran_out is not None and memory is not None):
        policy = with_recovery(generator, policy, memory, ran_out)
    return policy


def _generator_policy(generator, record_scores: bool, memory, start: int | None = None,
                      commit: bool | None = None) -> Policy:
    generator.prepare()  # compile the hot path here, not inside the first timed step
    act = generator.act
    if memory is not None and generator.commits_start(start, commit):
        return _committed_policy(generator, record_scores, memory, start)
    if memory is not None:
        def stateful_policy(state, condition, step):
            if step == 0:
                memory.reset()
                first = generator.episode_start(condition, start)
                if first is not None:
                    return generator.act_on(first, state, condition, memory, with_scores=record_scores)
            return act(state, condition, with_scores=record_scores, memory=memory)
        return stateful_policy
    if record_scores:
        def policy(state, condition, step):
            return act(state, condition, with_scores=True)
        return policy
    return lambda state, condition, step: act(state, condition)


def _committed_policy(generator, record_scores: bool, memory, start: int | None) -> Policy:
    """The stateful policy of an episode that flies the plan it starts on (`episode_start`) knot
    by knot to its last before the rule picks again; the rule's own from step 0 where no plan is given."""
    episode = {"committed": False}

    def committed_policy(state, condition, step):
        if step == 0:
            memory.reset()
            first = generator.episode_start(condition, start)
            episode["committed"] = first is not None
            if first is not None:
                return generator.act_on(first, state, condition, memory, with_scores=record_scores)
        if episode["committed"]:
            last = len(generator.controllers[memory.index].features) - 1
            if memory.knot < last:
                return generator.act_on(memory.index, state, condition, memory, record_scores, memory.knot + 1)
            episode["committed"] = False  # its plan has run out: the rule (or recovery) from here
        return generator.act(state, condition, with_scores=record_scores, memory=memory)
    return committed_policy


def rollout_batch(domain, generator, tasks: list[Task], max_steps: int, x0=None,
                  start: int | None = None, commit: bool | None = None) -> list[Rollout]:
    """Roll out every task at once: per step, one `generator.act_batch` for the active ones.

    The simulation is the domain's own `step`, per instance (so verdicts are exactly the
    single-instance simulator's), or `domain.step_many` where a domain offers a batched one (`BatchedStep`).
    Each rollout's `control_time_s` is its share (1 / active) of each batched call. A generator
    with recovery plans, or whose episodes commit to the plan they start on, runs each task alone
    (`rollout`): its recovery, its commitment are per episode. Each episode starts as
    `generator_policy`'s would (`start`, else the generator's start rating).
    """
    if recovers(generator) or (generator.rule.stateful and generator.commits_start(start, commit)):
        return [rollout(domain, generator_policy(generator, start=start, commit=commit), t, max_steps, x0)
                for t in tasks]
    generator.prepare()
    B, H, du = len(tasks), int(max_steps), domain.control_dim
    if x0 is None:
        x = np.stack([start_state(domain, t) for t in tasks]) if B else np.zeros((0, domain.state_dim))
    else:
        x = np.repeat(np.asarray(x0, dtype=float)[None], B, axis=0)
    shocks = [_shocks_for(t, H) for t in tasks]
    disturbed = any(s is not None for s in shocks)
    conds = np.array([np.asarray(t.condition, float) for t in tasks]).reshape(B, -1)
    states = np.repeat(x[:, None], H + 1, axis=1)
    controls, durations = np.zeros((B, H, du)), np.zeros((B, H))
    selected, covered = np.full((B, H), -1, dtype=np.int64), np.zeros((B, H), dtype=bool)
    outcome, n_steps, control_time = ["timeout"] * B, np.zeros(B, np.int64), np.zeros(B)
    active = np.arange(B)
    step_many = domain.step_many if isinstance(domain, BatchedStep) and not disturbed else None
    memories = [generator.new_memory() for _ in range(B)] if generator.rule.stateful else None
    frames = [domain.start_frame(x[i]) for i in range(B)] if registers_start(domain) else [None] * B
    framed = any(f is not None for f in frames)
    plan_conds = conds if not framed else np.stack([c if f is None else f.plan_condition(c) for c, f in zip(conds, frames)])
    for t in range(H):
        if not len(active):
            break
        t0 = time.perf_counter()
        seen = np.stack([x[i] if frames[i] is None else frames[i].to_plan(x[i]) for i in active]) if framed else x[active]
        firsts = [generator.episode_start(plan_conds[i], start) for i in range(B)] if t == 0 and memories else ()
        if memories is None:
            U, DT, sel = generator.act_batch(seen, plan_conds[active])
        elif any(f is not None for f in firsts):  # step 0 of episodes started on a given plan (act_on), timed
            U, DT, sel = _first_steps(generator, seen, plan_conds, memories, firsts)
        else:  # each instance's own selection state
            U, DT, sel = generator.act_batch(seen, plan_conds[active], [memories[i] for i in active])
        if framed:
            U = np.stack([u if frames[i] is None else frames[i].from_plan(u) for u, i in zip(U, active)])
        control_time[active] += (time.perf_counter() - t0) / len(active)
        if step_many is not None:
            results = step_many(x[active], U, DT, [tasks[i].params for i in active])
        else:
            results = [_step(domain, x[i], U[r], DT[r], tasks[i], shocks[i], t) for r, i in enumerate(active)]
        still = []
        for r, (i, result) in enumerate(zip(active, results)):
            controls[i, t], durations[i, t] = U[r], DT[r]
            selected[i, t], covered[i, t] = sel.index[r], sel.covered[r]
            x[i] = result.next_state
            states[i, t + 1:] = x[i]
            n_steps[i] = t + 1
            if result.status is not None:
                outcome[i] = result.status
            else:
                still.append(i)
        active = np.array(still, dtype=np.int64)
    return [Rollout(states=states[i], controls=controls[i], durations=durations[i], selected=selected[i],
                    covered=covered[i], success=outcome[i] == "goal", outcome=outcome[i],
                    n_steps=int(n_steps[i]), control_time_s=float(control_time[i]),
                    params=np.asarray(tasks[i].params), condition=np.asarray(tasks[i].condition),
                    shocks=_applied(shocks[i], H, int(n_steps[i])))
            for i in range(B)]


def plan_policy(controls: np.ndarray, durations: np.ndarray) -> Policy:
    """Replays an open-loop plan knot by knot (online trajopt's execution)."""
    def policy(state, condition, step):
        if step >= len(durations):
            return None, None, None
        return controls[step], float(durations[step]), None
    return policy
