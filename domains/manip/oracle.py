"""The hand's oracle: CMA-ES over push and lift parameterizations, scored by batched MuJoCo.

For each family (push, lift: `families`) it runs CMA-ES (the `cma` package) over that
family's parameters in [0, 1], starting from a quasi-static initial guess
(`plans.initial_guess`). Every candidate plan is executed in MuJoCo under every centre of
mass it must work for (one sample when alpha is known; when the task carries posterior
samples, those plus `robust_samples` fresh draws from P(alpha | o): the sampled robust
problem, Eqn. 3; with `com_margin`, a known alpha and its two harder neighbours) in one
`mujoco.rollout` call on `domain.n_threads` threads. A candidate's
score is its effort (integral of |qdot|^2, angles weighted, plus finger torque^2) averaged
over samples, plus a failure penalty with shaped terms for every sample it fails on.

A candidate succeeds under a sample as the domain's judge says, the hold after the goal
included (`domain.hold_verdicts`, `domain.hold_s`). Only a plan re-judged by
`domain.judge_plan` as reaching the goal (and holding it) under every sample is returned (for
a known alpha: the true one); otherwise an `OracleFailure`. A robust plan
carries its knot states under every sample (`info["sample_states"]`, `info["posterior_samples"]`):
TOIL fits one local controller per sample, so a rollout under any of them is tracked by the
controller whose states it follows, not only by the sample mean's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from domains.manip import judge as judging
from domains.manip import plans
from domains.manip.domain import ManipDomain
from domains.manip.model import N_HAND, OBJ_POS, OBJ_QUAT
from domains.manip.registration import quat_mul
from toil.domain import Task
from domains.manip.schema import ManipOracleConfig
from toil.config_schema import built as built_record
from toil.errors import ConfigError
from toil.types import OracleFailure, Trajectory


@dataclass(frozen=True)
class Scenario:
    """What one candidate execution meets: the COM sample, the start state, and (a disturbance
    draw) its shock rows (knot t's servo target offsets and friction factors, the layout of
    domains/manip/disturbance.py; None: undisturbed) and the compiled model they make."""

    params: np.ndarray
    start: np.ndarray
    shocks: np.ndarray | None
    model: object


def _request_key(x0, task) -> list[int]:
    import hashlib

    data = np.concatenate([np.asarray(x0, float).ravel(), np.asarray(task.params, float).ravel(),
                           np.asarray(task.condition, float).ravel()])
    digest = hashlib.sha256(np.ascontiguousarray(data).tobytes()).digest()
    return [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4)]


class ManipCMAOracle:
    domain_type = ManipDomain  # ServesDomains: the oracle config is checked against the domain first
    # AnswerNeutralKeys: how a run learns, reports or threads its solves; no answer depends on them
    # (com_clip only shapes which tasks are drawn, not the answer to a given task)
    answer_neutral_keys = frozenset({"domain.n_threads", "domain.fingertip_features", "domain.selection",
                                     "domain.bandwidth_candidates", "domain.com_clip", "domain.feedback_gain",
                                     "domain.register_start"})

    def __init__(self, domain, families=("push", "lift"), popsize=10, max_generations=8,
                 min_generations=2, give_up_generations=4, sigma0=0.15, stop_at_first_success=True,
                 robust_samples=6,
                 finger_torque_weight=0.1, failure_penalty=20.0, margin_weight=0.5, com_margin=0.0,
                 disturbance_draws=0, disturbance_level=1.0, disturbance_pass=0.5, disturbance_start=True,
                 seed=0):
        self.domain = domain
        # every key's type and range: the record ManipOracleConfig (domains/manip/schema.py)
        built_record(ManipOracleConfig, {k: v for k, v in locals().items() if k not in ("self", "domain")}, "oracle")
        self.families = list(families)
        self.popsize = popsize
        self.max_generations = max_generations
        self.min_generations = min_generations
        self.give_up_generations = give_up_generations
        self.robust_samples = robust_samples
        self.sigma0 = float(sigma0)
        self.stop_at_first_success = bool(stop_at_first_success)
        self.finger_torque_weight = float(finger_torque_weight)
        self.failure_penalty = float(failure_penalty)
        self.margin_weight = float(margin_weight)
        if not com_margin < domain.radius:
            raise ConfigError("oracle.com_margin", com_margin,
                              f"expected a distance in metres in [0, {domain.radius:g}) (the cylinder's radius)")
        self.com_margin = float(com_margin)
        self.disturbance_draws = disturbance_draws
        self.disturbance_level = float(disturbance_level)
        self.disturbance_pass = float(disturbance_pass)
        self.disturbance_start = disturbance_start
        self.seed = int(seed)
        self.n_solves = 0
        self.build_time_s = 0.0  # ReportsBuildTime: nothing is built before a solve
        self.robust_build_time_s = None

    # -- which centres of mass a plan must work for ---------------------------------------
    def samples_for(self, task: Task) -> np.ndarray:
        """The task's own alpha (with `com_margin`: and its harder neighbours), or its posterior
        samples plus `robust_samples` fresh ones."""
        if task.posterior_samples is None:
            own = np.atleast_2d(np.asarray(task.params, float))
            return own if self.com_margin == 0.0 else np.vstack([own, self.harder_neighbours(own[0])])
        own = np.asarray(task.posterior_samples, float)
        extra = max(0, self.robust_samples - len(own))
        if extra == 0:
            return own
        # drawn from the observation alone (never from the true alpha), reproducibly
        key = [self.seed, *np.round(np.asarray(task.condition, float) * 1e6).astype(np.int64).tolist()]
        fresh = self.domain.sample_posterior(task.condition, extra, np.random.default_rng(np.abs(key)))
        return np.vstack([own, fresh])

    def harder_neighbours(self, params) -> np.ndarray:
        """The centre of mass moved `com_margin` radially outward and, apart, as far up (clipped to
        `com_clip` x r and to the cylinder's length): a push tips sooner for a COM further from the
        axis or higher, so a plan that also holds for these has slack for the test COMs whose
        nearest plan this is. Known alpha only; the plan's states stay the true alpha's."""
        params = np.asarray(params, float)
        r, l = params[3], params[4]
        xy, rho = params[:2], float(np.hypot(*params[:2]))
        out, up = params.copy(), params.copy()
        goal = np.asarray(self.domain.goal, float)
        direction = xy / rho if rho > 1e-9 else goal / max(np.linalg.norm(goal), 1e-12)  # at the axis: towards the goal
        out[:2] = direction * max(rho, min(rho + self.com_margin, self.domain.com_clip * r))  # never inward
        up[2] = min(params[2] + self.com_margin, l)
        return np.stack([out, up])

    # -- run-time disturbances a plan should tolerate (`disturbance_draws`) ------------------
    def draws_for(self, x0, samples, rng) -> list[Scenario]:
        """`disturbance_draws` realisations of the domain's run-time disturbances (its
        `domain.disturbance` magnitudes at `disturbance_level`: the cylinder's start pose, servo
        target offsets, friction factors), each under one of the samples in turn, drawn once per
        solve so every candidate of the search meets the same ones."""
        if self.disturbance_draws == 0:
            return []
        dom = self.domain.at_disturbance_level(self.disturbance_level)
        home = np.asarray(dom.x0, float)
        out = []
        for d in range(self.disturbance_draws):
            drawn = dom.draw_disturbance(rng, plans.N_KNOTS)
            start = np.array(x0, dtype=float)  # the draw's pose change applied to this solve's start
            if self.disturbance_start:
                start[OBJ_POS.start:OBJ_POS.start + 2] += (drawn.start - home)[OBJ_POS.start:OBJ_POS.start + 2]
                start[OBJ_QUAT] = quat_mul(drawn.start[OBJ_QUAT], start[OBJ_QUAT])
            params = samples[d % len(samples)]
            out.append(Scenario(params=params, start=start, shocks=drawn.shocks,
                                model=dom.disturbed_model(params, drawn.shocks[0])))
        return out

    # -- scoring a batch of candidate plans ------------------------------------------------
    def _score(self, x0, family, zs, samples, draws=()):
        """(scores (P,), success (P,), efforts (P,), draws passed (P,)) of P candidates, each under
        every sample and every disturbance draw: success means under every sample (undisturbed);
        the draws add their failures and margins to the score and count apart."""
        dom = self.domain
        scene = dom.scene(samples[0])
        built = [plans.build_plan(family, x0, scene, z) for z in zs]
        P, S = len(zs), len(samples)
        scenarios = [Scenario(params=p, start=x0, shocks=None, model=dom.model_for(p)) for p in samples] + list(draws)
        N = len(scenarios)
        targets = np.stack([t for t, _ in built])
        durations = np.stack([d for _, d in built])
        valid = np.array([dom.targets_valid(t) for t in targets])
        reps, which = np.repeat(np.arange(P), N), np.tile(np.arange(N), P)
        run_targets = targets[reps].copy()
        for i, j in enumerate(which):
            shocks = scenarios[j].shocks
            if shocks is not None:  # the servo saturates: an offset target stays within the joint ranges
                offsets = shocks[:run_targets.shape[1], :N_HAND]
                run_targets[i] = np.clip(run_targets[i] + offsets, dom._ctrl_low, dom._ctrl_high)
        params = np.stack([scenarios[j].params for j in which])
        models = [scenarios[j].model for j in which]
        fine, sensors, reset, ends = dom.simulate(params, np.stack([scenarios[j].start for j in which]),
                                                  run_targets, durations[reps], models=models)
        judged = [dom.judge_fine(fine[i, :ends[i][-1] + 1], sensors[i, :ends[i][-1] + 1], reset[i], ends[i], params[i])
                  for i in range(P * N)]
        # a knot at the goal succeeds only through the domain's hold (one batched simulation for all)
        at_goal = [i for i, (status, _) in enumerate(judged) if status == "goal"]
        held = dom.hold_verdicts([fine[i, ends[i][judged[i][1]]] for i in at_goal], params[at_goal],
                                 models=[models[i] for i in at_goal])
        statuses = [status for status, _ in judged]
        for i, verdict in zip(at_goal, held):
            statuses[i] = verdict
        scores, success, efforts, passed = np.zeros(P), np.ones(P, bool), np.zeros(P), np.zeros(P, int)
        for i in range(P * N):
            c, end = reps[i], ends[i][-1]
            ok = statuses[i] == "goal" and valid[c]
            effort, penalty = self._cost(fine[i, :end + 1], sensors[i, :end + 1], targets[c], durations[c], x0, ok)
            if which[i] < S:  # undisturbed: the plan must succeed under every sample
                scores[c] += (effort + penalty) / S
                efforts[c] += effort / S
                success[c] &= ok
            else:  # a disturbance draw: its failures and margins count, its effort is noise
                scores[c] += penalty / (N - S)
                passed[c] += ok
        return scores, success, efforts, passed

    def _cost(self, path, sens, targets, durations, x0, ok) -> tuple[float, float]:
        """(effort, penalty) of one executed plan: effort of the targets plus finger torque; slack
        in every tolerance, plus the failure penalty with shaped terms where it failed."""
        dom, tol = self.domain, self.domain.tol
        torque = float(np.sum(sens[:, judging.SENS_FINGER] ** 2) * dom.hand.timestep)
        effort = plans.effort(targets, durations, x0[plans.NQ + plans.NV:]) + self.finger_torque_weight * torque
        margins = np.array([judging.goal_distance(path[-1], dom.goal) / tol.goal_tolerance,
                            judging.tilt_deg(path).max() / tol.max_tilt,
                            -sens[:, judging.SENS_MIN_DIST].min() / tol.max_penetration,
                            np.linalg.norm(sens[:, judging.SENS_TABLE_FORCE], axis=1).max() / tol.max_table_force])
        margins = np.nan_to_num(margins, nan=10.0, posinf=10.0)
        penalty = self.margin_weight * np.sum(np.maximum(margins - 0.5, 0.0))
        if not ok:
            penalty += self.failure_penalty + np.sum(np.minimum(margins, 5.0))
        return effort, float(penalty)

    def _search(self, x0, family, samples, rng, draws=()):
        """CMA-ES over one family; every successful candidate seen, those that also pass
        `disturbance_pass` of the draws first, then best score first."""
        import cma

        scene = self.domain.scene(samples[0])
        start = plans.initial_guess(family, scene, samples[:, :3], self.domain.hand.table_friction)
        es = cma.CMAEvolutionStrategy(start, self.sigma0, {
            "bounds": [0.0, 1.0], "popsize": self.popsize, "seed": int(rng.integers(1, 2 ** 31 - 1)),
            "verbose": -9, "maxiter": self.max_generations})
        need = int(np.ceil(self.disturbance_pass * len(draws)))
        found, evaluations = [], 0
        candidates = [start[None]]  # the guess itself, then CMA-ES's generations
        for generation in range(-1, self.max_generations):
            zs = candidates[0] if generation < 0 else np.array(es.ask())
            scores, success, efforts, passed = self._score(x0, family, zs, samples, draws)
            evaluations += len(zs)
            if generation >= 0:
                es.tell(list(zs), scores.tolist())
            found += [(s, e, z, n >= need) for s, e, z, n, ok in zip(scores, efforts, zs, passed, success) if ok]
            if generation < 0:
                continue
            if any(f[3] for f in found) and generation + 1 >= self.min_generations:
                break
            if not found and generation + 1 >= self.give_up_generations:
                break  # this family is hopeless here; the next one gets the time
        found.sort(key=lambda f: (not f[3], f[0]))
        return [(s, e, z) for s, e, z, _ in found], evaluations, generation + 1

    def _verify(self, x0, family, z, samples, params_for_states, robust: bool):
        """Re-judge one plan under every sample; (targets, durations, knot states) or None."""
        scene = self.domain.scene(samples[0])
        targets, durations = plans.build_plan(family, x0, scene, z)
        for s in samples:
            if self.domain.judge_plan(x0, targets, durations, s)[0] != "goal":
                return None
        if robust:  # every sample keeps the whole plan; the reference states are the mean's, and
            # each sample's own knot states make one local controller each (toil.settings.local_trajectories)
            per_sample = np.stack([self.domain.knot_states(x0, targets, durations, s) for s in samples])
            return targets, durations, self.domain.knot_states(x0, targets, durations, params_for_states), per_sample
        _, _, knots = self.domain.judge_plan(x0, targets, durations, params_for_states)
        n = len(knots) - 1  # the episode ends at the first knot at the goal: so does the plan
        return targets[:n], durations[:n], knots, None

    def solve(self, x0, task: Task, rng: np.random.Generator | None = None):
        t0 = time.perf_counter()
        x0 = np.asarray(x0, float)
        # the search's randomness comes from the question itself (start state and task), not from
        # how many solves this instance made: the same call gives the same plan in any worker
        rng = rng or np.random.default_rng([self.seed, *_request_key(x0, task)])
        self.n_solves += 1
        samples = self.samples_for(task)
        robust = task.posterior_samples is not None
        # the reference the local controller tracks: the true alpha, or (robust) the sample mean
        reference = np.asarray(task.params, float) if not robust else samples.mean(axis=0)
        draws = self.draws_for(x0, samples, rng)
        best, attempts = None, []
        for family in self.families:
            found, evaluations, generations = self._search(x0, family, samples, rng, draws)
            attempt = {"family": family, "evaluations": evaluations, "generations": generations,
                       "successful_candidates": len(found)}
            attempts.append(attempt)
            for score, effort, z in found[:3]:
                verified = self._verify(x0, family, z, samples, reference, robust)
                if verified is not None:
                    attempt.update(score=float(score), effort=float(effort))
                    if best is None or score < best[0]:
                        best = (score, effort, family, z, verified)
                    break
            if best is not None and self.stop_at_first_success:
                break
        elapsed = time.perf_counter() - t0
        if best is None:
            return OracleFailure(reason=f"no plan succeeded under all {len(samples)} centres of mass "
                                        f"({', '.join(str(a['family']) + ': ' + str(a['evaluations']) + ' evaluated' for a in attempts)})",
                                 info={"attempts": attempts, "solve_time_s": elapsed})
        score, effort, family, z, (targets, durations, knots, sample_states) = best
        info = {"family": family, "score": float(score), "effort": float(effort),
                "parameters": plans.FAMILIES[family].physical(z), "z": np.asarray(z), "attempts": attempts,
                "n_samples": len(samples), "robust": robust, "solve_time_s": elapsed}
        if robust:  # the plan's state trajectory under every centre of mass it was verified for
            info.update(posterior_samples=samples, sample_states=sample_states)
        return Trajectory(states=knots, controls=targets, durations=durations,
                          params=reference, condition=np.asarray(task.condition, float), info=info)
