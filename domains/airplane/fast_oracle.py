"""A warm-started IPOPT oracle for the airplane: the fastest online optimizer the project offers.

Each solve starts IPOPT from the nearest stored solution (primal and dual, with
`warm_start_init_point` and a small `mu_init`) instead of a straight line: the notes measured
5-6 ms per solve this way against 15-30 ms cold. The NLP is the base oracle's own (the warm
solver is built from `AirplaneOracle`'s solver function, so the two cannot drift apart), and
every plan is verified by re-simulation exactly as the base oracle verifies it: a warm
attempt that fails, or whose plan fails the check, is followed by the base oracle's cold
attempts. Stored solutions are the ones this oracle found (`remember=True`) or were given to
it with `remember_solution` (for example the training trajectories, for online use).
Robust (multi-sample) problems are passed to the base oracle unchanged.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from domains.airplane.oracle import AirplaneOracle
from domains.airplane.schema import WarmStartOracleConfig
from toil.config_schema import built


class WarmStartAirplaneOracle(AirplaneOracle):
    def __init__(self, domain, mu_init: float = 1e-6, bound_push: float = 1e-6, remember: bool = True,
                 max_stored: int = 10000, **kwargs):
        # every key's type and range: the record WarmStartOracleConfig (domains/airplane/schema.py)
        built(WarmStartOracleConfig, {"mu_init": mu_init, "bound_push": bound_push, "remember": remember,
                                      "max_stored": max_stored, **kwargs}, "oracle")
        super().__init__(domain, **kwargs)
        self._options.update(mu_init=mu_init, bound_push=bound_push, remember=remember, max_stored=max_stored)
        self.mu_init, self.bound_push = float(mu_init), float(bound_push)
        self.remember, self.max_stored = bool(remember), int(max_stored)
        t0 = time.perf_counter()
        opts = {**self._ipopt_options(), "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": self.mu_init,
                "ipopt.warm_start_bound_push": self.bound_push, "ipopt.warm_start_mult_bound_push": self.bound_push,
                "ipopt.warm_start_slack_bound_push": self.bound_push}
        self._warm_solver = ca.nlpsol("airplane_warm", "ipopt", self._solver.oracle(), opts)
        self.build_time_s += time.perf_counter() - t0
        self._stored: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._warm = None  # the stored solution the current solve starts from
        self._last_sol = None
        self.n_warm_solves = 0
        self.n_warm_failures = 0

    # -- the store of solutions ----------------------------------------------------------------
    def remember_solution(self, x0, params, w, lam_x, lam_g):
        if len(self._stored) >= self.max_stored:
            self._stored.pop(0)
        self._stored.append(tuple(np.array(a, dtype=float).ravel() for a in (x0, params, w, lam_x, lam_g)))

    def remember_trajectory(self, trajectory):
        """Store a verified plan (e.g. a training trajectory) by solving its problem once from it."""
        self._warm = None
        T = float(np.sum(trajectory.durations))
        w = self._pack(T, np.asarray(trajectory.states), np.asarray(trajectory.controls)[:, 0])
        x0, params = np.asarray(trajectory.states[0], float), np.asarray(trajectory.params, float)
        T_range = self._time_range(x0, float(params[0]), self.wind_speed(params))
        lbx, ubx = self._bounds(x0, T_range)
        w[0] = np.clip(w[0], *T_range)
        sol = self._solver(x0=w, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg, p=params)
        if self._solver.stats()["success"]:
            self.remember_solution(x0, params, sol["x"], sol["lam_x"], sol["lam_g"])
            return True
        return False

    @property
    def n_stored(self) -> int:
        return len(self._stored)

    def nearest_stored(self, x0, params):
        """The stored solution whose start state and parameters are closest (scaled), or None."""
        if not self._stored:
            return None
        d = self.domain
        length = max(float(np.linalg.norm(d.goal - d.x0[:2])), 1.0)
        X0 = np.array([s[0] for s in self._stored])
        P = np.array([s[1] for s in self._stored])
        # relative differences in speed and gain; wind (m/s) and drag (1/s), which may be 0, on unit scales
        floor = np.r_[1e-9, 1e-9, np.ones(len(params) - 2)]
        dist = (np.linalg.norm(X0[:, :2] - x0[:2], axis=1) / length + np.abs(X0[:, 2] - x0[2]) / np.pi
                + np.abs(X0[:, 3] - x0[3]) / d.thetadot_max
                + np.linalg.norm((P - params) / np.maximum(np.abs(params), floor), axis=1))
        return self._stored[int(np.argmin(dist))]

    # -- solving ----------------------------------------------------------------------------------
    def solve(self, x0, task, rng: np.random.Generator | None = None):
        if getattr(task, "posterior_samples", None) is not None:
            return super().solve(x0, task, rng)
        x0 = np.asarray(x0, dtype=float)
        params = np.asarray(task.params, dtype=float)
        self._warm, self._last_sol = self.nearest_stored(x0, params), None
        try:
            result = super().solve(x0, task, rng)
        finally:
            self._warm = None
        if result and self.remember and self._last_sol is not None:
            sol = self._last_sol
            self.remember_solution(x0, params, sol["x"], sol["lam_x"], sol["lam_g"])
        return result

    def _solve_nominal_nlp(self, x0, params, T_range, lbx, ubx, bulge):
        """The first attempt from the nearest stored solution; the base oracle's cold ones after."""
        if self._warm is None or bulge != 0.0:
            attempt, sol = super()._solve_nominal_nlp(x0, params, T_range, lbx, ubx, bulge)
        else:
            attempt, sol = self._warm_attempt(x0, params, T_range, lbx, ubx)
            if sol is None:
                self.n_warm_failures += 1
                cold, sol = super()._solve_nominal_nlp(x0, params, T_range, lbx, ubx, bulge)
                attempt = {**cold, "warm_status": attempt["status"],
                           "solve_time_s": cold["solve_time_s"] + attempt["solve_time_s"]}
        self._last_sol = sol
        return attempt, sol

    def _warm_attempt(self, x0, params, T_range, lbx, ubx):
        t0 = time.perf_counter()
        _, _, w, lam_x, lam_g = self._warm
        guess = w.copy()
        guess[0] = np.clip(guess[0], *T_range)
        guess[1:1 + len(x0)] = x0  # the start state is fixed by its bounds
        sol = self._warm_solver(x0=guess, lam_x0=lam_x, lam_g0=lam_g, lbx=lbx, ubx=ubx, lbg=self._lbg,
                                ubg=self._ubg, p=params)
        self.n_solves += 1
        self.n_warm_solves += 1
        stats = self._warm_solver.stats()
        attempt = {"bulge": 0.0, "warm": True, "status": stats["return_status"],
                   "iterations": stats.get("iter_count"), "solve_time_s": time.perf_counter() - t0}
        return attempt, (sol if stats["success"] else None)
