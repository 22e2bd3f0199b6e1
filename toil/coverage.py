"""The adaptive coverage loop (`algo.coverage=adaptive`): look where the library fails, then
certify the result on tasks nobody looked at.

The paper's loop (Algorithm 1) rolls out only the training tasks, so it can only repair
imitation error on them. This one also draws fresh tasks from the task distribution
(partial setting: fresh observations and their posterior samples), each pass from a stream
of its own, and stops on a statistical certificate instead of on "no call this pass":

    initial controllers and bandwidth                      (Algorithm 1, phases 1-2)
    repeat (every pass that does not stop makes a call: the budget bounds the passes):
        explore   roll out the training tasks and `fresh_per_pass` fresh tasks, one by one;
        repair    for a rollout that fails, Optimize from `call_from` and add its controllers
                  (for one that succeeds through an uncovered state: from that state, when
                  `call_uncovered`), within `max_oracle_calls` in all (initial included);
        retune    after a pass with calls, the bandwidth rule again (validation rollouts, no
                  oracle call): a bandwidth chosen on a few initial plans does not fit many;
        certify   when a pass made no call: roll out never-seen certification tasks with the
                  generator as it is; stop when the one-sided Clopper-Pearson lower bound on
                  their success reaches `target_success`. Otherwise those rollouts are used
                  like exploration ones (repairs), and the next certificate draws new tasks.
    certify the final generator if no certificate was computed on it.

Honesty of the certificate: it is computed on tasks that decided nothing, rolled out with
the final generator, and no oracle call follows it. Certificate k (1, 2, ...) is a bound at
level 1 - (1 - confidence) / 2^k, so that however many certificates the loop tries before
one reaches the target, the one it reports holds at `confidence` overall (the error
probabilities sum to at most 1 - confidence).

Random streams (toil/streams.py): exploration tasks of pass p are `Stream.EXPLORE` [seed, 5, p],
certification tasks of certificate k are `Stream.CERTIFY` [seed, 6, k].
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from toil.errors import ConfigError
from toil.generator import ControllerSpec, TrajectoryGenerator, build_local_controller
from toil.oracle_store import OracleLedger
from toil.progress import Progress
from toil.rollout import generator_policy, rollout
from toil.settings import local_trajectories, sample_tasks
from toil.stats import clopper_pearson_lower
from toil.streams import Stream, key, rng

log = logging.getLogger(__name__)

BEFORE_FAILURE_STEPS = 3  # before_failure: this many steps before the rollout ended
PLAN_PROBABILITY = 0.8  # a planned certificate's chance to reach the target at the estimated rate


@dataclass(frozen=True)
class AdaptiveOptions:
    """The adaptive loop's keys (`algo.*`; their types and ranges: toil/config_schema.py AdaptiveRecord)."""

    target_success: float
    max_oracle_calls: int
    seed: int
    setting: object  # the `setting` config node: how fresh tasks are drawn
    confidence: float = 0.95
    fresh_per_pass: int = 20
    n_certify: int | None = None  # None: planned from the latest fresh rollouts (certify_size)
    max_certify: int = 400  # the most certification tasks a planned certificate rolls out
    call_from: str = "first_uncovered"
    call_uncovered: bool = False

    @staticmethod
    def from_config(cfg) -> "AdaptiveOptions":
        """From a run's whole config (`algo.*`, `seed`, `setting`); the defaults above where a key is absent."""
        from toil.config_schema import AdaptiveRecord, checked

        given = {k: cfg.algo[k] for k in AdaptiveRecord.model_fields if k in cfg.algo}
        options = {"target_success": 0.95, "max_oracle_calls": 100, **checked(AdaptiveRecord, given, "algo")}
        return AdaptiveOptions(seed=cfg.seed, setting=cfg.setting, **options)

    def check_budget(self, n_train: int):
        """The initial calls count against the budget: it must leave room for them."""
        if self.max_oracle_calls < n_train:
            raise ConfigError("algo.max_oracle_calls", self.max_oracle_calls,
                              f"expected an integer >= n_train ({n_train}): the initial calls count")

    def certificate_level(self, k: int) -> float:
        """Certificate k's one-sided level: the error 1 - confidence spent as halves, quarters, ..."""
        return 1.0 - (1.0 - self.confidence) / 2 ** k

    def fewest_certify(self, k: int) -> int:
        """The fewest tasks on which certificate k's bound can reach the target with one failure."""
        n, level = 2, self.certificate_level(k)
        while clopper_pearson_lower(n - 1, n, level) < self.target_success:
            n += 1
        return n

    def certify_size(self, k: int, recent: tuple[int, int] | None = None) -> int:
        """`n_certify`, else planned: if the success rate were the Laplace estimate from `recent`
        (successes, rollouts: fresh tasks rolled out lately, never the certificate's own), the
        fewest tasks (from `fewest_certify`, at most `max_certify`) on which the bound reaches
        the target with probability PLAN_PROBABILITY. A certificate costs rollouts only, not
        oracle calls, so a rate just above the target is worth many tasks; when the estimate is
        not above the target, the fewest (its failures are repaired at once)."""
        if self.n_certify is not None:
            return self.n_certify
        fewest = min(self.fewest_certify(k), self.max_certify)
        if recent is None or recent[1] == 0:
            return fewest
        p = (recent[0] + 1) / (recent[1] + 2)
        if p <= self.target_success:
            return fewest
        level = self.certificate_level(k)
        for n in range(fewest, self.max_certify + 1):
            # the bound reaches t with s successes iff P(Binomial(n, t) >= s) <= 1 - level (Clopper-Pearson)
            wins = np.arange(1, n + 1)
            certifying = wins[stats.binom.sf(wins - 1, n, self.target_success) <= 1 - level]
            if len(certifying) and stats.binom.sf(certifying[0] - 1, n, p) >= PLAN_PROBABILITY:
                return n
        return self.max_certify


@dataclass(frozen=True)
class Certificate:
    """One certification: `n_success` of `n_tasks` fresh tasks drawn from `stream`, rolled out
    with a generator of `n_controllers` controllers after `oracle_calls` calls in all."""

    index: int
    n_tasks: int
    n_success: int
    level: float
    lcb: float
    stream: tuple
    oracle_calls: int
    n_controllers: int

    def __post_init__(self):
        if not 0 <= self.n_success <= self.n_tasks or self.n_tasks < 1:
            raise ValueError(f"a certificate needs 0 <= n_success <= n_tasks >= 1, got {self.n_success}/{self.n_tasks}")
        if not 0.0 <= self.lcb <= 1.0 or not 0.0 < self.level < 1.0:
            raise ValueError(f"bound {self.lcb} / level {self.level} out of range")


@dataclass(frozen=True)
class CallTarget:
    """Where the loop asks the oracle: a state of one rollout of one task, and why."""

    state: np.ndarray
    task: object
    reason: str  # "failure" (the rollout failed) or "uncovered" (it succeeded through an uncovered state)
    source: str  # "train", "explore" or "certify"
    task_index: int
    step: int

    def __post_init__(self):
        if self.reason not in ("failure", "uncovered") or self.source not in ("train", "explore", "certify"):
            raise ValueError(f"bad call target {self.reason!r} / {self.source!r}")


@dataclass
class AdaptiveState:
    """What the loop has done so far (its report once it stops)."""

    passes: int = 0
    calls: dict = field(default_factory=lambda: {"failure": 0, "uncovered": 0})
    failed_calls: int = 0
    explored: int = 0
    explored_success: int = 0
    recent: list = field(default_factory=lambda: [0, 0])  # (successes, rollouts) of fresh tasks lately
    certificates: list = field(default_factory=list)
    hit_budget: bool = False
    given_up: list = field(default_factory=list)


def draw_fresh(domain, options: AdaptiveOptions, stream: int, index: int, n: int) -> list:
    """`n` fresh tasks from the task distribution, stream [seed, stream, index]."""
    if n <= 0:
        return []
    return sample_tasks(domain, options.setting, n, rng(options.seed, stream, index))


def call_target(run, task, options: AdaptiveOptions, source: str, index: int, x0) -> CallTarget | None:
    """Target phase for one rollout: from where to Optimize, or None (nothing to repair)."""
    real = np.asarray(run.covered[:run.n_steps], bool)
    uncovered = np.flatnonzero(~real)
    if run.success:
        if options.call_uncovered and len(uncovered):
            t = int(uncovered[0])
            return CallTarget(run.states[t], task, "uncovered", source, index, t)
        return None
    if options.call_from == "x0":
        t = 0
    elif options.call_from == "first_uncovered":
        t = int(uncovered[0]) if len(uncovered) else 0  # the detector saw nothing: the task's own plan
    else:  # before_failure
        t = max(0, run.n_steps - BEFORE_FAILURE_STEPS)
    state = np.asarray(x0, float) if t == 0 else run.states[t]
    return CallTarget(state, task, "failure", source, index, t)


def repair(generator: TrajectoryGenerator, ledger: OracleLedger, spec: ControllerSpec, target: CallTarget,
           state: AdaptiveState, pass_index: int):
    """Repair phase: one oracle call, its controllers added (or the state given up)."""
    traj = ledger.solve(target.state, target.task, target.reason, task_index=target.task_index, step=target.step,
                        pass_index=pass_index, source=target.source)
    state.calls[target.reason] += 1
    if not traj:
        state.failed_calls += 1
        state.given_up.append(generator.feature_row(target.state, target.task.condition))
        return
    add_plan(generator, spec, traj, {"reason": f"adaptive-{target.reason}", "source": target.source,
                                     "task": target.task_index, "step": target.step})


def add_plan(generator: TrajectoryGenerator, spec: ControllerSpec, traj, origin: dict):
    """A plan's controllers added to the generator, one per local trajectory (a robust plan has
    one per sample), each with `origin` (why it was made)."""
    for part in local_trajectories(traj):
        generator.add(build_local_controller(generator.domain, part, generator.scaler, spec, generator.feedback_params,
                                             origin=origin))


def explore_and_repair(generator, ledger, spec, tasks, source, options, state, pass_index, max_steps,
                       runs=None) -> int:
    """Explore + repair: each task in turn is rolled out with the generator as it is then (so a
    repair helps the tasks after it) and repaired where it fails. `runs`: rollouts already made
    (a failed certificate's), used instead of rolling the tasks out again. Returns calls made."""
    made = 0
    for i, task in enumerate(Progress(f"adaptive pass {pass_index + 1} ({source} rollouts)", total=len(tasks)).iterate(tasks)):
        run = runs[i] if runs is not None else rollout(generator.domain, generator_policy(generator), task, max_steps)
        if source == "explore":
            state.explored += 1
            state.explored_success += bool(run.success)
            state.recent = [state.recent[0] + bool(run.success), state.recent[1] + 1]
        target = call_target(run, task, options, source, i, generator.domain.x0)
        if target is None or (source == "train" and target.step == 0):
            continue  # nothing to repair, or a training task's own x0 plan: in the library already
        row = generator.feature_row(target.state, task.condition)
        if any(np.linalg.norm(row - p) < generator.bandwidth for p in state.given_up):
            continue  # the oracle already failed from about here
        if ledger.calls >= options.max_oracle_calls:
            state.hit_budget = True
            return made
        repair(generator, ledger, spec, target, state, pass_index)
        made += 1
    return made


def certify(generator, options: AdaptiveOptions, state: AdaptiveState, ledger, max_steps) -> tuple:
    """Certify phase: a fresh batch no choice has seen, the generator as it is, the bound."""
    k = len(state.certificates) + 1
    n = options.certify_size(k, tuple(state.recent))
    tasks = draw_fresh(generator.domain, options, Stream.CERTIFY, k, n)
    policy = generator_policy(generator)
    runs = [rollout(generator.domain, policy, t, max_steps)
            for t in Progress(f"certificate {k} (fresh rollouts)", total=len(tasks)).iterate(tasks)]
    wins = int(sum(r.success for r in runs))
    level = options.certificate_level(k)
    cert = Certificate(index=k, n_tasks=n, n_success=wins, level=level, lcb=clopper_pearson_lower(wins, n, level),
                       stream=tuple(key(options.seed, Stream.CERTIFY, k)), oracle_calls=ledger.calls,
                       n_controllers=len(generator))
    state.certificates.append(cert)
    log.info("certificate %d: %d/%d fresh tasks, lower bound %.3f at level %.4f (target %.3f)",
             k, wins, n, cert.lcb, level, options.target_success)
    return cert, tasks, runs


def adaptive_coverage_loop(generator: TrajectoryGenerator, ledger: OracleLedger, spec: ControllerSpec, tasks,
                           max_steps: int, max_passes: int, report, options: AdaptiveOptions, retune=None):
    """Phase 3, adaptive: explore fresh tasks, repair failures, stop on a certificate or the budget.

    `retune(generator) -> generator`: the bandwidth rule again (validation rollouts, no oracle
    call) once the library has grown, since a bandwidth chosen on a few initial plans does not
    fit many. Every pass that does not stop makes an oracle call, so the budget bounds the
    passes; `max_passes` (the paper's loop's cap) does not apply. Returns the final generator."""
    state = AdaptiveState()
    current = None  # the last certificate, while no call has followed it
    while True:
        pass_index = state.passes
        state.passes += 1
        last = state.certificates[-1] if state.certificates else None  # plans the next certificate's size
        state.recent = [last.n_success, last.n_tasks] if last else [0, 0]
        fresh = draw_fresh(generator.domain, options, Stream.EXPLORE, pass_index, options.fresh_per_pass)
        made = explore_and_repair(generator, ledger, spec, tasks, "train", options, state, pass_index, max_steps)
        if not state.hit_budget:
            made += explore_and_repair(generator, ledger, spec, fresh, "explore", options, state, pass_index, max_steps)
        if made == 0 and not state.hit_budget:
            current, cert_tasks, cert_runs = certify(generator, options, state, ledger, max_steps)
            if current.lcb >= options.target_success:
                break
            made = explore_and_repair(generator, ledger, spec, cert_tasks, "certify", options, state, pass_index,
                                      max_steps, runs=cert_runs)
            if made == 0:
                break  # the budget, or failures the oracle cannot repair (given up): nothing left to try
        if made:
            current = None
            if retune is not None:
                generator = retune(generator)
        if state.hit_budget:
            break
    if current is None:  # the generator changed after the last certificate: certify the final one
        current, _, _ = certify(generator, options, state, ledger, max_steps)
    report.passes = state.passes
    report.adaptive_state = state
    report.coverage_calls = sum(state.calls.values())
    report.given_up_states = len(state.given_up)
    report.adaptive = adaptive_metrics(options, state, current, ledger)
    return generator


def certify_again(generator, options: AdaptiveOptions, state: AdaptiveState, ledger, max_steps, phases) -> dict:
    """The metrics of a new certificate (the next in the sequence, never-seen tasks) of a
    generator that later training `phases` (their names) changed: the loop certified another one."""
    cert, _, _ = certify(generator, options, state, ledger, max_steps)
    return {**adaptive_metrics(options, state, cert, ledger), "certificate_after_phases": list(phases)}


def adaptive_metrics(options: AdaptiveOptions, state: AdaptiveState, cert: Certificate, ledger) -> dict:
    """What metrics.json reports: the certificate, the fresh tasks it used, how the loop got there."""
    return {
        "certified_success_lcb": cert.lcb,
        "certificate_level": cert.level,
        "certificate_confidence": options.confidence,
        "certificate_n_tasks": cert.n_tasks,
        "certificate_n_success": cert.n_success,
        "certificate_stream": list(cert.stream),
        "certificate_oracle_calls": cert.oracle_calls,
        "certificates": [{"index": c.index, "n_tasks": c.n_tasks, "n_success": c.n_success, "lcb": c.lcb,
                          "level": c.level, "oracle_calls": c.oracle_calls, "n_controllers": c.n_controllers}
                         for c in state.certificates],
        "target_success": options.target_success,
        "target_reached": cert.lcb >= options.target_success,
        "max_oracle_calls": options.max_oracle_calls,
        "hit_max_oracle_calls": state.hit_budget,
        "adaptive_calls_failure": state.calls["failure"],
        "adaptive_calls_uncovered": state.calls["uncovered"],
        "adaptive_failed_calls": state.failed_calls,
        "explored_fresh_tasks": state.explored,
        "explored_fresh_success": state.explored_success,
        "explore_stream": [options.seed, int(Stream.EXPLORE), "pass"],
        "call_from": options.call_from,
        "call_uncovered": options.call_uncovered,
    }
