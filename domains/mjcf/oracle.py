"""The generic oracle of `domain=mjcf`: CEM over batched `mujoco.rollout` seeding iLQR on
`mjd_transitionFD` derivatives. It needs nothing but the model and the task file.

Decision variables: one control per knot, u_k = mid + half tanh(v_k) (the actuators' box
without constraints). Cost, averaged over the models planned for (one: the task's alpha; M:
its posterior samples, Eqn. 3, one shared control sequence):
    sum_k running x g(x_k) + terminal x g(x_N) + ctrl weight x |u_k|^2 + limit penalties,
g the goal's weighted squared residuals (mujoco_mpc style), the limit penalty quadratic
beyond `limit_margin` inside each failure limit. CEM (`cem_samples` sequences,
`cem_iterations`) finds a basin, iLQR (Gauss-Newton, Levenberg-Marquardt regularized, line
search) refines it. Every plan is re-simulated with the domain's judge (under every sample for
a robust plan) and must reach the goal region; it is cut at the knot where it does. A failed
attempt restarts from a fresh CEM population (`n_restarts`).
"""

from __future__ import annotations

import time

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from domains.mjcf.domain import MjcfDomain
from toil.domain import Task
from toil.errors import ConfigError, check_number
from toil.types import OracleFailure, Trajectory


def _int(key, value, lo):
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ConfigError(f"oracle.{key}", value, f"expected an integer >= {lo}")
    return value


class MjcfOracle:
    domain_type = MjcfDomain  # toil.domain.ServesDomains
    answer_neutral_keys = frozenset()

    def __init__(self, domain: MjcfDomain, n_knots: int | None = None, cem_samples: int = 48, cem_elites: int = 8,
                 cem_iterations: int = 4, cem_std: float = 0.6, ilqr_iterations: int = 30, ilqr_tolerance: float = 1e-4,
                 n_restarts: int = 3, mu_init: float = 1e-3, saturation_weight: float = 1e-4):
        if not isinstance(domain, MjcfDomain):
            raise ConfigError("oracle", type(self).__name__, f"serves domain=mjcf only, got a {type(domain).__name__}")
        self.domain = domain
        self.n_knots = _int("n_knots", domain.spec.horizon + 1 if n_knots is None else n_knots, 2)
        self.cem_samples = _int("cem_samples", cem_samples, 2)
        self.cem_elites = _int("cem_elites", cem_elites, 1)
        if self.cem_elites > self.cem_samples:
            raise ConfigError("oracle.cem_elites", cem_elites, f"at most cem_samples ({cem_samples})")
        self.cem_iterations = _int("cem_iterations", cem_iterations, 0)
        self.cem_std = check_number("oracle.cem_std", cem_std, 0.0, low_open=True, parse=True)
        self.ilqr_iterations = _int("ilqr_iterations", ilqr_iterations, 0)
        self.ilqr_tolerance = check_number("oracle.ilqr_tolerance", ilqr_tolerance, 0.0, parse=True)
        self.n_restarts = _int("n_restarts", n_restarts, 0)
        self.mu_init = check_number("oracle.mu_init", mu_init, 0.0, low_open=True, parse=True)
        self.saturation_weight = check_number("oracle.saturation_weight", saturation_weight, 0.0, parse=True)
        self._options = dict(cem_samples=cem_samples, cem_elites=cem_elites, cem_iterations=cem_iterations,
                             cem_std=cem_std, ilqr_iterations=ilqr_iterations, ilqr_tolerance=ilqr_tolerance,
                             n_restarts=n_restarts, mu_init=mu_init, saturation_weight=saturation_weight)
        sim = domain.sim
        self._mid = 0.5 * (sim.ctrl_high + sim.ctrl_low)
        self._half = 0.5 * (sim.ctrl_high - sim.ctrl_low)
        self.build_time_s = 0.0  # nothing is built ahead of a solve (toil.domain.ReportsBuildTime)
        self.robust_build_time_s = None
        self._rollout_data = mujoco.MjData(sim.model)

    def with_knots(self, n_knots: int) -> "MjcfOracle":
        return MjcfOracle(self.domain, n_knots=n_knots, **self._options)

    # -- cost -------------------------------------------------------------------------------
    def _u(self, V):
        return self._mid + self._half * np.tanh(V)

    def _state_cost(self, X, params, weight, derivatives=False):
        """weight x g(x) + limit penalty at one state; with derivatives (c, c_x, c_xx)."""
        d = self.domain
        r, J, _, w = d.goal_residual_jacobian(X, params)
        c = weight * float(np.sum(w * r * r))
        spec, sim = d.spec, d.sim
        gx = 2 * weight * J.T @ (w * r) if derivatives else None
        gxx = 2 * weight * J.T @ (w[:, None] * J) if derivatives else None
        for col, lo, hi in sim._limits:
            m = spec.limit_margin * (hi - lo)
            for excess, sign in ((X[col] - (hi - m), 1.0), ((lo + m) - X[col], -1.0)):
                if excess > 0:
                    c += spec.limit_weight * excess ** 2
                    if derivatives:
                        gx[col] += 2 * spec.limit_weight * excess * sign
                        gxx[col, col] += 2 * spec.limit_weight
        return (c, gx, gxx) if derivatives else c

    def _control_cost(self, V, derivatives=False):
        cw = self.domain.sim.ctrl_weight()
        u = self._u(V) - self._mid
        s = self._half * (1 - np.tanh(V) ** 2)
        c = cw * float(np.sum((u / self._half) ** 2)) + self.saturation_weight * float(np.sum(V ** 2))
        if not derivatives:
            return c
        lv = 2 * cw * (u / self._half ** 2) * s + 2 * self.saturation_weight * V
        lvv = np.diag(2 * cw * (s / self._half) ** 2 + 2 * self.saturation_weight)
        return c, lv, lvv

    def _total_cost(self, Xs, V, models):
        """Mean over models of the trajectory cost; Xs (M, N+1, dx)."""
        spec = self.domain.spec
        total = 0.0
        for X, p in zip(Xs, models):
            total += sum(self._state_cost(x, p, spec.running_weight) for x in X[:-1])
            total += self._state_cost(X[-1], p, spec.terminal_weight)
        return total / len(models) + sum(self._control_cost(v) for v in V)

    # -- simulation ---------------------------------------------------------------------------
    def _simulate(self, x0, V, models, dt):
        U = self._u(V)
        Xs = np.empty((len(models), len(V) + 1, self.domain.state_dim))
        Xs[:, 0] = x0
        for k in range(len(V)):
            Xs[:, k + 1] = self.domain.sim.knots_batch(Xs[:, k], np.repeat(U[k][None], len(models), axis=0), dt, models)
        return Xs

    def _cem(self, x0, models, N, dt, rng, mean=None):
        """A control sequence in v-space from CEM over batched `mujoco.rollout` (S samples x M models)."""
        d, sim = self.domain, self.domain.sim
        n = sim.n_substeps(dt)
        S, M = self.cem_samples, len(models)
        mean = np.zeros((N, sim.nu)) if mean is None else mean
        std = np.full((N, sim.nu), self.cem_std * 2.0)
        mjmodels = []
        for p in models:
            m = mujoco.MjModel.from_xml_path(str(d.spec.model_file))
            sim.apply(m, p)
            m.opt.timestep = dt / n
            mjmodels.append(m)
        data = self._rollout_data
        mujoco.mj_resetData(mjmodels[0], data)
        data.qpos[:], data.qvel[:] = x0[:sim.nq], x0[sim.nq:sim.nq + sim.nv]
        if sim.na:
            data.act[:] = x0[sim.nq + sim.nv:]
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state0 = np.zeros(mujoco.mj_stateSize(mjmodels[0], spec))
        mujoco.mj_getState(mjmodels[0], data, state0, spec)
        best, best_cost = mean, np.inf
        for it in range(self.cem_iterations):
            V = mean + std * rng.standard_normal((S, N, sim.nu))
            V[0] = mean  # keep the incumbent
            U = np.repeat(self._u(V), n, axis=1)  # (S, N n, nu): held over each knot's substeps
            rows_models = [mjmodels[j] for _ in range(S) for j in range(M)]
            controls = np.repeat(U, M, axis=0)
            states, _ = mj_rollout.rollout(rows_models, data, np.repeat(state0[None], S * M, axis=0), controls)
            knots = states[:, n - 1::n, 1:1 + sim.dx]  # (S M, N, dx) after each knot
            cost = np.zeros(S)
            for s in range(S):
                for j in range(M):
                    X = np.vstack([x0[None], knots[s * M + j]])
                    if not np.all(np.isfinite(X)):
                        cost[s] = np.inf
                        break
                    p = models[j]
                    cost[s] += (sum(self._state_cost(x, p, d.spec.running_weight) for x in X[:-1])
                                + self._state_cost(X[-1], p, d.spec.terminal_weight)) / M
                cost[s] += sum(self._control_cost(v) for v in V[s])
            order = np.argsort(cost)
            elite = V[order[:self.cem_elites]]
            if cost[order[0]] < best_cost:
                best, best_cost = V[order[0]].copy(), cost[order[0]]
            mean, std = elite.mean(axis=0), 0.7 * elite.std(axis=0) + 0.3 * std * 0.5
        return best

    # -- iLQR ---------------------------------------------------------------------------------
    def _ilqr(self, x0, V, models, dt):
        d, spec = self.domain, self.domain.spec
        dx, du, M, N = d.state_dim, d.control_dim, len(models), len(V)
        Xs = self._simulate(x0, V, models, dt)
        cost = self._total_cost(Xs, V, models)
        mu = self.mu_init
        iters = 0
        for iters in range(1, self.ilqr_iterations + 1):
            U = self._u(V)
            s = self._half * (1 - np.tanh(V) ** 2)
            A = np.zeros((N, M * dx, M * dx))
            B = np.zeros((N, M * dx, du))
            lx = np.zeros((N + 1, M * dx))
            lxx = np.zeros((N + 1, M * dx, M * dx))
            for j, p in enumerate(models):
                sl = slice(j * dx, (j + 1) * dx)
                Aj, Bj, _ = d.linearize_knots(Xs[j, :N], U, dt, p)
                A[:, sl, sl], B[:, sl] = Aj, Bj * s[:, None, :]
                for k in range(N):
                    _, gx, gxx = self._state_cost(Xs[j, k], p, spec.running_weight, derivatives=True)
                    lx[k, sl], lxx[k, sl, sl] = gx / M, gxx / M
                _, gx, gxx = self._state_cost(Xs[j, N], p, spec.terminal_weight, derivatives=True)
                lx[N, sl], lxx[N, sl, sl] = gx / M, gxx / M
            improved = False
            for _ in range(8):  # raise the regularization until the backward pass and a line search succeed
                gains = self._backward(A, B, lx, lxx, V, mu)
                if gains is None:
                    mu = max(mu * 10, 1e-6)
                    continue
                k_ff, K_fb = gains
                for alpha in (1.0, 0.5, 0.25, 0.1, 0.03):
                    Vn, Xn = self._forward(x0, Xs, V, k_ff, K_fb, alpha, models, dt)
                    if Xn is None:
                        continue
                    cn = self._total_cost(Xn, Vn, models)
                    if cn < cost:
                        improved = True
                        break
                if improved:
                    break
                mu = max(mu * 10, 1e-6)
            if not improved:
                break
            rel = (cost - cn) / max(abs(cost), 1e-12)
            V, Xs, cost = Vn, Xn, cn
            mu = max(mu / 3, 1e-8)
            if rel < self.ilqr_tolerance:
                break
        return V, Xs, cost, iters

    def _backward(self, A, B, lx, lxx, V, mu):
        N = len(V)
        k_ff, K_fb = np.zeros_like(V), np.zeros((N, V.shape[1], A.shape[1]))
        Vx, Vxx = lx[N], lxx[N]
        for k in reversed(range(N)):
            _, lv, lvv = self._control_cost(V[k], derivatives=True)
            Qx = lx[k] + A[k].T @ Vx
            Qu = lv + B[k].T @ Vx
            Qxx = lxx[k] + A[k].T @ Vxx @ A[k]
            Quu = lvv + B[k].T @ Vxx @ B[k] + mu * np.eye(len(lv))
            Qux = B[k].T @ Vxx @ A[k]
            try:
                L = np.linalg.cholesky(Quu)
            except np.linalg.LinAlgError:
                return None
            kk = -np.linalg.solve(L.T, np.linalg.solve(L, Qu))
            KK = -np.linalg.solve(L.T, np.linalg.solve(L, Qux))
            k_ff[k], K_fb[k] = kk, KK
            Vx = Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk
            Vxx = Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK
            Vxx = 0.5 * (Vxx + Vxx.T)
        return k_ff, K_fb

    def _forward(self, x0, Xs, V, k_ff, K_fb, alpha, models, dt):
        d = self.domain
        M, N = len(models), len(V)
        Vn = np.zeros_like(V)
        Xn = np.zeros_like(Xs)
        Xn[:, 0] = x0
        for k in range(N):
            dz = np.concatenate([d.state_difference(Xn[j, k][None], Xs[j, k])[0] for j in range(M)])
            Vn[k] = V[k] + alpha * k_ff[k] + K_fb[k] @ dz
            Xn[:, k + 1] = d.sim.knots_batch(Xn[:, k], np.repeat(self._u(Vn[k])[None], M, axis=0), dt, models)
            if not np.all(np.isfinite(Xn[:, k + 1])):
                return Vn, None
        return Vn, Xn

    # -- solve --------------------------------------------------------------------------------
    def solve(self, x0, task: Task, rng=None) -> Trajectory | OracleFailure:
        t0 = time.perf_counter()
        d = self.domain
        rng = np.random.default_rng(0) if rng is None else rng
        x0 = np.asarray(x0, float)
        robust = task.posterior_samples is not None
        models = np.atleast_2d(task.posterior_samples) if robust else np.asarray(task.params, float)[None]
        N, dt = self.n_knots - 1, d.knot_duration
        attempts, V = [], None
        for attempt in range(self.n_restarts + 1):
            seed = self._cem(x0, models, N, dt, rng, mean=None if attempt == 0 or V is None else None)
            V, _, cost, iters = self._ilqr(x0, seed, models, dt)
            U = self._u(V)
            durations = np.full(N, dt)
            ends, statuses, judged = [], [], []
            for p in models:
                status, _, knots = d.judge_plan(x0, U, durations, p)
                statuses.append(status)
                ends.append(len(knots) - 1)
                judged.append(knots)
            attempts.append({"cost": float(cost), "ilqr_iterations": int(iters), "statuses": statuses})
            if all(s == "goal" for s in statuses):
                n = max(ends)
                U, durations = U[:n], durations[:n]
                # the plain plan's knots are the judged episode's (its last where the goal is entered);
                # a robust plan's run to its end under the instance's alpha, as every sample's do
                states = judged[0] if not robust else d.knot_states(x0, U, durations, task.params)
                info = {"solve_time_s": time.perf_counter() - t0, "attempts": attempts, "cost": float(cost)}
                if robust:
                    info["sample_states"] = np.stack([d.knot_states(x0, U, durations, p) for p in models])
                    info["posterior_samples"] = models
                return Trajectory(states=states, controls=U, durations=durations, params=np.asarray(task.params, float),
                                  condition=np.asarray(task.condition, float), info=info)
        return OracleFailure(reason=f"no plan reached the goal{' under every sample' if robust else ''} after "
                                    f"{len(attempts)} attempts (last: {attempts[-1]['statuses']})",
                             info={"attempts": attempts, "solve_time_s": time.perf_counter() - t0, "robust": robust})
