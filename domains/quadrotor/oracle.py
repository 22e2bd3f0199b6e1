"""CasADi/IPOPT oracle for the planar quadrotor: direct multiple shooting, free final time.

One NLP per sample count S, built once and re-solved from any state (Algorithm 1 calls it
mid-rollout). S = 1 is the plain problem; a task with `posterior_samples` (setting=partial)
gets Eqn. 3: one shared thrust sequence and knot duration, one state trajectory per sample,
every constraint per sample, the cost averaged over samples, warm-started from the plain
solution at the samples' mean parameters.

Per sample: RK4 inside the NLP (`substeps` per interval), clearance from every obstacle at
every NLP substep (with a margin), the ground, the world's walls, |theta| and |thetadot|
bounded at the knots (the verification sees the path between them), thrusts inside [thrust_margin, 1 - thrust_margin] x u_max (headroom for
feedback). Cost: mean over samples of
    sum_k |u_k / u_hover|^2 dt / 2  +  w_rate sum_k thetadot_k^2 dt  -  w_clear mean_k sat(softmin clearance)
(hovering costs 1 per second, so the cost also prices time). The final knot lies in the goal
disk, within `goal_fraction` of its radius (in the robust problem every sample's final knot,
within `robust_goal_fraction`: the samples spread, so they need more of the disk).

Every plan is re-simulated with the domain's own simulator and judge (under every sample for
a robust plan) and must reach the goal without collision; anything else is an `OracleFailure`.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from domains.quadrotor.domain import QuadrotorDomain
from toil.domain import Task
from domains.quadrotor.schema import QuadrotorOracleConfig
from toil.config_schema import built
from toil.errors import ConfigError
from toil.types import OracleFailure, Trajectory


class QuadrotorOracle:
    domain_type = QuadrotorDomain  # toil.domain.ServesDomains: checked before any call
    # config keys no answer depends on (toil.domain.AnswerNeutralKeys): the policy's own weights and clip
    answer_neutral_keys = frozenset({"domain.lqr_q", "domain.lqr_r", "domain.lqr_qf", "domain.dt_clip"})

    def __init__(self, domain: QuadrotorDomain, n_knots: int = 21, substeps: int = 4, obstacle_margin: float = 0.2,
                 ground_margin: float = 0.2, goal_fraction: float = 0.5, thrust_margin: float = 0.1,
                 theta_max: float = 0.8, thetadot_max: float = 4.0, w_rate: float = 0.05, w_clear: float = 0.5,
                 clear_saturation: float = 1.0, cruise_speed: float = 3.0, time_bounds=(0.3, 8.0),
                 n_retries: int = 2, retry_bulge: float = 1.0, max_iter: int = 500, max_cpu_time: float = 5.0,
                 robust_samples: int | None = None, robust_goal_fraction: float = 0.9,
                 robust_mu_init: float = 1e-3, robust_max_iter: int = 300):
        if not isinstance(domain, QuadrotorDomain):
            raise ConfigError("oracle", type(self).__name__, f"serves domain=quadrotor only, got a {type(domain).__name__}")
        # every key's type and range: the record QuadrotorOracleConfig (domains/quadrotor/schema.py)
        built(QuadrotorOracleConfig, {k: v for k, v in locals().items() if k not in ("self", "domain")}, "oracle")
        t_lo, t_hi = (float(t) for t in time_bounds)
        self._options = dict(n_knots=n_knots, substeps=substeps, obstacle_margin=obstacle_margin,
                             ground_margin=ground_margin, goal_fraction=goal_fraction, thrust_margin=thrust_margin,
                             theta_max=theta_max, thetadot_max=thetadot_max, w_rate=w_rate, w_clear=w_clear,
                             clear_saturation=clear_saturation, cruise_speed=cruise_speed,
                             time_bounds=(t_lo, t_hi), n_retries=n_retries, retry_bulge=retry_bulge,
                             max_iter=max_iter, max_cpu_time=max_cpu_time, robust_samples=robust_samples,
                             robust_goal_fraction=robust_goal_fraction, robust_mu_init=robust_mu_init,
                             robust_max_iter=robust_max_iter)
        self.domain = domain
        self.n_knots = int(n_knots)
        self.N = self.n_knots - 1
        self.substeps = int(substeps)
        self.obstacle_margin, self.ground_margin = float(obstacle_margin), float(ground_margin)
        self.goal_fraction, self.thrust_margin = float(goal_fraction), float(thrust_margin)
        self.theta_max, self.thetadot_max = float(theta_max), float(thetadot_max)
        self.w_rate, self.w_clear, self.clear_saturation = float(w_rate), float(w_clear), float(clear_saturation)
        self.cruise_speed, self.time_bounds = float(cruise_speed), (t_lo, t_hi)
        self.n_retries, self.retry_bulge = int(n_retries), float(retry_bulge)
        self.max_iter, self.max_cpu_time = int(max_iter), float(max_cpu_time)
        self.robust_goal_fraction, self.robust_mu_init = float(robust_goal_fraction), float(robust_mu_init)
        self.robust_max_iter = int(robust_max_iter)
        self.n_solves = 0
        self._problems: dict[int, dict] = {}
        t0 = time.perf_counter()
        self._problem(1)
        self.build_time_s = time.perf_counter() - t0
        self.robust_build_time_s: float | None = None
        if robust_samples is not None and robust_samples > 1:  # partial: build Eqn. 3 before any solve
            self._problem(int(robust_samples))

    def with_knots(self, n_knots: int) -> "QuadrotorOracle":
        """toil.domain.KnotBudget: the same problem and options with `n_knots` knots (its own build)."""
        if int(n_knots) == self.n_knots:
            return self
        return type(self)(self.domain, **{**self._options, "n_knots": int(n_knots)})

    # -- NLP construction ----------------------------------------------------------------
    def _ipopt_options(self, S: int) -> dict:
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-6,
                "ipopt.max_iter": self.max_iter if S == 1 else self.robust_max_iter,
                "ipopt.max_cpu_time": self.max_cpu_time}
        if S > 1:  # started from the nominal plan, already near a solution
            opts["ipopt.mu_init"] = self.robust_mu_init
        return opts

    def _sample_block(self, xs, us, T, p):
        """One sample's shooting constraints and cost."""
        d, N, M = self.domain, self.N, self.substeps
        mass, inertia, wind = p[0], p[1], p[2]
        h = T / N / M
        hover = 0.5 * mass * d.gravity

        def f(x, u):
            thrust = u[0] + u[1]
            return ca.vertcat(x[3], x[4], x[5],
                              (-thrust * ca.sin(x[2]) + d.drag * (wind - x[3])) / mass,
                              (thrust * ca.cos(x[2]) - d.drag * x[4]) / mass - d.gravity,
                              d.arm * (u[1] - u[0]) / inertia)

        g, lbg, ubg, clear = [], [], [], []
        cost = 0
        for k in range(N):
            x = xs[k]
            for _ in range(M):
                k1 = f(x, us[k])
                k2 = f(x + 0.5 * h * k1, us[k])
                k3 = f(x + 0.5 * h * k2, us[k])
                k4 = f(x + h * k3, us[k])
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                for ox, oz, r in d.obstacles:
                    g.append((x[0] - ox) ** 2 + (x[1] - oz) ** 2)
                    lbg.append((r + self.obstacle_margin) ** 2)
                    ubg.append(ca.inf)
            g.append(xs[k + 1] - x)  # continuity (multiple shooting)
            lbg += [0.0] * 6
            ubg += [0.0] * 6
            cost += (0.5 * ca.sumsqr(us[k] / hover) + self.w_rate * xs[k + 1][5] ** 2) * (T / N)
            if len(d.obstacles):
                dist = [ca.sqrt((xs[k + 1][0] - ox) ** 2 + (xs[k + 1][1] - oz) ** 2 + 1e-6) - r for ox, oz, r in d.obstacles]
                softmin = -0.25 * ca.log(sum(ca.exp(-4.0 * di) for di in dist))
                clear.append(self.clear_saturation * ca.tanh(softmin / self.clear_saturation))
        if clear:
            cost -= self.w_clear * sum(clear) / len(clear)
        return g, lbg, ubg, cost

    def _build(self, S: int) -> dict:
        d, N = self.domain, self.N
        p = ca.SX.sym("p", 3 * S)
        T = ca.SX.sym("T")
        us = [ca.SX.sym(f"u{k}", 2) for k in range(N)]
        xs = [[ca.SX.sym(f"x{i}_{k}", 6) for k in range(N + 1)] for i in range(S)]
        g, lbg, ubg, cost = [], [], [], 0
        r_goal2 = (self.goal_fraction * d.goal_radius) ** 2
        for i in range(S):
            gi, lbgi, ubgi, ci = self._sample_block(xs[i], us, T, p[3 * i:3 * i + 3])
            g += gi
            lbg += lbgi
            ubg += ubgi
            cost += ci / S
            g.append(ca.sumsqr(xs[i][N][:2] - d.goal))  # every sample ends in the goal disk
            lbg.append(0.0)
            ubg.append(r_goal2 if S == 1 else (self.robust_goal_fraction * d.goal_radius) ** 2)
        w = [T]  # stage-ordered: T, (x0^1..x0^S, u0), ..., (xN^1..xN^S)
        for k in range(N):
            w += [xs[i][k] for i in range(S)] + [us[k]]
        w += [xs[i][N] for i in range(S)]
        nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
        solver = ca.nlpsol(f"quadrotor{S}", "ipopt", nlp, self._ipopt_options(S))
        return {"solver": solver, "lbg": np.array(lbg), "ubg": np.array(ubg), "S": S}

    def _problem(self, S: int) -> dict:
        if S not in self._problems:
            t0 = time.perf_counter()
            self._problems[S] = self._build(S)
            if S > 1:
                self.robust_build_time_s = (self.robust_build_time_s or 0.0) + time.perf_counter() - t0
        return self._problems[S]

    # -- packing, bounds, guesses --------------------------------------------------------
    def _pack(self, T, states, U) -> np.ndarray:
        """states (S, N+1, 6), U (N, 2) into the stage-ordered vector."""
        w = [np.atleast_1d(float(T))]
        for k in range(self.N):
            w += [states[:, k].ravel(), U[k]]
        w.append(states[:, -1].ravel())
        return np.concatenate(w)

    def _unpack(self, w, S: int):
        N = self.N
        w = np.asarray(w, dtype=float).ravel()
        body = w[1:1 + (6 * S + 2) * N].reshape(N, 6 * S + 2)
        X = np.concatenate([body[:, :6 * S].reshape(N, S, 6), w[1 + (6 * S + 2) * N:].reshape(1, S, 6)])
        return float(w[0]), X.transpose(1, 0, 2), body[:, 6 * S:]

    def _bounds(self, x0, S: int):
        d = self.domain
        x_lo, x_hi, z_hi = d.world
        wall = self.ground_margin  # walls and ground at the knots (the judge sees between them)
        free_lo = np.array([x_lo + wall, wall, -self.theta_max, -np.inf, -np.inf, -self.thetadot_max])
        free_hi = np.array([x_hi - wall, z_hi - wall, self.theta_max, np.inf, np.inf, self.thetadot_max])
        u_lo = np.full(2, self.thrust_margin * d.u_max)
        u_hi = np.full(2, (1 - self.thrust_margin) * d.u_max)
        lbx, ubx = [np.array([self.time_bounds[0]])], [np.array([self.time_bounds[1]])]
        for k in range(self.N + 1):
            lo, hi = (x0, x0) if k == 0 else (free_lo, free_hi)
            lbx += [lo] * S
            ubx += [hi] * S
            if k < self.N:
                lbx.append(u_lo)
                ubx.append(u_hi)
        return np.concatenate(lbx), np.concatenate(ubx)

    def initial_guess(self, x0, params, bulge: float = 0.0) -> np.ndarray:
        """A straight line to the goal (bent sideways by `bulge` metres) at cruise speed, hover thrust."""
        N, goal = self.N, self.domain.goal
        s = np.linspace(0.0, 1.0, N + 1)
        delta = goal - x0[:2]
        length = max(float(np.linalg.norm(delta)), 1e-9)
        normal = np.array([-delta[1], delta[0]]) / length
        xz = x0[:2] + s[:, None] * delta + bulge * np.sin(np.pi * s)[:, None] * normal
        T = float(np.clip(length / self.cruise_speed, *self.time_bounds))
        velocity = np.gradient(xz, T / N, axis=0)
        X = np.column_stack([xz, np.zeros(N + 1), velocity, np.zeros(N + 1)])
        X[0] = x0
        hover = 0.5 * float(params[0]) * self.domain.gravity
        U = np.clip(np.full((N, 2), hover), self.thrust_margin * self.domain.u_max,
                    (1 - self.thrust_margin) * self.domain.u_max)
        return self._pack(T, X[None], U)

    def _bulges(self) -> list[float]:
        """Initial-guess bends: straight first, then alternating sides, growing."""
        return [0.0] + [self.retry_bulge * (1 + i // 2) * (1 if i % 2 == 0 else -1) for i in range(self.n_retries)]

    def _nlp(self, problem, guess, lbx, ubx, p):
        t0 = time.perf_counter()
        solver = problem["solver"]
        sol = solver(x0=guess, lbx=lbx, ubx=ubx, lbg=problem["lbg"], ubg=problem["ubg"], p=p)
        self.n_solves += 1
        stats = solver.stats()
        attempt = {"status": stats["return_status"], "iterations": stats.get("iter_count"),
                   "solve_time_s": time.perf_counter() - t0}
        return attempt, (sol if stats["success"] else None)

    def knot_states(self, x0, U, durations, params) -> np.ndarray:
        """Every knot of the whole plan under `params`, simulated on past any event (no judging)."""
        d, x, out = self.domain, np.asarray(x0, float), [np.asarray(x0, float)]
        for u, dt in zip(U, durations):
            x = d.step_batch(x[None], u[None], np.array([dt]), params, d.n_substeps(dt))[0]
            out.append(x)
        return np.array(out)

    def _plan(self, sol, S):
        T, X, U = self._unpack(sol["x"], S)
        U = np.clip(U, 0.0, self.domain.u_max)
        return T, X, U, np.full(self.N, T / self.N)

    # -- solve -----------------------------------------------------------------------------
    def solve(self, x0, task: Task, rng: np.random.Generator | None = None):
        x0 = np.asarray(x0, dtype=float)
        if task.posterior_samples is not None and len(task.posterior_samples) > 1:
            return self.solve_robust(x0, task)
        params = np.asarray(task.params if task.posterior_samples is None else task.posterior_samples[0], float)
        problem = self._problem(1)
        lbx, ubx = self._bounds(x0, 1)
        attempts, t_start = [], time.perf_counter()
        for bulge in self._bulges():
            attempt, sol = self._nlp(problem, self.initial_guess(x0, params, bulge), lbx, ubx, params)
            attempt["bulge"] = bulge
            attempts.append(attempt)
            if sol is None:
                continue
            T, _, U, durations = self._plan(sol, 1)
            verdict, _, _ = self.domain.judge_plan(x0, U, durations, params)
            attempt["verdict"] = verdict
            if verdict != "goal":
                continue
            info = {"status": attempt["status"], "cost": float(sol["f"]), "attempts": attempts,
                    "solve_time_s": time.perf_counter() - t_start}
            return Trajectory(states=self.knot_states(x0, U, durations, np.asarray(task.params, float)), controls=U,
                              durations=durations, params=np.asarray(task.params, float),
                              condition=np.asarray(task.condition, float), info=info)
        last = attempts[-1].get("verdict") or attempts[-1]["status"]
        return OracleFailure(reason=f"no verified plan after {len(attempts)} attempts (last: {last})",
                             info={"attempts": attempts, "solve_time_s": time.perf_counter() - t_start})

    def solve_robust(self, x0, task: Task):
        """Eqn. 3: one thrust sequence and knot duration for every posterior sample.

        Accepted only if, re-simulated with the domain's simulator and judge, it reaches the goal
        without collision under every sample. The returned states are the plan under
        `task.params` (the instance's own alpha); every sample's in `info["sample_states"]`.
        """
        samples = np.asarray(task.posterior_samples, dtype=float)
        params = np.asarray(task.params, dtype=float)
        S = len(samples)
        problem, nominal_problem = self._problem(S), self._problem(1)
        nominal = samples.mean(axis=0)
        lbx1, ubx1 = self._bounds(x0, 1)
        lbx, ubx = self._bounds(x0, S)
        attempts, t_start = [], time.perf_counter()
        for bulge in self._bulges():
            nominal_attempt, nominal_sol = self._nlp(nominal_problem, self.initial_guess(x0, nominal, bulge),
                                                     lbx1, ubx1, nominal)
            attempt = {"bulge": bulge, "nominal_status": nominal_attempt["status"],
                       "nominal_solve_time_s": nominal_attempt["solve_time_s"]}
            attempts.append(attempt)
            if nominal_sol is None:
                attempt["status"] = "nominal: " + nominal_attempt["status"]
                continue
            T0, _, U0, dur0 = self._plan(nominal_sol, 1)
            states0 = np.stack([self.knot_states(x0, U0, dur0, s) for s in samples])
            robust_attempt, sol = self._nlp(problem, self._pack(T0, states0, U0), lbx, ubx, samples.ravel())
            attempt.update(robust_attempt)
            if sol is None:
                attempt["status"] = "robust solve did not converge: " + robust_attempt["status"]
                continue
            T, _, U, durations = self._plan(sol, S)
            verdicts = [self.domain.judge_plan(x0, U, durations, s)[0] for s in samples]
            attempt["sample_verdicts"] = verdicts
            failed = [i for i, v in enumerate(verdicts) if v != "goal"]
            if failed:
                attempt["status"] = f"shared thrusts fail on sample {failed[0]} ({verdicts[failed[0]] or 'no goal'}) re-simulated"
                continue
            info = {"status": attempt["status"], "cost": float(sol["f"]), "attempts": attempts, "robust": True,
                    "verdict": self.domain.judge_plan(x0, U, durations, params)[0], "posterior_samples": samples,
                    "sample_states": np.stack([self.knot_states(x0, U, durations, s) for s in samples]),
                    "solve_time_s": time.perf_counter() - t_start}
            return Trajectory(states=self.knot_states(x0, U, durations, params), controls=U, durations=durations,
                              params=params, condition=np.asarray(task.condition, float), info=info)
        return OracleFailure(reason=f"no robust plan for {S} samples after {len(attempts)} attempts "
                                    f"(last: {attempts[-1]['status']})",
                             info={"attempts": attempts, "robust": True, "posterior_samples": samples,
                                   "solve_time_s": time.perf_counter() - t_start})
