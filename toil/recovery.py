"""Recovery plans: what TOIL does when its kept plan has run out short of the goal.

With `progress` a kept plan advances one knot a step and then holds its last knot. Under run-time
disturbances (docs/robustness.md) an episode can end its plan beside the goal with most of its
steps left, and the hold does nothing with them. `algo.recovery.draws` (default 0: off) adds a
training phase and a step of Algorithm 3:

    recovery phase (training, after the coverage loop)
        for draw d in 1..draws: roll out every training task under the domain's run-time
            disturbances at `algo.recovery.level` (stream `Stream.RECOVERY` [seed, 11, d, task]);
            where the generator's kept plan ran out and the episode then failed, call the oracle
            from the state where the plan ran out and keep its plan as a recovery plan
    at run time, the first step after a kept plan has run out
        take the recovery plan whose start is nearest the state in the generator's feature
        space, each compared in the frame that maps the state onto that plan's start
        (`RestartRegistration.restart_frame`, a symmetry of the domain); run its knots in
        that frame, in turn, and choose again if it too runs out

The recovery plans are whole oracle plans replayed in a frame, as the look-up table's are (they
are not in the controller set, so no ordinary step ever selects one): TOIL's own choice among
its controllers is unchanged up to the first plan's end. Steps that run a recovery plan record
no selection (`selected` -1 in rollouts.npz). Module graph: this imports the domain protocols
only; the training phase lives in toil/algorithms/toil.py beside the coverage loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toil.domain import RestartRegistration, RunTimeDisturbances
from toil.errors import ConfigError



@dataclass(frozen=True)
class RecoveryOptions:
    """`algo.recovery.*` (their types and ranges: toil/config_schema.py RecoveryRecord)."""

    draws: int = 0
    level: float = 1.0
    max_calls: int = 50

    @property
    def on(self) -> bool:
        return self.draws > 0

    @staticmethod
    def from_config(cfg) -> "RecoveryOptions":
        """From a run's whole config (`algo.recovery`, absent: off)."""
        from omegaconf import OmegaConf

        from toil.config_schema import RecoveryRecord, checked

        return RecoveryOptions(**checked(RecoveryRecord, OmegaConf.select(cfg, "algo.recovery"), "algo.recovery"))

    def check_domain(self, domain, rule) -> None:
        """What recovery needs of the domain and the rule, before any oracle call."""
        if not self.on:
            return
        if not isinstance(domain, RunTimeDisturbances):
            raise ConfigError("algo.recovery.draws", self.draws,
                              f"domain {domain.name} has no run-time disturbances to train recovery under; valid: 0")
        if not isinstance(domain, RestartRegistration):
            raise ConfigError("algo.recovery.draws", self.draws,
                              f"domain {domain.name} cannot relate two mid-episode states (RestartRegistration); "
                              "valid: 0")
        if not rule.progress:
            raise ConfigError("algo.recovery.draws", self.draws,
                              "a plan runs out only where the selection rule advances along it: needs "
                              "progress=true (detector.progress or the domain's selection), or 0")


@dataclass(frozen=True)
class RecoveryChoice:
    """The recovery plan taken: its index, the frame it runs in, its feature distance."""

    index: int
    frame: object
    distance: float


def plan_ran_out(generator, memory) -> bool:
    """Whether the controller kept at the last step was at its last knot (its plan's final state,
    where with `progress` it holds: one step of that hold has run, the plan has run out)."""
    if not generator.rule.progress or memory is None or memory.index < 0:
        return False
    return memory.knot >= len(generator.controllers[memory.index].features) - 1


def start_rows(generator) -> np.ndarray:
    """The feature row of every recovery plan's first state, (R, d)."""
    return np.array([generator.feature_row(p.states[0], p.condition) for p in generator.recovery])


def choose_recovery(generator, state, condition, rows=None) -> RecoveryChoice | None:
    """The recovery plan whose first state is nearest `state` in feature space, each plan
    compared in its own restart frame; None when no plan's frame relates to this state.
    `rows`: `start_rows(generator)`, where the caller keeps them."""
    domain, best = generator.domain, None
    rows = start_rows(generator) if rows is None else rows
    for j, plan in enumerate(generator.recovery):
        frame = domain.restart_frame(state, plan.states[0])
        if frame is None:
            continue
        row = generator.feature_row(frame.to_plan(state), frame.plan_condition(condition))
        d = float(np.linalg.norm(row - rows[j]))
        if best is None or d < best.distance:
            best = RecoveryChoice(j, frame, d)
    return best


def recovers(generator) -> bool:
    """Whether the generator's policy recovers at its plans' ends (it has recovery plans, the
    domain can relate mid-episode states and the rule advances along plans)."""
    return bool(generator.recovery) and isinstance(generator.domain, RestartRegistration) and generator.rule.progress


def with_recovery(generator, policy, memory, ran_out: list | None = None):
    """`policy` (the generator's own, whose selection state is `memory`) until its kept plan has
    run out; then recovery plans (`choose_recovery`), their knots in turn in their frames, a new
    choice whenever one runs out; the policy itself again (its hold) where no plan relates.
    `ran_out`: where given, each (step, state) at which a plan ran out is appended to it (the
    recovery phase calls the oracle from there)."""
    run = {"choice": None, "knot": 0, "holding": False, "rows": None}

    def recovering(state, condition, step):
        if step == 0:
            run.update(choice=None, knot=0, holding=False)
        if run["rows"] is None or len(run["rows"]) != len(generator.recovery):
            run["rows"] = start_rows(generator)  # once per policy (and again if plans were added)
        choice = run["choice"]
        if choice is not None:
            ran_out_now = run["knot"] >= len(generator.recovery[choice.index].durations)
        else:
            ran_out_now = step > 0 and not run["holding"] and plan_ran_out(generator, memory)
        if ran_out_now:
            if ran_out is not None:
                ran_out.append((step, np.array(state, float)))
            choice = choose_recovery(generator, state, condition, run["rows"])
            run.update(choice=choice, knot=0, holding=choice is None)
        if choice is None:
            return policy(state, condition, step)
        plan, k = generator.recovery[choice.index], run["knot"]
        run["knot"] = k + 1
        return choice.frame.from_plan(plan.controls[k]), float(plan.durations[k]), None

    return recovering
