"""CasADi/IPOPT oracle for the airplane: direct multiple shooting, free final time.

The NLP is built once per domain and re-solved from any state (Algorithm 1 calls it
mid-rollout). Every returned plan is re-simulated with the fine simulator and must
reach the goal without collision; anything else is an `OracleFailure`.

Cost (well-behaved across speeds, see docs/airplane.md):
    (v_ref / v)^3 * sum_k u_k^2 dt  -  w_clear * mean_k sat(softmin_o clearance_ko)
The u^2 term scales like v^3, so it is normalised; the clearance reward is a mean over
knots (not an integral over a free T, which would reward long looping paths) and
saturates, so it cannot pull a path arbitrarily far from the obstacles.

A task with `posterior_samples` (setting=partial) gets the robust problem of Eqn. 3
instead: one shared control sequence and knot durations, one state trajectory per
sample, every constraint per sample, the cost averaged over samples. It is built once
per sample count M and warm-started from the nominal (mean-parameter) solution; the plan
must pass re-simulation under every sample, else the call is an `OracleFailure`.

When no plan is robust to all M samples (`robust_max_dropped` > 0), the call falls back to
the scenario approach with discarded constraints: it drops the most extreme gains (the most
sluggish first, the sample that usually makes the shared controls infeasible), at most
`robust_max_dropped` of them, and returns the plan robust to the rest; the dropped samples
are named in `info["dropped_samples"]`, and local trajectories exist only for the kept ones.
`robust_u_margin` < 1 bounds the robust plan's controls to that fraction of `u_max`, so a
feedback law around it keeps authority to correct for the hidden gain.

With more uncertain parameters than the speed (`domain.uncertain`), plans keep
`uncertain_obstacle_margin` from the obstacles and `|u| <= uncertain_u_margin * u_max`, room for
the feedback that flies them under other wind, gain and drag; where no plan within those margins
passes re-simulation (a fast, sluggish airframe), the same attempts are made with the paper's
margins (`obstacle_margin`, the full `u_max`), so the oracle still plans every task it planned
before; `info["margins"]` says which ("uncertain" or "paper").
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from typing import NamedTuple

import casadi as ca
import numpy as np

from domains.airplane import dynamics
from domains.airplane.domain import DEFAULT_UNCERTAIN, AirplaneDomain
from toil.domain import Task
from domains.airplane.schema import AirplaneOracleConfig
from toil.config_schema import built
from toil.types import OracleFailure, Trajectory


class MarginLevel(NamedTuple):
    """One set of bounds `solve` tries: its name in `info["margins"]`, the constraint lower
    bounds (the obstacle clearance among them) and the fraction of u_max the controls keep."""

    name: str  # "uncertain" (as configured) or "paper" (the fallback)
    lbg: np.ndarray
    u_margin: float


class AirplaneOracle:
    domain_type = AirplaneDomain  # ServesDomains: the oracle config is checked against the domain first
    # AnswerNeutralKeys: the feedback weights and the selection variant never reach the NLP, so
    # `reuse_oracle_from` accepts a run that differs (or predates them) only there
    answer_neutral_keys = frozenset({"domain.lqr_q", "domain.lqr_r", "domain.lqr_qf", "domain.uncertain_weight",
                                     "domain.uncertain_fallback"})

    def __init__(self, domain: AirplaneDomain, n_knots: int = 21, substeps: int = 4,
                 obstacle_margin: float = 0.5, goal_fraction: float = 0.5, w_clear: float = 0.1,
                 clear_saturation: float = 5.0, v_ref: float = 15.0,
                 time_bounds: tuple[float, float] = (0.9, 1.6), n_retries: int = 2,
                 retry_bulge: float = 8.0, max_iter: int = 1000, max_cpu_time: float = 10.0,
                 robust_samples: int | None = None, robust_goal_softness: float = 0.1,
                 robust_goal_window: int = 8, robust_max_iter: int = 400, robust_max_dropped: int = 0,
                 robust_u_margin: float = 1.0, uncertain_obstacle_margin: float | None = None,
                 uncertain_u_margin: float = 1.0):
        # every key's type and range: the record AirplaneOracleConfig (domains/airplane/schema.py)
        built(AirplaneOracleConfig, {k: v for k, v in locals().items() if k not in ("self", "domain")}, "oracle")
        if robust_samples is not None:  # setting=partial: refused before any build with more uncertain parameters
            domain.check_partial()
        self.domain = domain
        # what `with_knots` builds a variant from (subclasses add their own options)
        self._options = {"substeps": substeps, "obstacle_margin": obstacle_margin, "goal_fraction": goal_fraction,
                         "w_clear": w_clear, "clear_saturation": clear_saturation, "v_ref": v_ref,
                         "time_bounds": tuple(time_bounds), "n_retries": n_retries, "retry_bulge": retry_bulge,
                         "max_iter": max_iter, "max_cpu_time": max_cpu_time, "robust_samples": robust_samples,
                         "robust_goal_softness": robust_goal_softness, "robust_goal_window": robust_goal_window,
                         "robust_max_iter": robust_max_iter,
                         "robust_max_dropped": robust_max_dropped, "robust_u_margin": robust_u_margin,
                         "uncertain_obstacle_margin": uncertain_obstacle_margin,
                         "uncertain_u_margin": uncertain_u_margin}
        self.n_intervals = int(n_knots) - 1
        self.substeps = int(substeps)
        # more uncertain parameters than the speed (domain.uncertain): a plan is flown by feedback
        # under other wind, gain and drag than its own, so it may keep a wider berth
        wide = uncertain_obstacle_margin is not None and domain.uncertain != DEFAULT_UNCERTAIN
        self.paper_obstacle_margin = float(obstacle_margin)
        self.obstacle_margin = float(uncertain_obstacle_margin if wide else obstacle_margin)
        # and keeps |u| <= this fraction of u_max: authority left for the feedback (a lower gain
        # than the plan's needs a larger control for the same turn)
        self.u_margin = float(uncertain_u_margin) if domain.uncertain != DEFAULT_UNCERTAIN else 1.0
        self.goal_fraction = float(goal_fraction)
        self.w_clear = float(w_clear)
        self.clear_saturation = float(clear_saturation)
        self.v_ref = float(v_ref)
        self.time_bounds = tuple(float(t) for t in time_bounds)
        self.n_retries = int(n_retries)
        self.retry_bulge = float(retry_bulge)
        self.max_iter = int(max_iter)
        self.max_cpu_time = float(max_cpu_time)
        self.robust_goal_softness = float(robust_goal_softness)
        self.robust_goal_window = min(int(robust_goal_window), self.n_intervals)
        self.robust_max_iter = int(robust_max_iter)
        self.robust_max_dropped = int(robust_max_dropped)
        self.robust_u_margin = float(robust_u_margin)
        t0 = time.perf_counter()
        self._build()
        self.build_time_s = time.perf_counter() - t0
        self.n_solves = 0
        self._robust: dict[int, dict] = {}  # M -> the M-sample NLP (Eqn. 3)
        self.robust_build_time_s: float | None = None
        if robust_samples is not None:  # partial setting: build the M-sample NLP before any solve
            self.robust_problem(int(robust_samples))

    # -- KnotBudget: DAgger labels with the remaining knots ---------------------------------
    @property
    def n_knots(self) -> int:
        return self.n_intervals + 1

    def with_knots(self, n_knots: int) -> "AirplaneOracle":
        """The same NLP and options with `n_knots` knots (its own build)."""
        if int(n_knots) == self.n_knots:
            return self
        return type(self)(self.domain, n_knots=int(n_knots), **self._options)

    # -- NLP construction (once) --------------------------------------------------------
    def _sample_block(self, xs, us, T, v, gain, wind=None, drag=None, margin=None):
        """One state trajectory under one parameter sample: shooting constraints and cost terms.
        `wind` (2 symbols, m/s) and `drag` (1/s): the uncertain wind and turn-rate damping of
        params [speed, gain, wind_x, wind_y, drag] (domains/airplane/dynamics.py), when present.
        `margin`: the obstacle clearance (m) in the bounds; None: `obstacle_margin` as configured.

        Returns (g, lbg, ubg, clearance rewards per knot, effort, substep positions).
        """
        d, N, M = self.domain, self.n_intervals, self.substeps
        h = T / N / M

        def f(x, u):
            if wind is None:  # params [speed, gain]: the paper's model
                return ca.vertcat(-v * ca.sin(x[2]), v * ca.cos(x[2]), x[3], gain * u)
            return ca.vertcat(-v * ca.sin(x[2]) + wind[0], v * ca.cos(x[2]) + wind[1], x[3],
                              gain * u - drag * x[3])

        obstacles = d.obstacles
        margin = self.obstacle_margin if margin is None else margin
        g, lbg, ubg = [], [], []
        clear_terms, effort, points = [], 0, []
        for k in range(N):
            x = xs[k]
            for _ in range(M):
                k1 = f(x, us[k])
                k2 = f(x + 0.5 * h * k1, us[k])
                k3 = f(x + 0.5 * h * k2, us[k])
                k4 = f(x + h * k3, us[k])
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                points.append(x[:2])
                for ox, oy, r in obstacles:  # clearance at every substep, not only knots
                    g.append((x[0] - ox) ** 2 + (x[1] - oy) ** 2)
                    lbg.append((r + margin) ** 2)
                    ubg.append(ca.inf)
            g.append(xs[k + 1] - x)  # continuity (multiple shooting)
            lbg += [0.0] * 4
            ubg += [0.0] * 4
            effort += us[k] ** 2 * (T / N)
            if len(obstacles):
                dist = [ca.sqrt((xs[k + 1][0] - ox) ** 2 + (xs[k + 1][1] - oy) ** 2 + 1e-6) - r
                        for ox, oy, r in obstacles]
                softmin = -0.5 * ca.log(sum(ca.exp(-2.0 * di) for di in dist))
                clear_terms.append(self.clear_saturation * ca.tanh(softmin / self.clear_saturation))
        return g, lbg, ubg, clear_terms, effort, points

    def _sample_cost(self, v, effort, clear_terms):
        cost = (self.v_ref / v) ** 3 * effort
        if clear_terms:
            cost -= self.w_clear * sum(clear_terms) / len(clear_terms)
        return cost

    def _ipopt_options(self, max_iter: int | None = None) -> dict:
        return {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": max_iter or self.max_iter, "ipopt.max_cpu_time": self.max_cpu_time,
                "ipopt.tol": 1e-6}

    def _build(self):
        d, N = self.domain, self.n_intervals
        dp = len(d.param_names)  # [speed, gain] or [speed, gain, wind_x, wind_y, drag]
        p = ca.SX.sym("p", dp)
        v, gain = p[0], p[1]
        T = ca.SX.sym("T")
        xs = [ca.SX.sym(f"x{k}", 4) for k in range(N + 1)]
        us = [ca.SX.sym(f"u{k}") for k in range(N)]
        g, lbg, ubg, clear_terms, effort, _ = self._sample_block(xs, us, T, v, gain, *self._wind_drag(p))
        gx, gy = d.goal
        g.append((xs[N][0] - gx) ** 2 + (xs[N][1] - gy) ** 2)
        lbg.append(0.0)
        ubg.append((self.goal_fraction * d.goal_radius) ** 2)
        cost = self._sample_cost(v, effort, clear_terms)
        # stage-ordered variables: T, x0, u0, x1, u1, ..., xN
        w = [T]
        for k in range(N):
            w += [xs[k], us[k]]
        w.append(xs[N])
        nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
        self._solver = ca.nlpsol("airplane", "ipopt", nlp, self._ipopt_options())
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._n_w = 1 + 5 * N + 4
        self._levels = [MarginLevel("uncertain", self._lbg, self.u_margin)]
        if self.obstacle_margin != self.paper_obstacle_margin or self.u_margin != 1.0:
            # the fallback: the same NLP with the paper's bounds (only the bounds differ)
            _, lbg_paper, _, _, _, _ = self._sample_block(xs, us, T, v, gain, *self._wind_drag(p),
                                                          margin=self.paper_obstacle_margin)
            self._levels.append(MarginLevel("paper", np.array(lbg_paper + [0.0]), 1.0))

    @contextmanager
    def _margins(self, lbg, u_margin):
        """Solve within these bounds (the constraint bounds and the control fraction) meanwhile."""
        saved = self._lbg, self.u_margin
        self._lbg, self.u_margin = lbg, u_margin
        try:
            yield
        finally:
            self._lbg, self.u_margin = saved

    @staticmethod
    def _wind_drag(p):
        """(wind, drag) symbols of one sample's params, or (None, None) for [speed, gain]."""
        if p.numel() == 2:
            return None, None
        return p[2:4], p[4]

    def _build_robust(self, n_samples: int) -> dict:
        """Eqn. 3 for `n_samples` parameter samples: shared T and controls, one state
        trajectory per sample, every constraint per sample, the cost averaged.

        Each sample must pass through the goal disk (a smooth soft-min of the squared goal
        distance over the NLP substeps of its last `robust_goal_window` intervals), not end
        there at the shared T:
        samples with different gains weave differently, so they cover different distances
        along the goal axis in the same time and arrive at different times.
        """
        t0 = time.perf_counter()
        d, N, S = self.domain, self.n_intervals, int(n_samples)
        dp = len(d.param_names)
        p = ca.SX.sym("p", dp * S)  # [params_1, ..., params_S], each [speed, gain(, wind_x, wind_y, drag)]
        T = ca.SX.sym("T")
        us = [ca.SX.sym(f"u{k}") for k in range(N)]
        xs = [[ca.SX.sym(f"x{i}_{k}", 4) for k in range(N + 1)] for i in range(S)]
        g, lbg, ubg, cost = [], [], [], 0
        tau = self.robust_goal_softness
        for i in range(S):
            pi = p[dp * i:dp * (i + 1)]
            v = pi[0]
            gi, lbgi, ubgi, clear_terms, effort, points = self._sample_block(xs[i], us, T, v, pi[1],
                                                                             *self._wind_drag(pi))
            g += gi
            lbg += lbgi
            ubg += ubgi
            cost += self._sample_cost(v, effort, clear_terms) / S
            window = points[-self.robust_goal_window * self.substeps:]  # the last intervals only
            a = ca.vertcat(*[ca.sumsqr(q - d.goal) for q in window]) / tau
            a_min = ca.mmin(a)  # shift for a stable log-sum-exp (its derivative cancels)
            g.append(tau * (a_min - ca.log(ca.sum1(ca.exp(a_min - a)))))
            lbg.append(0.0)
            ubg.append((self.goal_fraction * d.goal_radius) ** 2)
        w = [T]  # stage-ordered: T, (x0^1..x0^S, u0), (x1^1..x1^S, u1), ..., xN^1..xN^S
        for k in range(N):
            w += [xs[i][k] for i in range(S)] + [us[k]]
        w += [xs[i][N] for i in range(S)]
        nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
        solver = ca.nlpsol(f"airplane_robust{S}", "ipopt", nlp, self._ipopt_options(self.robust_max_iter))
        build_time = time.perf_counter() - t0
        self.robust_build_time_s = (self.robust_build_time_s or 0.0) + build_time
        return {"solver": solver, "lbg": np.array(lbg), "ubg": np.array(ubg), "n_samples": S,
                "build_time_s": build_time}

    def robust_problem(self, n_samples: int) -> dict:
        """The M-sample NLP, built on first use and reused for every later robust solve."""
        if n_samples not in self._robust:
            self._robust[n_samples] = self._build_robust(n_samples)
        return self._robust[n_samples]

    def _pack(self, T, X, U) -> np.ndarray:
        w = [np.atleast_1d(T)]
        for k in range(self.n_intervals):
            w += [X[k], np.atleast_1d(U[k])]
        w.append(X[-1])
        return np.concatenate(w)

    def _unpack(self, w):
        N = self.n_intervals
        T = float(w[0])
        body = w[1:1 + 5 * N].reshape(N, 5)
        X = np.vstack([body[:, :4], w[1 + 5 * N:][None]])
        return T, X, body[:, 4]

    # -- bounds and initial guesses -----------------------------------------------------
    @staticmethod
    def wind_speed(params) -> float:
        """|wind| (m/s) of a params vector ([speed, gain]: no wind)."""
        params = np.asarray(params, dtype=float)
        return float(np.hypot(params[2], params[3])) if len(params) > 2 else 0.0

    def _time_range(self, x0, v, wind: float = 0.0):
        """Bounds on the free final time; `wind` (m/s, below v) widens them to the slowest and
        fastest ground speeds it allows."""
        d = self.domain
        dist = float(np.linalg.norm(d.goal - x0[:2]))
        heading = math.atan2(-(d.goal[0] - x0[0]), d.goal[1] - x0[1])
        turn = abs((heading - x0[2] + math.pi) % (2 * math.pi) - math.pi)
        lo = max(self.time_bounds[0] * (dist - d.goal_radius) / (v + wind), 1e-2)
        hi = self.time_bounds[1] * dist / (v - wind) + 2.0 * turn / d.thetadot_max + abs(x0[3]) / d.u_max
        return lo, hi

    def _bounds(self, x0, T_range):
        N, d = self.n_intervals, self.domain
        lbx, ubx = [np.array([T_range[0]])], [np.array([T_range[1]])]
        for k in range(N + 1):
            if k == 0:
                lbx.append(np.asarray(x0, float))
                ubx.append(np.asarray(x0, float))
            else:
                lbx.append(np.array([-np.inf, -np.inf, -np.inf, -d.thetadot_max]))
                ubx.append(np.array([np.inf, np.inf, np.inf, d.thetadot_max]))
            if k < N:
                lbx.append(np.array([-self.u_margin * d.u_max]))
                ubx.append(np.array([self.u_margin * d.u_max]))
        return np.concatenate(lbx), np.concatenate(ubx)

    def initial_guess(self, x0, v, T_range, bulge: float = 0.0) -> np.ndarray:
        """A straight line to the goal (optionally bent sideways by `bulge` metres)."""
        N, goal = self.n_intervals, self.domain.goal
        s = np.linspace(0.0, 1.0, N + 1)
        delta = goal - x0[:2]
        normal = np.array([-delta[1], delta[0]]) / max(np.linalg.norm(delta), 1e-9)
        xy = x0[:2] + s[:, None] * delta + bulge * np.sin(np.pi * s)[:, None] * normal
        seg = np.diff(xy, axis=0)
        heading = np.arctan2(-seg[:, 0], seg[:, 1])
        heading = np.concatenate([heading, heading[-1:]])
        heading = x0[2] + (heading - x0[2] + np.pi) % (2 * np.pi) - np.pi  # unwrap near x0
        X = np.column_stack([xy, heading, np.zeros(N + 1)])
        X[0] = x0
        length = float(np.sum(np.linalg.norm(seg, axis=1)))
        T = float(np.clip(1.05 * length / v, *T_range))
        return self._pack(T, X, np.zeros(N))

    # -- solve ----------------------------------------------------------------------------
    def _bulges(self) -> list[float]:
        """Initial-guess bends: straight first, then alternating sides, growing."""
        bulges = [0.0]
        for i in range(self.n_retries):
            bulges.append(self.retry_bulge * (1 + i // 2) * (1 if i % 2 == 0 else -1))
        return bulges

    def _solve_nominal_nlp(self, x0, params, T_range, lbx, ubx, bulge):
        """One IPOPT solve of the single-sample NLP: (attempt record, solution or None)."""
        t0 = time.perf_counter()
        sol = self._solver(x0=self.initial_guess(x0, float(params[0]), T_range, bulge), lbx=lbx, ubx=ubx,
                           lbg=self._lbg, ubg=self._ubg, p=params)
        self.n_solves += 1
        stats = self._solver.stats()
        attempt = {"bulge": bulge, "status": stats["return_status"], "iterations": stats.get("iter_count"),
                   "solve_time_s": time.perf_counter() - t0}
        return attempt, (sol if stats["success"] else None)

    def solve(self, x0, task: Task, rng: np.random.Generator | None = None):
        x0 = np.asarray(x0, dtype=float)
        if task.posterior_samples is not None:
            return self.solve_robust(x0, task)
        params = np.asarray(task.params, dtype=float)
        v = float(params[0])
        T_range = self._time_range(x0, v, self.wind_speed(params))
        attempts, t_start = [], time.perf_counter()
        for level in self._levels:  # one level (as configured) unless uncertain margins apply
            with self._margins(level.lbg, level.u_margin):
                lbx, ubx = self._bounds(x0, T_range)
                for bulge in self._bulges():
                    attempt, sol = self._solve_nominal_nlp(x0, params, T_range, lbx, ubx, bulge)
                    if len(self._levels) > 1:
                        attempt["margins"] = level.name
                    attempts.append(attempt)
                    if sol is None:
                        continue
                    T, X, U = self._unpack(np.asarray(sol["x"]).ravel())
                    U = np.clip(U, -self.domain.u_max, self.domain.u_max)
                    durations = np.full(self.n_intervals, T / self.n_intervals)
                    verdict = self.domain.judge_plan(x0, U[:, None], durations, params)[0]
                    knots = self._knots(x0, U, durations, params)
                    attempt["verdict"] = verdict
                    if verdict != "goal":
                        continue
                    info = {"status": attempt["status"], "cost": float(sol["f"]), "attempts": attempts,
                            "solve_time_s": time.perf_counter() - t_start}
                    if len(self._levels) > 1:
                        info["margins"] = level.name
                    return Trajectory(states=knots, controls=U[:, None], durations=durations,
                                      params=params, condition=np.asarray(task.condition, float), info=info)
        reason = attempts[-1].get("verdict") or attempts[-1]["status"]
        return OracleFailure(reason=f"no verified plan after {len(attempts)} attempts (last: {reason})",
                             info={"attempts": attempts, "solve_time_s": time.perf_counter() - t_start})

    # -- robust solve (Eqn. 3) ------------------------------------------------------------
    def _robust_bounds(self, x0, T_range, n_samples: int):
        d = self.domain
        u_bound = self.robust_u_margin * d.u_max
        free = (np.array([-np.inf, -np.inf, -np.inf, -d.thetadot_max]),
                np.array([np.inf, np.inf, np.inf, d.thetadot_max]))
        lbx, ubx = [np.array([T_range[0]])], [np.array([T_range[1]])]
        for k in range(self.n_intervals + 1):
            lo, hi = (x0, x0) if k == 0 else free  # every sample starts at x0
            lbx += [lo] * n_samples
            ubx += [hi] * n_samples
            if k < self.n_intervals:
                lbx.append(np.array([-u_bound]))
                ubx.append(np.array([u_bound]))
        return np.concatenate(lbx), np.concatenate(ubx)

    def _pack_robust(self, T, sample_states, U) -> np.ndarray:
        """sample_states (S, N+1, 4) and shared U (N,) into the stage-ordered vector."""
        w = [np.atleast_1d(T)]
        for k in range(self.n_intervals):
            w += [sample_states[:, k].ravel(), np.atleast_1d(U[k])]
        w.append(sample_states[:, -1].ravel())
        return np.concatenate(w)

    def _unpack_robust(self, w, n_samples: int):
        N, S = self.n_intervals, n_samples
        body = w[1:1 + (4 * S + 1) * N].reshape(N, 4 * S + 1)
        X = np.concatenate([body[:, :4 * S].reshape(N, S, 4), w[1 + (4 * S + 1) * N:].reshape(1, S, 4)])
        return float(w[0]), X.transpose(1, 0, 2), body[:, 4 * S]

    def _robust_warm_start(self, x0, nominal_sol, samples) -> np.ndarray:
        """The nominal solution's T and controls; each sample's states simulated under them."""
        T, _, U = self._unpack(np.asarray(nominal_sol["x"]).ravel())
        U = np.clip(U, -self.robust_u_margin * self.domain.u_max, self.robust_u_margin * self.domain.u_max)
        durations = np.full(self.n_intervals, T / self.n_intervals)
        # every knot simulated (judge_plan stops where an episode would end, and not at the same
        # knot for every sample)
        states = np.stack([self._knots(x0, U, durations, s) for s in samples])
        if not np.all(np.isfinite(states)):  # the simulation left the numbers: copy x0
            states = np.repeat(np.asarray(x0, float)[None, None], len(samples), 0).repeat(self.n_intervals + 1, 1)
        return self._pack_robust(T, states, U)

    def _verify_on_samples(self, x0, U, durations, samples) -> list:
        """Re-simulate the shared plan under every sample with the fine simulator: (verdict, fine
        path, every knot's state) each."""
        return [(*self.domain.judge_plan(x0, U[:, None], durations, s)[:2], self._knots(x0, U, durations, s))
                for s in samples]

    def _knots(self, x0, U, durations, params) -> np.ndarray:
        """The state at every knot of a plan (judge_plan's knots stop where an episode would end,
        e.g. in the goal; a plan's states keep one per control and one after)."""
        return dynamics.simulate_path(x0, U[:, None], durations, params[0], params[1], self.domain.max_substep,
                                      *self.domain.wind_and_drag(params))[1]

    def sample_subsets(self, samples) -> list[np.ndarray]:
        """Indices of the sample sets a robust solve tries, in order: all M, then (up to
        `robust_max_dropped`) with the most extreme gains dropped, the most sluggish first."""
        order = np.argsort(np.asarray(samples, float)[:, 1], kind="stable")
        M = len(order)
        subsets = [np.arange(M)]
        for k in range(1, min(self.robust_max_dropped, M - 1) + 1):
            for low in range(k, -1, -1):  # drop `low` smallest gains and `k - low` largest
                subsets.append(np.sort(order[low:M - (k - low)]))
        return subsets

    def solve_robust(self, x0, task: Task):
        """Eqn. 3: one control sequence (and knot durations) for all posterior samples.

        Warm-started from the nominal solution (the single-sample NLP at the samples'
        mean parameters). The plan is accepted only if, re-simulated with the fine
        simulator, it reaches the goal without collision under every sample it was
        solved for (all of them, or the subset left by `sample_subsets` once the full
        set has failed from the straight initial guess). The returned states are the plan
        simulated under `task.params`, the parameters the task is simulated with (one
        of the samples in `setting=partial`), so a local controller fit to it tracks
        what the plan really does there; every kept sample's states are in
        `info["sample_states"]`, those samples in `info["posterior_samples"]`.
        """
        x0 = np.asarray(x0, dtype=float)
        all_samples = np.asarray(task.posterior_samples, dtype=float)
        params = np.asarray(task.params, dtype=float)
        nominal = all_samples.mean(axis=0)
        nominal_T = self._time_range(x0, float(nominal[0]), self.wind_speed(nominal))
        lbx_nom, ubx_nom = self._bounds(x0, nominal_T)
        ranges = [self._time_range(x0, float(s[0]), self.wind_speed(s)) for s in all_samples]
        T_range = (max(r[0] for r in ranges), max(r[1] for r in ranges))
        attempts, t_start = [], time.perf_counter()
        u_bound = self.robust_u_margin * self.domain.u_max
        # every sample set from the straight initial guess, then the full set from the bent
        # ones: a bent guess rescued no robust solve from x0 that the straight one could not
        # (development instances, test_seed=1), and a call that fails costs every attempt
        for bulge in self._bulges():
            nominal_attempt, nominal_sol = self._solve_nominal_nlp(x0, nominal, nominal_T, lbx_nom, ubx_nom, bulge)
            nominal_status, nominal_time = nominal_attempt["status"], nominal_attempt["solve_time_s"]
            subsets = self.sample_subsets(all_samples) if bulge == 0.0 else [np.arange(len(all_samples))]
            for keep in subsets:
                samples = all_samples[keep]
                problem = self.robust_problem(len(samples))
                lbx, ubx = self._robust_bounds(x0, T_range, len(samples))
                attempt = {"bulge": bulge, "samples": keep.tolist(), "nominal_status": nominal_status,
                           "nominal_solve_time_s": nominal_time}
                attempts.append(attempt)
                if nominal_sol is None:
                    attempt["status"] = "nominal: " + nominal_status
                    break
                sol = self._robust_nlp(problem, self._robust_warm_start(x0, nominal_sol, samples), lbx, ubx,
                                       samples, attempt)
                if sol is None:
                    continue
                T, _, U = self._unpack_robust(np.asarray(sol["x"]).ravel(), len(samples))
                U = np.clip(U, -u_bound, u_bound)
                durations = np.full(self.n_intervals, T / self.n_intervals)
                checks = self._verify_on_samples(x0, U, durations, samples)
                attempt["sample_verdicts"] = [c[0] for c in checks]
                failed = [i for i, c in enumerate(checks) if c[0] != "goal"]
                if failed:
                    attempt["status"] = (f"shared controls fail on sample {int(keep[failed[0]])} "
                                         f"({checks[failed[0]][0] or 'no goal'}) when re-simulated")
                    continue
                verdict = self.domain.judge_plan(x0, U[:, None], durations, params)[0]
                knots = self._knots(x0, U, durations, params)
                dropped = sorted(set(range(len(all_samples))) - set(keep.tolist()))
                info = {"status": attempt["status"], "cost": float(sol["f"]), "attempts": attempts, "robust": True,
                        "verdict": verdict, "posterior_samples": samples, "dropped_samples": dropped,
                        "sample_states": np.stack([c[2] for c in checks]),
                        "solve_time_s": time.perf_counter() - t_start}
                return Trajectory(states=knots, controls=U[:, None], durations=durations, params=params,
                                  condition=np.asarray(task.condition, float), info=info)
        return OracleFailure(reason=f"no robust plan for {len(all_samples)} samples after {len(attempts)} attempts "
                                    f"(last: {attempts[-1]['status']})",
                             info={"attempts": attempts, "robust": True, "posterior_samples": all_samples,
                                   "solve_time_s": time.perf_counter() - t_start})

    def _robust_nlp(self, problem, warm_start, lbx, ubx, samples, attempt):
        """One IPOPT solve of the M-sample NLP; None (and the reason in `attempt`) if it fails."""
        t0 = time.perf_counter()
        solver = problem["solver"]
        sol = solver(x0=warm_start, lbx=lbx, ubx=ubx, lbg=problem["lbg"], ubg=problem["ubg"], p=samples.ravel())
        self.n_solves += 1
        stats = solver.stats()
        attempt.update(status=stats["return_status"], iterations=stats.get("iter_count"),
                       robust_solve_time_s=time.perf_counter() - t0)
        if not stats["success"]:
            attempt["status"] = "robust solve did not converge: " + stats["return_status"]
            return None
        return sol
