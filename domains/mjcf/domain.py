"""`domain=mjcf`: any MuJoCo model with hinge and slide joints, one task file (conf/task/*.yaml).

Built only against the seam in toil/domain.py; docs/mjcf.md walks a user through a task file.
params = [alpha (the task's `params`, each a named model field), the goal's varying target
coordinates]; observable setting: the policy sees all of them. Partial (`task.partial`): it
sees the goal's coordinates and the `observed` params with Gaussian noise; the posterior of an
observed param is its uniform range times the noise likelihood (a normal around the reading,
truncated to the range), of a hidden one its prior.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from domains.mjcf.model import Simulator
from domains.mjcf.task import TASK_DIR, parse_task
from toil.domain import StepResult, Task
from toil.errors import ConfigError
from toil.types import HotPathSpec, Trajectory


class MjcfDomain:
    """One task file's model, goal, failures, uncertain fields and distribution."""

    name = "mjcf"

    def __init__(self, task=None, task_dir=None, feedback_eps: float = 1e-6):
        if task is None:
            raise ConfigError("task", None, "domain=mjcf needs a task (task=<name>, one of conf/task/*.yaml)")
        self.spec = parse_task(task, Path(task_dir) if task_dir else TASK_DIR)
        self.sim = Simulator(self.spec)
        s = self.sim
        self.task_name = self.spec.name
        self.state_dim, self.control_dim = s.dx, s.nu
        self.param_names = s.param_names
        self.observed_param_indices = tuple(range(len(self.param_names)))
        if not self.param_names:
            raise ConfigError("domain.task.params", None, "a task needs at least one uncertain param or a goal range")
        self.x0 = s.x0.copy()
        self.x0.setflags(write=False)
        self.state_names = s.state_names
        self.knot_duration = self.spec.knot_duration
        self.feedback_eps = float(feedback_eps)
        self._ranges = np.array([p.range for p in self.spec.params]).reshape(-1, 2)
        self._partial = self._partial_model()
        self._kinematics = None
        if self.spec.features:
            from domains.mjcf.kinematics import SiteKinematics

            self._kinematics = SiteKinematics(self.spec.model_file, self.spec.features, s)
            # the axes the goal's drawn target lives on (a constant axis would be float noise)
            goal_axes = sorted({a for t in self.spec.terms if t.target == "goal" for a in t.axes})
            self._feature_axes = tuple(goal_axes or (0, 1, 2))
        q, qv = self.spec.lqr_q, self.spec.lqr_qv
        Q = np.array([q] * s.nq + [qv] * s.nv + [q] * s.na)
        self._lqr = {"Q": Q, "R": np.array([self.spec.lqr_r] * s.nu + [1.0]), "Qf": 10.0 * Q}
        self._check_start()

    def _check_start(self):
        status = self.sim.judge(self.sim.work, self._loaded(self.x0, self.nominal_params()))
        if status is not None:
            raise ConfigError("domain.task.initial", self.x0.tolist(), f"the start is already '{status}'")

    def _loaded(self, x, params):
        self.sim.apply(self.sim.work, params)
        self.sim._target = self.sim.goal_target(params)
        self.sim.load(self.sim.data, np.asarray(x, float))
        return self.sim.data

    # -- tasks ----------------------------------------------------------------------------
    def nominal_params(self) -> np.ndarray:
        alpha = self._ranges.mean(axis=1) if len(self._ranges) else np.zeros(0)
        return np.concatenate([alpha, self._goal_center()])

    def _goal_center(self) -> np.ndarray:
        if not self.sim.goal_axes:
            return np.zeros(0)
        return np.asarray(self.spec.goal_center)[list(self.sim.goal_axes)]

    def _draw_goals(self, n, rng) -> np.ndarray:
        spec, axes = self.spec, self.sim.goal_axes
        if not axes:
            return np.zeros((n, 0))
        center = np.asarray(spec.goal_center)
        if spec.goal_annulus is not None:
            lo, hi = spec.goal_annulus
            r = np.sqrt(rng.uniform(lo ** 2, hi ** 2, size=n))  # uniform over the annulus' area
            phi = rng.uniform(-np.pi, np.pi, size=n)
            return np.column_stack([center[0] + r * np.cos(phi), center[1] + r * np.sin(phi)])
        box = np.asarray(spec.goal_box)[list(axes)]
        return center[list(axes)] + rng.uniform(box[:, 0], box[:, 1], size=(n, len(axes)))

    def sample_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        alpha = rng.uniform(self._ranges[:, 0], self._ranges[:, 1], size=(n, len(self._ranges)))
        params = np.hstack([alpha, self._draw_goals(n, rng)])
        return [Task(params=p, condition=p.copy()) for p in params]

    def _partial_model(self):
        spec = self.spec
        if spec.partial is None:
            return None
        names = [p.name for p in spec.params]
        observed = dict(spec.partial.observed)
        prior = dict(spec.partial.prior)
        hidden_prior = np.array([prior.get(n, p.range) for n, p in zip(names, spec.params)]).reshape(-1, 2)
        obs_idx = [names.index(n) for n in observed]
        return {"obs_idx": obs_idx, "noise": np.array([observed[names[i]] for i in obs_idx]), "prior": hidden_prior}

    def sample_observation(self, rng: np.random.Generator) -> np.ndarray:
        """o = [observed params + N(0, noise), goal coordinates], the true alpha drawn from the prior."""
        if self._partial is None:
            raise ConfigError("setting", "partial", f"task {self.task_name} has no `partial` section")
        P = self._partial
        alpha = rng.uniform(P["prior"][:, 0], P["prior"][:, 1])
        reading = alpha[P["obs_idx"]] + P["noise"] * rng.standard_normal(len(P["obs_idx"]))
        return np.concatenate([reading, self._draw_goals(1, rng)[0]])

    def sample_posterior(self, observation, n: int, rng: np.random.Generator) -> np.ndarray:
        """n draws of params | o: observed ones a normal around the reading truncated to the prior, the rest the prior."""
        P = self._partial
        o = np.asarray(observation, float).reshape(-1)
        n_goal = len(self.sim.goal_axes)
        alpha = rng.uniform(P["prior"][:, 0], P["prior"][:, 1], size=(n, len(P["prior"])))
        for j, i in enumerate(P["obs_idx"]):
            lo, hi = P["prior"][i]
            draws = np.empty(0)
            for _ in range(200):  # rejection: the reading is never far outside the prior
                more = o[j] + P["noise"][j] * rng.standard_normal(4 * n)
                draws = np.concatenate([draws, more[(more >= lo) & (more <= hi)]])
                if len(draws) >= n:
                    break
            else:
                draws = np.concatenate([draws, np.clip(o[j] + P["noise"][j] * rng.standard_normal(n), lo, hi)])
            alpha[:, i] = draws[:n]
        return np.hstack([alpha, np.broadcast_to(o[len(o) - n_goal:], (n, n_goal))])

    # -- features ---------------------------------------------------------------------------
    def features(self, states: np.ndarray, condition: np.ndarray) -> np.ndarray:
        states = np.atleast_2d(np.asarray(states, dtype=float))
        cond = np.broadcast_to(np.asarray(condition, dtype=float), (len(states), len(condition)))
        if self._kinematics is None:
            return np.concatenate([states, cond], axis=1)
        target = self.sim.goal_target(self._condition_params(condition))
        kin = (self._kinematics.positions(states[:, :self.sim.nq]) - target)[:, :, list(self._feature_axes)]
        return np.concatenate([states, kin.reshape(len(states), -1), cond], axis=1)

    def _condition_params(self, condition):
        """Params with the goal coordinates a condition carries (last, in either setting)."""
        p = self.nominal_params()
        n_goal = len(self.sim.goal_axes)
        if n_goal:
            p[self.sim.n_alpha:] = np.asarray(condition, float).reshape(-1)[-n_goal:]
        return p

    def state_difference(self, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
        diff = np.asarray(states, dtype=float) - reference
        for c in self.sim.wrap_columns:
            diff[..., c] = (diff[..., c] + np.pi) % (2 * np.pi) - np.pi
        return diff

    def lqr_weights(self) -> dict:
        return self._lqr

    def hot_path_spec(self) -> HotPathSpec | None:
        """features = [x, c] unless the task asks for kinematic features (then None: not here)."""
        if self._kinematics is not None:
            return None
        return HotPathSpec(wrap_columns=self.sim.wrap_columns, control_low=tuple(self.sim.ctrl_low),
                           control_high=tuple(self.sim.ctrl_high), duration_clip=self.spec.dt_clip)

    def feature_row_kernel(self):
        """The standardized feature row in numpy (kinematic features only; else None: HotPath serves)."""
        if self._kinematics is None:
            return None
        features = self.features

        def row(state, condition, mean, scale):
            return (features(state[None], condition)[0] - mean) / scale

        return row

    # -- simulation -------------------------------------------------------------------------
    def n_substeps(self, duration: float) -> int:
        return self.sim.n_substeps(duration)

    def clip_control(self, control, duration, nominal_duration):
        u = np.clip(np.asarray(control, dtype=float), self.sim.ctrl_low, self.sim.ctrl_high)
        lo, hi = self.spec.dt_clip
        return u, float(np.clip(duration, lo * nominal_duration, hi * nominal_duration))

    def _valid(self, control, duration) -> bool:
        u = np.asarray(control, dtype=float).reshape(-1)
        return bool(len(u) == self.control_dim and np.isfinite(duration) and 0 < duration <= 10.0
                    and np.all(np.isfinite(u)) and np.all(u >= self.sim.ctrl_low - 1e-9)
                    and np.all(u <= self.sim.ctrl_high + 1e-9))

    def step(self, state, control, duration, params) -> StepResult:
        if not self._valid(control, duration):
            return StepResult(np.asarray(state, dtype=float).copy(), "invalid")
        x, status = self.sim.knot(np.asarray(state, float), control, float(duration), params)
        return StepResult(x, status)

    def step_many(self, states, controls, durations, params) -> list[StepResult]:
        """`step` on every row (one MjData, row after row: each equals `step` by construction)."""
        return [self.step(x, u, dt, p) for x, u, dt, p in zip(states, controls, durations, params)]

    def step_batch(self, states, controls, durations, params, n_substeps: int) -> np.ndarray:
        states, controls = np.atleast_2d(np.asarray(states, float)), np.atleast_2d(np.asarray(controls, float))
        durations = np.asarray(durations, float).reshape(-1)
        params = np.broadcast_to(np.asarray(params, float), (len(states), len(self.param_names)))
        out = np.empty_like(states)
        for dt in np.unique(durations):  # one batched rollout per duration
            rows = np.flatnonzero(durations == dt)
            out[rows] = self.sim.knots_batch(states[rows], controls[rows], float(dt), params[rows], n_substeps)
        return out

    def judge_plan(self, x0, controls, durations, params) -> tuple[str | None, np.ndarray, np.ndarray]:
        """An open-loop plan knot by knot: (status, fine path (every mj_step), knot states to the end)."""
        controls = np.asarray(controls, dtype=float).reshape(len(durations), -1)
        x = np.asarray(x0, dtype=float)
        fine, knots, status = [x], [x], None
        for u, dt in zip(controls, np.asarray(durations, dtype=float)):
            if not self._valid(u, dt):
                return "invalid", np.array(fine), np.array(knots)
            path = []
            x, status = self.sim.knot(x, u, float(dt), params, record=path)
            fine.extend(path[1:])
            fine.append(x)
            knots.append(x)
            if status is not None:
                break
        return status, np.array(fine), np.array(knots)

    def knot_states(self, x0, controls, durations, params) -> np.ndarray:
        """The plan simulated to its end with no judging (a robust plan's per-sample states)."""
        xs = [np.asarray(x0, float)]
        for u, dt in zip(controls, durations):
            xs.append(self.sim.knot(xs[-1], u, float(dt), params, judge=False)[0])
        return np.array(xs)

    # -- feedback (toil's FeedbackLaw capability) ----------------------------------------------
    def knot_linearization(self, x, u, dt, params, feedback_params=()):
        """A (dx, dx), B (dx, du), P (dx, len(feedback_params)) of one knot map (`linearize_knots`)."""
        A, B, P = self.linearize_knots(np.asarray(x, float)[None], np.asarray(u, float)[None], dt, params,
                                       feedback_params)
        return A[0], B[0], P[0]

    def linearize_knots(self, X, U, dt, params, feedback_params=()):
        """A (N, dx, dx), B (N, dx, du), P (N, dx, nf) of the knot maps at (X[k], U[k]): central
        differences of the whole knot map (every substep of the model's own integrator), all
        knots and directions in one batched `mujoco.rollout` (the oracle's iLQR and the feedback
        law use this same linearization)."""
        sim = self.sim
        X, U = np.atleast_2d(np.asarray(X, float)), np.atleast_2d(np.asarray(U, float))
        N, dx, du, fb = len(X), sim.dx, sim.nu, list(feedback_params)
        nz = dx + du + len(fb)
        params = np.asarray(params, float)
        nominal = np.hstack([X, U, np.broadcast_to(params[fb], (N, len(fb)))])  # (N, nz)
        h = self.feedback_eps ** 0.5 * np.maximum(1.0, np.abs(nominal))
        rows = np.repeat(nominal[:, None, :], 2 * nz, axis=1)  # (N, 2 nz, nz)
        idx = np.arange(nz)
        rows[:, idx, idx] += h
        rows[:, nz + idx, idx] -= h
        rows = rows.reshape(-1, nz)
        P_rows = np.repeat(params[None], len(rows), axis=0)
        P_rows[:, fb] = rows[:, dx + du:]
        out = sim.knots_batch(rows[:, :dx], rows[:, dx:dx + du], dt, P_rows).reshape(N, 2 * nz, dx)
        J = (out[:, :nz] - out[:, nz:]).transpose(0, 2, 1) / (2 * h[:, None, :])  # (N, dx, nz)
        return J[:, :, :dx], J[:, :, dx:dx + du], J[:, :, dx + du:]

    def goal_residual_jacobian(self, x, params):
        """(r, dr/dx, dr/dp_goal, weights) of the goal's state terms at x."""
        import mujoco

        sim = self.sim
        data = self._loaded(x, params)
        mujoco.mj_fwdPosition(sim.work, data)
        r, J, w = sim.residual_jacobian(sim.work, data, np.asarray(x, float), sim.goal_target(params))
        Jg = np.zeros((len(r), len(sim.goal_axes)))
        row = 0
        for term, *_ in sim._terms:
            if term.kind == "ctrl":
                continue
            n = 1 if term.kind in ("joint_pos", "joint_vel") else len(term.axes)
            if term.target == "goal":
                for a_i, axis in enumerate(term.axes):
                    if axis in sim.goal_axes:
                        Jg[row + a_i, sim.goal_axes.index(axis)] = -1.0
            row += n
        return r, J, Jg, w

    def feedback_gains(self, trajectory: Trajectory, feedback_params: tuple[int, ...] = ()) -> np.ndarray:
        """TVLQR on the knot maps' linearization (`knot_linearization`), the fed-back params carried
        as constant states. The cost is the state deviation (Q, Qf) plus `lqr.goal` x the goal
        residual's linearization, so a fed-back goal coordinate moves the plan's aim with it."""
        fb = tuple(feedback_params)
        dx, du, nf = self.state_dim, self.control_dim, len(fb)
        params = np.asarray(trajectory.params, float)
        goal_cols = [j for j, i in enumerate(fb) if i >= self.sim.n_alpha]
        goal_of = {j: fb[j] - self.sim.n_alpha for j in goal_cols}
        w = self._lqr
        R = np.diag(w["R"][:du])
        N = trajectory.horizon

        def cost(k, weight):
            Qz = np.zeros((dx + nf, dx + nf))
            Qz[:dx, :dx] = np.diag(w["Qf"] if k == N else w["Q"])
            if self.spec.lqr_goal > 0:
                r, J, Jg, wr = self.goal_residual_jacobian(trajectory.states[k], params)
                M = np.zeros((len(r), dx + nf))
                M[:, :dx] = J
                for j, g in goal_of.items():
                    M[:, dx + j] = Jg[:, g]
                Qz += weight * self.spec.lqr_goal * M.T @ (wr[:, None] * M)
            return Qz

        P = cost(N, 1.0)
        K_all = np.zeros((N, du + 1, dx + nf))
        for k in reversed(range(N)):
            A, B, Pp = self.knot_linearization(trajectory.states[k], trajectory.controls[k],
                                               float(trajectory.durations[k]), params, fb)
            Az = np.eye(dx + nf)
            Az[:dx, :dx], Az[:dx, dx:] = A, Pp
            Bz = np.zeros((dx + nf, du))
            Bz[:dx] = B
            S = R + Bz.T @ P @ Bz
            K = np.linalg.solve(S, Bz.T @ P @ Az)
            P = cost(k, self.spec.running_weight) + Az.T @ P @ (Az - Bz @ K)
            P = 0.5 * (P + P.T)
            K_all[k, :du] = K  # the duration's row stays 0: knots keep their duration
        return K_all

    # -- drawing (toil's Draws3D capability) ----------------------------------------------------
    @property
    def scene_3d_trace(self) -> str:
        from domains.mjcf.drawing import TRACE

        return TRACE

    def scene_3d(self, states: np.ndarray, params: np.ndarray) -> dict:
        from domains.mjcf.drawing import scene_3d

        return scene_3d(self.sim, np.atleast_2d(np.asarray(states, float)), np.asarray(params, float))

    def world_3d(self) -> dict:
        from domains.mjcf.drawing import world_3d

        return world_3d(self.sim, self.nominal_params())
