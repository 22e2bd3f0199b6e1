"""CasADi/IPOPT oracle for the airplane: direct multiple shooting, free final time.

The NLP is built once per domain and re-solved from any state (Algorithm 1 calls it
mid-rollout). Every returned plan is re-simulated with the fine simulator and must
reach the goal without collision; anything else is an `OracleFailure`.

Cost (well-behaved across speeds, see docs/airplane.md):
    (v_ref / v)^3 * sum_k u_k^2 dt  -  w_clear * mean_k sat(softmin_o clearance_ko)
The u^2 term scales like v^3, so it is normalised; the clearance reward is a mean over
knots (not an integral over a free T, which would reward long looping paths) and
saturates, so it cannot pull a path arbitrarily far from the obstacles.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from domains.airplane.domain import AirplaneDomain
from toil.domain import Task
from toil.errors import ConfigError
from toil.types import OracleFailure, Trajectory


class AirplaneOracle:
    def __init__(self, domain: AirplaneDomain, n_knots: int = 21, substeps: int = 4,
                 obstacle_margin: float = 0.5, goal_fraction: float = 0.5, w_clear: float = 0.1,
                 clear_saturation: float = 5.0, v_ref: float = 15.0,
                 time_bounds: tuple[float, float] = (0.9, 1.6), n_retries: int = 2,
                 retry_bulge: float = 8.0, max_iter: int = 1000, max_cpu_time: float = 10.0):
        for key, value, lo in (("n_knots", n_knots, 3), ("substeps", substeps, 1), ("n_retries", n_retries, 0),
                               ("max_iter", max_iter, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ConfigError(f"oracle.{key}", value, f"expected an integer >= {lo}")
        for key, value in (("obstacle_margin", obstacle_margin), ("w_clear", w_clear)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"oracle.{key}", value, "expected a non-negative number")
        for key, value in (("v_ref", v_ref), ("max_cpu_time", max_cpu_time), ("clear_saturation", clear_saturation)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"oracle.{key}", value, "expected a positive number")
        if not (isinstance(goal_fraction, (int, float)) and 0 < goal_fraction <= 1):
            raise ConfigError("oracle.goal_fraction", goal_fraction, "expected a number in (0, 1]")
        if len(time_bounds) != 2 or not 0 < time_bounds[0] < time_bounds[1]:
            raise ConfigError("oracle.time_bounds", list(time_bounds), "expected [lo, hi] with 0 < lo < hi")
        self.domain = domain
        self.n_intervals = int(n_knots) - 1
        self.substeps = int(substeps)
        self.obstacle_margin = float(obstacle_margin)
        self.goal_fraction = float(goal_fraction)
        self.w_clear = float(w_clear)
        self.clear_saturation = float(clear_saturation)
        self.v_ref = float(v_ref)
        self.time_bounds = tuple(float(t) for t in time_bounds)
        self.n_retries = int(n_retries)
        self.retry_bulge = float(retry_bulge)
        self.max_iter = int(max_iter)
        self.max_cpu_time = float(max_cpu_time)
        t0 = time.perf_counter()
        self._build()
        self.build_time_s = time.perf_counter() - t0
        self.n_solves = 0

    # -- NLP construction (once) --------------------------------------------------------
    def _build(self):
        d, N, M = self.domain, self.n_intervals, self.substeps
        p = ca.SX.sym("p", 2)  # speed, gain
        v, gain = p[0], p[1]
        T = ca.SX.sym("T")
        h = T / N / M
        xs = [ca.SX.sym(f"x{k}", 4) for k in range(N + 1)]
        us = [ca.SX.sym(f"u{k}") for k in range(N)]

        def f(x, u):
            return ca.vertcat(-v * ca.sin(x[2]), v * ca.cos(x[2]), x[3], gain * u)

        obstacles = d.obstacles
        g, lbg, ubg = [], [], []
        clear_terms, effort = [], 0
        for k in range(N):
            x = xs[k]
            for _ in range(M):
                k1 = f(x, us[k])
                k2 = f(x + 0.5 * h * k1, us[k])
                k3 = f(x + 0.5 * h * k2, us[k])
                k4 = f(x + h * k3, us[k])
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                for ox, oy, r in obstacles:  # clearance at every substep, not only knots
                    g.append((x[0] - ox) ** 2 + (x[1] - oy) ** 2)
                    lbg.append((r + self.obstacle_margin) ** 2)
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
        gx, gy = d.goal
        g.append((xs[N][0] - gx) ** 2 + (xs[N][1] - gy) ** 2)
        lbg.append(0.0)
        ubg.append((self.goal_fraction * d.goal_radius) ** 2)
        cost = (self.v_ref / v) ** 3 * effort
        if clear_terms:
            cost -= self.w_clear * sum(clear_terms) / len(clear_terms)
        # stage-ordered variables: T, x0, u0, x1, u1, ..., xN
        w = [T]
        for k in range(N):
            w += [xs[k], us[k]]
        w.append(xs[N])
        nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": self.max_iter, "ipopt.max_cpu_time": self.max_cpu_time,
                "ipopt.tol": 1e-6}
        self._solver = ca.nlpsol("airplane", "ipopt", nlp, opts)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._n_w = 1 + 5 * N + 4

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
    def _time_range(self, x0, v):
        d = self.domain
        dist = float(np.linalg.norm(d.goal - x0[:2]))
        heading = math.atan2(-(d.goal[0] - x0[0]), d.goal[1] - x0[1])
        turn = abs((heading - x0[2] + math.pi) % (2 * math.pi) - math.pi)
        lo = max(self.time_bounds[0] * (dist - d.goal_radius) / v, 1e-2)
        hi = self.time_bounds[1] * dist / v + 2.0 * turn / d.thetadot_max + abs(x0[3]) / d.u_max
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
                lbx.append(np.array([-d.u_max]))
                ubx.append(np.array([d.u_max]))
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
    def solve(self, x0, task: Task, rng: np.random.Generator | None = None):
        x0 = np.asarray(x0, dtype=float)
        params = np.asarray(task.params, dtype=float)
        v = float(params[0])
        T_range = self._time_range(x0, v)
        lbx, ubx = self._bounds(x0, T_range)
        bulges = [0.0]
        for i in range(self.n_retries):
            bulges.append(self.retry_bulge * (1 + i // 2) * (1 if i % 2 == 0 else -1))
        attempts, t_start = [], time.perf_counter()
        for bulge in bulges:
            t0 = time.perf_counter()
            sol = self._solver(x0=self.initial_guess(x0, v, T_range, bulge), lbx=lbx, ubx=ubx,
                               lbg=self._lbg, ubg=self._ubg, p=params)
            self.n_solves += 1
            stats = self._solver.stats()
            status = stats["return_status"]
            attempt = {"bulge": bulge, "status": status, "iterations": stats.get("iter_count"),
                       "solve_time_s": time.perf_counter() - t0}
            attempts.append(attempt)
            if not stats["success"]:
                continue
            T, X, U = self._unpack(np.asarray(sol["x"]).ravel())
            U = np.clip(U, -self.domain.u_max, self.domain.u_max)
            durations = np.full(self.n_intervals, T / self.n_intervals)
            verdict, _, knots = self.domain.judge_plan(x0, U[:, None], durations, params)
            attempt["verdict"] = verdict
            if verdict != "goal":
                continue
            info = {"status": status, "cost": float(sol["f"]), "attempts": attempts,
                    "solve_time_s": time.perf_counter() - t_start}
            return Trajectory(states=knots, controls=U[:, None], durations=durations,
                              params=params, condition=np.asarray(task.condition, float), info=info)
        reason = attempts[-1].get("verdict") or attempts[-1]["status"]
        return OracleFailure(reason=f"no verified plan after {len(attempts)} attempts (last: {reason})",
                             info={"attempts": attempts, "solve_time_s": time.perf_counter() - t_start})
