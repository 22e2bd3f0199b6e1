"""The planar quadrotor: fly from a hover through circular obstacles into a goal disk.

Built only against the seam in toil/domain.py (docs/new-domain.md walks through it).

Observable setting: alpha = (mass, moment of inertia, horizontal wind), each uniform over its
range; the policy sees all three. Partially observable setting: the policy observes the size
s of the payload the quadrotor carries; its mass is hidden,
    mass | s  =  body_mass + s * density,   density ~ LogNormal(median payload_density, payload_log_std),
(a payload of known volume and unknown contents), with the inertia and the wind fixed at
`partial_inertia` and `partial_wind`. Thrust bounds are part of success: a heavy body has
little thrust to spare above its hover thrust, so a plan made for a light body drops a heavy
one and one made for a heavy body overshoots with a light one.

Success: the path (every simulator substep, and `JUDGE_REFINE` cubic Hermite points between
consecutive substeps, with the exact velocities at both ends) enters the goal disk before it
touches an obstacle, the ground (z < 0) or leaves the world box.
"""

from __future__ import annotations

import math

import numpy as np

from domains.quadrotor import dynamics
from domains.quadrotor.schema import QuadrotorConfig
from toil.config_schema import built
from toil.domain import StepResult, Task
from toil.types import HotPathSpec


class QuadrotorDomain:
    """Planar quadrotor: alpha = (mass, inertia, wind) observable; o = payload size when partial."""

    name = "quadrotor"
    state_dim = 6
    control_dim = 2
    param_names = ("mass", "inertia", "wind")
    observed_param_indices = (0, 1, 2)  # observable setting: the condition is alpha itself
    state_names = ("x", "z", "theta", "xdot", "zdot", "thetadot")
    JUDGE_REFINE = 8  # judged positions per simulator substep

    def __init__(self, **config):
        """The `domain` keys: their types, ranges, defaults and the layout's and thrust's checks
        are the record QuadrotorConfig (domains/quadrotor/schema.py); a bad one is a one-line
        ConfigError."""
        c = built(QuadrotorConfig, config, "domain")
        self.x0 = np.concatenate([c.start, np.zeros(6 - len(c.start))])
        self.goal = np.asarray(c.goal, dtype=float)
        self.goal_radius = c.goal_radius
        self.obstacles = np.asarray(c.obstacles, dtype=float).reshape(-1, 3)
        self.world = tuple(c.world)
        self.mass_range = tuple(c.mass_range)
        self.inertia_range = tuple(c.inertia_range)
        self.wind_range = tuple(c.wind_range)
        self.arm = c.arm
        self.drag = c.drag
        self.gravity = c.gravity
        self.u_max = c.u_max
        self.max_substep = c.max_substep
        self.dt_clip = tuple(c.dt_clip)
        self._lqr = {"Q": np.asarray(c.lqr_q, dtype=float), "R": np.asarray(c.lqr_r, dtype=float),
                     "Qf": np.asarray(c.lqr_qf, dtype=float)}
        # setting=partial: o = payload size, the mass hidden
        self.payload_range = tuple(c.payload_range)
        self.body_mass = c.body_mass
        self.payload_density = c.payload_density
        self.payload_log_std = c.payload_log_std
        self.partial_inertia = c.partial_inertia
        self.partial_wind = c.partial_wind

    # -- tasks and features -------------------------------------------------------------
    def sample_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        params = np.column_stack([rng.uniform(*self.mass_range, size=n), rng.uniform(*self.inertia_range, size=n),
                                  rng.uniform(*self.wind_range, size=n)])
        return [Task(params=p, condition=p.copy()) for p in params]

    def sample_observation(self, rng: np.random.Generator) -> np.ndarray:
        """Partial setting: the payload size s ~ U(payload_range), shape (1,)."""
        return np.array([rng.uniform(*self.payload_range)])

    def sample_posterior(self, observation, n: int, rng: np.random.Generator) -> np.ndarray:
        """n draws of [mass, inertia, wind] given o = [s]: mass = body + s x LogNormal density."""
        size = float(np.asarray(observation, dtype=float).reshape(-1)[0])
        if not (math.isfinite(size) and size >= 0):
            raise ValueError(f"payload size must be a non-negative number, got {size}")
        density = self.payload_density * np.exp(self.payload_log_std * rng.standard_normal(n))
        return np.column_stack([self.body_mass + size * density, np.full(n, self.partial_inertia),
                                np.full(n, self.partial_wind)])

    def nominal_params(self) -> np.ndarray:
        """The middle of the observable ranges (oracle warm starts, tests)."""
        return np.array([np.mean(self.mass_range), np.mean(self.inertia_range), np.mean(self.wind_range)])

    def features(self, states: np.ndarray, condition: np.ndarray) -> np.ndarray:
        states = np.atleast_2d(np.asarray(states, dtype=float))
        cond = np.broadcast_to(np.asarray(condition, dtype=float), (len(states), len(condition)))
        return np.concatenate([states, cond], axis=1)

    def state_difference(self, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
        diff = np.asarray(states, dtype=float) - reference
        diff[..., 2] = (diff[..., 2] + np.pi) % (2 * np.pi) - np.pi
        return diff

    def lqr_weights(self) -> dict:
        return self._lqr

    def hot_path_spec(self) -> HotPathSpec:
        """features = [x, c], theta (column 2) wrapped, thrusts clipped to [0, u_max], dt to dt_clip."""
        return HotPathSpec(wrap_columns=(2,), control_low=(0.0, 0.0), control_high=(self.u_max, self.u_max),
                           duration_clip=self.dt_clip)

    # -- simulation and judgement -------------------------------------------------------
    def n_substeps(self, duration: float) -> int:
        return dynamics.n_substeps(duration, self.max_substep)

    def _integrate(self, states, controls, durations, params, n_sub):
        return dynamics.integrate(states, controls, durations, params, n_sub, self.arm, self.drag, self.gravity)

    def step_batch(self, states, controls, durations, params, n_substeps: int) -> np.ndarray:
        return self._integrate(states, controls, durations, params, n_substeps)[-1]

    def clip_control(self, control, duration, nominal_duration):
        u = np.clip(np.asarray(control, dtype=float), 0.0, self.u_max)
        dt = float(np.clip(duration, self.dt_clip[0] * nominal_duration, self.dt_clip[1] * nominal_duration))
        return u, dt

    # an environment step's held duration (s), with no plan to clip against: from one short
    # substep to beyond the longest knot a plan's clip gives (the oracle's longest plans)
    ACTION_DURATION = (0.005, 0.6)

    def action_box(self) -> np.ndarray:
        """(2, 3): [u_left, u_right, dt] of an environment step (the `ActionBox` capability):
        thrusts in [0, u_max], dt in ACTION_DURATION."""
        return np.array([[0.0, 0.0, self.ACTION_DURATION[0]], [self.u_max, self.u_max, self.ACTION_DURATION[1]]])

    def goal_distance(self, state) -> float:
        """Metres from the body's position (x, z) to the goal's centre (`GoalDistance`)."""
        return float(np.hypot(*(np.asarray(state, dtype=float)[:2] - self.goal)))

    def _control_valid(self, control, duration) -> bool:
        control = np.asarray(control, dtype=float).reshape(-1)
        return bool(len(control) == 2 and np.isfinite(duration) and duration > 0 and np.all(np.isfinite(control))
                    and np.all(control >= -1e-9) and np.all(control <= self.u_max + 1e-9))

    def judge_points(self, xz: np.ndarray) -> tuple[str | None, int]:
        """First event along judged positions (n, 2): ("goal" | "collision" | "out_of_bounds" | None, index)."""
        if not np.all(np.isfinite(xz)):
            return "invalid", int(np.argmin(np.all(np.isfinite(xz), axis=1)))
        in_goal = np.sum((xz - self.goal) ** 2, axis=1) <= self.goal_radius ** 2
        hit = xz[:, 1] < 0.0  # the ground
        if len(self.obstacles):
            d2 = np.sum((xz[:, None, :] - self.obstacles[None, :, :2]) ** 2, axis=2)
            hit = hit | np.any(d2 < self.obstacles[None, :, 2] ** 2, axis=1)
        x_lo, x_hi, z_hi = self.world
        out = (xz[:, 0] < x_lo) | (xz[:, 0] > x_hi) | (xz[:, 1] > z_hi)
        event = in_goal | hit | out
        if not event.any():
            return None, -1
        i = int(np.argmax(event))
        return ("collision" if hit[i] else "out_of_bounds" if out[i] else "goal"), i

    def dense_positions(self, points: np.ndarray, h) -> np.ndarray:
        """Positions between consecutive simulator points, `JUDGE_REFINE` per interval, ending on each.

        Cubic Hermite with the exact velocities (xdot, zdot) at both ends, so a path that grazes
        an obstacle between two substep points is still seen. `h`: each interval's duration.
        """
        p, m = points[:, :2], points[:, 3:5]
        h = np.broadcast_to(np.asarray(h, dtype=float), (len(p) - 1,))[:, None, None]
        s = (np.arange(self.JUDGE_REFINE) + 1.0) / self.JUDGE_REFINE
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        dense = (h00[None, :, None] * p[:-1, None] + h10[None, :, None] * h * m[:-1, None]
                 + h01[None, :, None] * p[1:, None] + h11[None, :, None] * h * m[1:, None])
        return dense.reshape(-1, 2)

    def step(self, state, control, duration, params) -> StepResult:
        if not self._control_valid(control, duration):
            return StepResult(np.asarray(state, dtype=float), "invalid")
        n_sub = self.n_substeps(duration)
        points = self._integrate(state, control, duration, params, n_sub)[:, 0]
        if not np.all(np.isfinite(points)):
            return StepResult(points[-1], "invalid")
        status, _ = self.judge_points(self.dense_positions(points, duration / n_sub))
        return StepResult(points[-1], status)

    def step_many(self, states, controls, durations, params) -> list[StepResult]:
        """`step` on every row; rows with the same substep count are integrated together."""
        states, controls = np.atleast_2d(np.asarray(states, float)), np.atleast_2d(np.asarray(controls, float))
        durations, params = np.asarray(durations, float).reshape(-1), np.atleast_2d(np.asarray(params, float))
        results: list[StepResult | None] = [None] * len(states)
        valid = [b for b in range(len(states)) if self._control_valid(controls[b], durations[b])]
        for b in set(range(len(states))) - set(valid):
            results[b] = StepResult(states[b].copy(), "invalid")
        groups: dict[int, list[int]] = {}
        for b in valid:
            groups.setdefault(self.n_substeps(durations[b]), []).append(b)
        for n_sub, rows in groups.items():
            points = self._integrate(states[rows], controls[rows], durations[rows], params[rows], n_sub)
            for j, b in enumerate(rows):
                path = points[:, j]
                if not np.all(np.isfinite(path)):
                    results[b] = StepResult(path[-1], "invalid")
                    continue
                status, _ = self.judge_points(self.dense_positions(path, durations[b] / n_sub))
                results[b] = StepResult(path[-1], status)
        return results

    def judge_plan(self, x0, controls, durations, params) -> tuple[str | None, np.ndarray, np.ndarray]:
        """An open-loop plan stepped knot by knot: (status, fine path, knot states up to the end)."""
        controls = np.asarray(controls, dtype=float).reshape(len(durations), -1)
        x = np.asarray(x0, dtype=float)
        fine, knots, status = [x[None]], [x], None
        for u, dt in zip(controls, np.asarray(durations, dtype=float)):
            if not self._control_valid(u, dt):
                return "invalid", np.concatenate(fine), np.array(knots)
            n_sub = self.n_substeps(dt)
            points = self._integrate(x, u, dt, params, n_sub)[:, 0]
            fine.append(points[1:])
            x = points[-1]
            knots.append(x)
            if not np.all(np.isfinite(points)):
                status = "invalid"
            else:
                status, _ = self.judge_points(self.dense_positions(points, dt / n_sub))
            if status is not None:
                break
        return status, np.concatenate(fine), np.array(knots)

    # -- drawing (toil's Draws2D capability) ----------------------------------------------
    def world_2d(self) -> dict:
        x_lo, x_hi, z_hi = self.world
        box = [[x_lo, 0.0], [x_hi, 0.0], [x_hi, z_hi], [x_lo, z_hi], [x_lo, 0.0]]
        scene = {"world": {"type": "LineStrips2D", "fixed": {"strips": [box], "colors": [(120, 120, 120)]}},
                 "goal": {"type": "Points2D", "fixed": {"positions": [self.goal.tolist()], "radii": self.goal_radius,
                                                       "colors": [(60, 180, 75)], "labels": ["goal"]}},
                 "start": {"type": "Points2D", "fixed": {"positions": [self.x0[:2].tolist()], "radii": 0.1,
                                                        "colors": [(0, 0, 0)], "labels": ["start"]}}}
        if len(self.obstacles):
            scene["obstacles"] = {"type": "Points2D", "fixed": {"positions": self.obstacles[:, :2].tolist(),
                                                               "radii": self.obstacles[:, 2].tolist(),
                                                               "colors": [(200, 60, 60)]}}
        return scene

    def positions_2d(self, states: np.ndarray) -> np.ndarray:
        return np.atleast_2d(np.asarray(states, dtype=float))[:, :2]
