"""Algorithm 1 (TOIL): initial oracle trajectories, local controllers, coverage loop.

Phases, as in the paper's pseudocode:
  1. Optimize from x0 for every training task; one local controller per trajectory.
  2. Choose the MMD bandwidth (a number, the median heuristic, or by validation
     rollouts on held-out tasks, which costs no oracle call).
  3. Coverage loop: execute Pi on every training task; wherever no controller covers
     the state, Optimize from that state and add a controller; repeat until a pass
     makes no oracle call (or `max_passes`, with a warning). States where the oracle
     failed are remembered and given up, not retried every pass. `coverage=batched`
     collects each task's first uncovered state per pass and solves them concurrently.
     `coverage=adaptive` (toil/coverage.py) also explores fresh tasks, repairs where rollouts
     fail, and stops on a certified lower bound on success (`algo.target_success`).
  4. Start rating (`algo.start_rating.tasks` > 0, toil/start_rating.py): execute Pi on fresh
     tasks (under run-time disturbances at `algo.start_rating.level`), each episode started on
     each whole plan in turn; online, step 0 starts on the plan that reached the goal most often
     on the rating tasks nearest the episode's condition. No oracle call.
  5. Recovery (`algo.recovery.draws` > 0, toil/recovery.py): execute Pi on every training
     task under run-time disturbances; where a kept plan ran out and the episode then failed,
     Optimize from where it ran out and keep that plan as a recovery plan.
  With `coverage=adaptive`, a generator that phases 4-5 changed is certified again (rollouts of
  never-seen fresh tasks, no oracle call after it), so the certificate is the final generator's.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from toil.detectors import detector_from_config
from toil.detectors.mmd import median_heuristic
from toil.domain import BandwidthCandidates, SelectionDefaults, bandwidth_candidate  # noqa: F401 (re-exported)
from toil.coverage import adaptive_coverage_loop, add_plan, certify_again
from toil.errors import ConfigError
from toil.generator import (ControllerSpec, FeatureScaler, SelectionRule, TrajectoryGenerator,
                            build_local_controller)
from toil.oracle_store import CallSpec, OracleLedger
from toil.progress import Progress
from toil.recovery import RecoveryOptions
from toil.rollout import disturb_tasks, disturbance_on, generator_policy, rollout, rollout_batch, seen_condition, start_state
from toil.settings import local_trajectories, sample_tasks  # a robust plan: one local trajectory per sample
from toil.start_rating import (StartRating, StartRatingOptions,
                               start_candidates)
from toil.stats import format_rate, success_summary
from toil.streams import Stream, rng

log = logging.getLogger(__name__)


@dataclass
class ToilReport:
    initial_failures: int = 0
    passes: int = 0
    coverage_calls: int = 0
    hit_max_passes: bool = False
    given_up_states: int = 0
    bandwidth: float = 0.0
    bandwidth_validation: list = field(default_factory=list)
    median_bandwidth: float = 0.0
    adaptive: dict = field(default_factory=dict)  # coverage=adaptive: its certificate (toil/coverage.py)
    adaptive_state: object = None  # coverage=adaptive: the loop's state (toil/coverage.py), to certify again
    recovery_calls: int = 0  # phase 5 (toil/recovery.py): oracle calls from where a plan ran out
    recovery_failed_calls: int = 0
    recovery_rollouts: int = 0
    recovery_rollout_failures: int = 0
    start_rating_cross_validated: np.ndarray | None = None  # phase 4: StartRating.cross_validated()


def initial_controllers(domain, ledger: OracleLedger, spec: ControllerSpec, tasks, feedback_params,
                        report: ToilReport, condition_weight: float = 1.0):
    """Phase 1: one oracle trajectory from x0 per training task, and the feature scaler."""
    if tasks:  # a weight list of the wrong length stops here, before any oracle call
        FeatureScaler(condition_weight, len(tasks[0].condition))
    results = ledger.solve_many([CallSpec(start_state(domain, task), task, "initial", {"task_index": i})
                                 for i, task in enumerate(tasks)])  # independent: solved concurrently
    trajectories = []
    for i, traj in enumerate(results):
        if traj:
            trajectories += [(i, t) for t in local_trajectories(traj)]
        else:
            report.initial_failures += 1
            log.warning("initial oracle call for task %d failed: %s", i, traj.reason)
    if not trajectories:
        raise RuntimeError("the oracle failed on every training task; nothing to learn from")
    all_features = np.vstack([domain.features(t.states, t.condition) for _, t in trajectories])
    scaler = FeatureScaler(condition_weight, len(trajectories[0][1].condition)).fit(all_features)
    controllers = [build_local_controller(domain, t, scaler, spec, feedback_params,
                                          origin={"reason": "initial", "task": i})
                   for i, t in trajectories]
    return scaler, controllers


COVERAGE_CHOICES = "valid loops are sequential (the paper's), batched and adaptive (algo.target_success)"
DEFAULT_CANDIDATES = (0.05, 0.1, 0.2, 0.4, "median")


def list_bandwidth_candidates(detector_cfg, domain, median: float) -> list[float]:
    """What `auto` tries: `detector.candidates`, else the domain's `bandwidth_candidates`, else ours."""
    own = domain.bandwidth_candidates if isinstance(domain, BandwidthCandidates) else None
    listed = detector_cfg.get("candidates", None) or own or DEFAULT_CANDIDATES
    return sorted({bandwidth_candidate(c, median) for c in listed})


def choose_bandwidth(generator: TrajectoryGenerator, detector_cfg, val_tasks, max_steps,
                     report: ToilReport) -> float:
    """Phase 2: the bandwidth rule (number | 'median' | 'auto' by validation rollouts)."""
    feats = np.vstack([c.features for c in generator.controllers])
    report.median_bandwidth = median_heuristic(feats)
    choice = detector_cfg.get("bandwidth", "auto")
    if choice == "median":
        return report.median_bandwidth
    if choice != "auto":
        return float(choice)
    candidates = list_bandwidth_candidates(detector_cfg, generator.domain, report.median_bandwidth)
    results = []
    for h in Progress("bandwidth validation (candidates)", total=len(candidates)).iterate(candidates):
        gen_h = generator.with_bandwidth(h)
        runs = [rollout(generator.domain, generator_policy(gen_h), t, max_steps) for t in val_tasks]
        results.append({"bandwidth": h, "success_rate": float(np.mean([r.success for r in runs])),
                        "covered_fraction": float(np.mean(np.concatenate(
                            [r.covered[:r.n_steps] for r in runs])))})
    report.bandwidth_validation = results
    best = max(r["success_rate"] for r in results)
    tied = [r["bandwidth"] for r in results if r["success_rate"] == best]
    return tied[(len(tied) - 1) // 2]  # the middle of the best plateau: robust to either edge


SELECTION_KEYS = {"condition_weight": 1.0, "sticky": False, "progress": False, "knot_query": False,
                  "fallback": "least_score", "identify": "none"}


def selection_config(detector_cfg, domain) -> dict:
    """The selection variant's keys: `detector.<key>` where set, else the domain's own choice
    (`domain.selection_defaults()`, the `SelectionDefaults` capability), else the paper's (SELECTION_KEYS)."""
    own = dict(domain.selection_defaults() or {}) if isinstance(domain, SelectionDefaults) else {}
    out = {}
    for key, paper in SELECTION_KEYS.items():
        value = detector_cfg.get(key, None)
        out[key] = own.get(key, paper) if value is None else value
    return out


def coverage_loop(generator: TrajectoryGenerator, ledger: OracleLedger, spec: ControllerSpec,
                  tasks, max_steps: int, max_passes: int, report: ToilReport):
    """Phase 3: call the oracle from every state no controller covers, until none is left."""
    domain = generator.domain
    given_up: list[np.ndarray] = []

    def one_pass(pass_index: int) -> bool:
        calls_before = ledger.calls
        for i, task in enumerate(Progress(f"coverage pass {pass_index + 1}", total=len(tasks)).iterate(tasks)):
            memory = generator.new_memory()  # the selection rule's state, for this rollout

            def policy(state, condition, step, task=task, i=i, memory=memory):
                row = generator.feature_row(state, condition)
                sel = generator.select(row, memory=memory)
                if not sel.covered and not _near(row, given_up, generator.bandwidth):
                    traj = ledger.solve(state, task, "uncovered", task_index=i, step=step,
                                        pass_index=pass_index)
                    if traj:
                        add_plan(generator, spec, traj, {"reason": "uncovered", "task": i, "step": step})
                        sel = generator.select(row, memory=memory)
                    else:
                        given_up.append(row)
                u, dt = generator.control(sel, state, condition, row, memory)
                memory.commit(sel)
                return u, dt, sel
            rollout(domain, policy, task, max_steps)
        return ledger.calls != calls_before

    _run_passes(one_pass, max_passes, ledger, given_up, report)


def batched_coverage_loop(generator: TrajectoryGenerator, ledger: OracleLedger, spec: ControllerSpec,
                          tasks, max_steps: int, max_passes: int, report: ToilReport):
    """Phase 3, batched: each pass rolls out every task up to its first uncovered state, then
    solves all those states concurrently and adds their controllers in task order.

    Unlike the paper's loop, a pass finds at most one new state per task (the rollout does not
    continue on the new controller within the pass), so it can take more passes; the states it
    finds are the same kind, and the calls of a pass run in parallel.
    """
    domain = generator.domain
    given_up: list[np.ndarray] = []

    def one_pass(pass_index: int) -> bool:
        found = []
        for i, task in enumerate(Progress(f"coverage pass {pass_index + 1}", total=len(tasks)).iterate(tasks)):
            memory = generator.new_memory()

            def policy(state, condition, step, i=i, task=task, memory=memory):
                row = generator.feature_row(state, condition)
                sel = generator.select(row, memory=memory)
                if not sel.covered and not _near(row, given_up, generator.bandwidth):
                    found.append((i, task, np.asarray(state, float), row, step))
                    return None, None, None  # stop this rollout at its first uncovered state
                u, dt = generator.control(sel, state, condition, row, memory)
                memory.commit(sel)
                return u, dt, sel
            rollout(domain, policy, task, max_steps)
        if not found:
            return False
        results = ledger.solve_many([CallSpec(state, task, "uncovered", {"task_index": i, "step": step,
                                                                          "pass_index": pass_index})
                                     for i, task, state, _, step in found])
        for (i, _, _, row, step), traj in zip(found, results):
            if traj:
                add_plan(generator, spec, traj, {"reason": "uncovered", "task": i, "step": step})
            else:
                given_up.append(row)
        return True

    _run_passes(one_pass, max_passes, ledger, given_up, report)


def _run_passes(one_pass, max_passes: int, ledger: OracleLedger, given_up: list, report: ToilReport):
    """The paper's loop around `one_pass(pass_index) -> whether it called the oracle`: until a
    pass makes no call, at most `max_passes`; the counts in `report`."""
    for pass_index in range(max_passes):
        made_calls = one_pass(pass_index)
        report.passes = pass_index + 1
        if not made_calls:
            break
    else:
        if max_passes:  # max_passes=0 turns the loop off: nothing was cut short
            report.hit_max_passes = True
            log.warning("coverage loop stopped at max_passes=%d with uncovered states left", max_passes)
    report.coverage_calls = sum(1 for e in ledger.events if e["reason"] == "uncovered")
    report.given_up_states = len(given_up)


def _near(row, points, radius) -> bool:
    return any(np.linalg.norm(row - p) < radius for p in points)


def start_rating_phase(generator: TrajectoryGenerator, max_steps: int, options: StartRatingOptions) -> StartRating:
    """Phase 4: `options.tasks` fresh tasks (stream [seed, Stream.RATING], their disturbances at
    `options.level` from [seed, Stream.RATING_DISTURBANCE, task]), each rolled out once per
    candidate plan with the episode started on it; the measured successes, as a `StartRating`."""
    domain = generator.domain
    if options.level > 0 or disturbance_on(domain):
        domain = domain.at_disturbance_level(options.level)
    tasks = sample_tasks(domain, options.setting, options.tasks, rng(options.seed, Stream.RATING))
    tasks = disturb_tasks(domain, tasks, options.seed, max_steps, Stream.RATING_DISTURBANCE)
    candidates = start_candidates(generator)
    if not len(candidates):
        raise RuntimeError("start rating: no controller's plan starts at the domain's x0")
    success = np.zeros((len(tasks), len(candidates)), bool)
    for j, k in enumerate(Progress("start rating (plans)", total=len(candidates)).iterate(candidates)):
        success[:, j] = [r.success for r in rollout_batch(domain, generator, tasks, max_steps, start=int(k),
                                                          commit=options.commit)]
    return StartRating(candidates=candidates, conditions=np.stack([seen_condition(domain, t) for t in tasks]),
                       success=success, neighbours=options.neighbours, level=options.level, commit=options.commit,
                       plan_conditions=np.stack([np.asarray(generator.controllers[k].trajectory.condition, float)
                                                 for k in candidates]))


def recovery_phase(generator: TrajectoryGenerator, ledger: OracleLedger, tasks, max_steps: int,
                   options: RecoveryOptions, seed: int, report: ToilReport):
    """Phase 5: `options.draws` disturbed rollouts of every training task (stream [seed,
    Stream.RECOVERY, draw, task], at `options.level`), each with the recovery plans found so far;
    where a plan ran out and the episode failed, Optimize from the first state where one ran
    out and keep the plan (a state near one the oracle failed from is skipped)."""
    domain = generator.domain.at_disturbance_level(options.level)
    given_up: list[np.ndarray] = []
    for draw in range(options.draws):
        disturbed = disturb_tasks(domain, tasks, seed, max_steps, Stream.RECOVERY, draw)
        for i, task in enumerate(Progress(f"recovery draw {draw + 1}/{options.draws}", total=len(tasks)).iterate(disturbed)):
            ran_out: list = []
            run = rollout(domain, generator_policy(generator, ran_out=ran_out), task, max_steps)
            report.recovery_rollouts += 1
            report.recovery_rollout_failures += not run.success
            if run.success or not ran_out:
                continue  # it reached the goal, or failed before any plan ran out (nothing to recover)
            step, state = ran_out[0]
            row = generator.feature_row(state, task.condition)
            if _near(row, given_up, generator.bandwidth):
                continue
            if report.recovery_calls >= options.max_calls:
                log.warning("recovery phase stopped at algo.recovery.max_calls=%d", options.max_calls)
                return
            plan = ledger.solve(state, task, "recovery", task_index=i, step=step, pass_index=draw)
            report.recovery_calls += 1
            if plan:
                generator.add_recovery(plan)
            else:
                report.recovery_failed_calls += 1
                given_up.append(row)


def loop_adds_whole_plans(coverage: str, max_passes: int, adaptive) -> bool:
    """Whether every plan the coverage loop may add starts at a task's x0 (or it adds none), as
    `detector.identify` needs: the adaptive loop calling from x0 only, or no sequential pass."""
    if coverage == "adaptive":
        return adaptive is not None and adaptive.call_from == "x0" and not adaptive.call_uncovered
    return max_passes == 0


def train_toil(domain, ledger: OracleLedger, spec: ControllerSpec, detector_cfg, train_tasks,
               val_tasks, max_steps: int, max_passes: int, feedback_params=(), coverage: str = "sequential",
               adaptive=None, recovery: RecoveryOptions | None = None, seed: int = 0,
               start_rating: StartRatingOptions | None = None):
    """Algorithm 1. Returns the generator Pi and a report of what the loop did. `adaptive`: the
    AdaptiveOptions of `coverage=adaptive` (toil/coverage.py); `start_rating`: phase 4's options
    (toil/start_rating.py; None or tasks 0: no phase 4); `recovery`: phase 5's (toil/recovery.py;
    None or draws 0: no phase 5), its rollouts' streams keyed on `seed`."""
    report = ToilReport()
    variant = selection_config(detector_cfg, domain)
    rule = SelectionRule.from_config(variant)
    recovery = recovery or RecoveryOptions()
    recovery.check_domain(domain, rule)  # before any oracle call
    start_rating = start_rating or StartRatingOptions()
    start_rating.check_domain(domain, rule)
    if rule.identify != "none" and not loop_adds_whole_plans(coverage, max_passes, adaptive):
        # a rollout identifies among the plans whose first knot it could start on, so a plan the
        # loop makes from a mid-rollout state would never be flown and the loop would call again
        raise ConfigError("detector.identify", rule.identify,
                          "identifies within a rollout among whole plans, and this coverage loop calls from "
                          "mid-rollout states: use it with algo.max_passes=0, or with algo.coverage=adaptive "
                          "algo.call_from=x0 (and algo.call_uncovered=false), or detector.identify=none")
    scaler, controllers = initial_controllers(domain, ledger, spec, train_tasks, feedback_params, report,
                                              condition_weight=variant["condition_weight"])
    generator = TrajectoryGenerator(domain, scaler, None, spec, feedback_params,
                                    detector=detector_from_config(detector_cfg), rule=rule)
    log.info("selection: %s", variant)
    for c in controllers:
        generator.add(c)
    if generator.tunes_bandwidth:  # MMD: a bandwidth by rule or by validation rollouts
        report.bandwidth = choose_bandwidth(generator, detector_cfg, val_tasks, max_steps, report)
        generator = generator.with_bandwidth(report.bandwidth)
    else:  # a detector with no bandwidth (k-NN): its own length scale, for the report
        report.bandwidth = generator.bandwidth
    log.info("bandwidth %.4g (median heuristic %.4g)", report.bandwidth, report.median_bandwidth)
    t0 = time.perf_counter()
    loop = {"sequential": coverage_loop, "batched": batched_coverage_loop}.get(coverage)
    if coverage == "adaptive" and adaptive is not None:
        def retune(gen):  # the bandwidth rule again for a grown library (validation rollouts only)
            if not gen.tunes_bandwidth:
                return gen
            report.bandwidth = choose_bandwidth(gen, detector_cfg, val_tasks, max_steps, report)
            return gen.with_bandwidth(report.bandwidth)
        loop = functools.partial(adaptive_coverage_loop, options=adaptive, retune=retune)
    if loop is None:
        raise ConfigError("algo.coverage", coverage, COVERAGE_CHOICES)
    generator = loop(generator, ledger, spec, train_tasks, max_steps, max_passes, report) or generator
    log.info("coverage loop: %d passes, %d oracle calls, %d states given up, %.1fs",
             report.passes, report.coverage_calls, report.given_up_states, time.perf_counter() - t0)
    if report.given_up_states:  # uncovered for good: the run's result should say so out loud
        log.warning("coverage loop: %d states given up (the oracle found no plan from them; "
                    "given_up_states in metrics.json)", report.given_up_states)
    if start_rating.on:
        t0 = time.perf_counter()
        rating = generator.start_rating = start_rating_phase(generator, max_steps, start_rating)
        cross_validated = report.start_rating_cross_validated = rating.cross_validated()
        log.info("start rating: %d plans on %d fresh tasks at level %g (mean success %.3f, best plan %.3f; "
                 "the rated start, leave-one-out: %s), %.1fs", len(rating.candidates), start_rating.tasks,
                 start_rating.level, rating.success.mean(), rating.success.mean(0).max(),
                 format_rate(int(cross_validated.sum()), len(cross_validated)), time.perf_counter() - t0)
    if recovery.on:
        t0 = time.perf_counter()
        recovery_phase(generator, ledger, train_tasks, max_steps, recovery, seed, report)
        log.info("recovery phase: %d disturbed rollouts (%d failed), %d oracle calls (%d failed), "
                 "%d recovery plans, %.1fs", report.recovery_rollouts, report.recovery_rollout_failures,
                 report.recovery_calls, report.recovery_failed_calls, len(generator.recovery),
                 time.perf_counter() - t0)
    later = [name for name, on in (("start_rating", start_rating.on), ("recovery", recovery.on)) if on]
    if report.adaptive and later:  # the certificate must be the final generator's
        report.adaptive = certify_again(generator, adaptive, report.adaptive_state, ledger, max_steps, later)
    return generator, report


def run(ctx):
    """`algo=toil` (conf/algo/toil.yaml `_target_`): Algorithm 1 on the training tasks, then
    Algorithm 3 on the test tasks. Returns (test rollouts, metrics, generator)."""
    from toil.evaluation import evaluate_generator
    from toil.settings import feedback_param_indices

    t0 = time.perf_counter()
    cfg = ctx.cfg
    feedback = feedback_param_indices(ctx.domain, cfg.setting.name) if ctx.spec.feedback else ()
    coverage = cfg.algo.get("coverage", "sequential")
    generator, report = train_toil(ctx.domain, ctx.ledger, ctx.spec, cfg.detector, ctx.train_tasks, ctx.val_tasks,
                                   cfg.max_steps, cfg.algo.max_passes, feedback, coverage, adaptive_options(cfg),
                                   RecoveryOptions.from_config(cfg), cfg.seed, StartRatingOptions.from_config(cfg))
    metrics = {"training_time_s": time.perf_counter() - t0, "oracle_calls": ctx.ledger.calls,
               "oracle_failures": ctx.ledger.failures, "oracle_solve_time_s": ctx.ledger.solve_time_s,
               "n_controllers": len(generator), "bandwidth": report.bandwidth,
               "median_bandwidth": report.median_bandwidth, "bandwidth_validation": report.bandwidth_validation,
               "coverage_passes": report.passes, "coverage_oracle_calls": report.coverage_calls,
               "given_up_states": report.given_up_states, "hit_max_passes": report.hit_max_passes,
               "initial_oracle_failures": report.initial_failures, **report.adaptive}
    if generator.start_rating is not None:  # phase 4 ran (toil/start_rating.py)
        rating = generator.start_rating
        metrics.update(start_rating_tasks=len(rating.conditions), start_rating_plans=len(rating.candidates),
                       start_rating_rollouts=int(rating.success.size), start_rating_level=rating.level,
                       start_rating_mean_success=float(rating.success.mean()),
                       start_rating_best_plan_success=float(rating.success.mean(0).max()))
        cross_validated = success_summary(report.start_rating_cross_validated)
        metrics.update(start_rating_cross_validated_success=cross_validated["success_rate"],
                       start_rating_cross_validated_ci=cross_validated["success_ci"])
    if report.recovery_rollouts:  # phase 5 ran (toil/recovery.py)
        metrics.update(recovery_plans=len(generator.recovery), recovery_oracle_calls=report.recovery_calls,
                       recovery_oracle_failures=report.recovery_failed_calls,
                       recovery_rollouts=report.recovery_rollouts,
                       recovery_rollout_failures=report.recovery_rollout_failures)
    if cfg.save_generator:
        generator.save(ctx.run_dir / "generator.npz")
    rollouts = evaluate_generator(generator, ctx.test_tasks, cfg.max_steps)
    metrics["policy_path"] = generator.policy_path  # which backend produced every test control
    return rollouts, metrics, generator


def adaptive_options(cfg):
    """`coverage=adaptive`: its options (toil/coverage.py); None for the other loops."""
    from toil.coverage import AdaptiveOptions

    return AdaptiveOptions.from_config(cfg) if cfg.algo.get("coverage", "sequential") == "adaptive" else None
