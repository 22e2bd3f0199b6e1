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
from collections.abc import Sequence

import numpy as np

from domains.quadrotor import dynamics
from toil.domain import StepResult, Task
from toil.errors import ConfigError, check_number
from toil.types import HotPathSpec


def _vector(key: str, value, lengths: Sequence[int]) -> np.ndarray:
    want = " or ".join(map(str, lengths))
    try:
        arr = np.asarray(list(value), dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(key, value, f"expected a list of {want} numbers")
    if arr.ndim != 1 or len(arr) not in lengths or not np.all(np.isfinite(arr)):
        raise ConfigError(key, value, f"expected a list of {want} finite numbers")
    return arr


def _positive(key: str, value) -> float:
    return check_number(key, value, 0.0, low_open=True, parse=True)


def _non_negative(key: str, value) -> float:
    return check_number(key, value, 0.0, parse=True)


def _range(key: str, value, positive: bool = True) -> tuple[float, float]:
    lo, hi = _vector(key, value, (2,))
    if positive and not 0 < lo <= hi:
        raise ConfigError(key, value, "expected [lo, hi] with 0 < lo <= hi")
    if not lo <= hi:
        raise ConfigError(key, value, "expected [lo, hi] with lo <= hi")
    return float(lo), float(hi)


class QuadrotorDomain:
    """Planar quadrotor: alpha = (mass, inertia, wind) observable; o = payload size when partial."""

    name = "quadrotor"
    state_dim = 6
    control_dim = 2
    param_names = ("mass", "inertia", "wind")
    observed_param_indices = (0, 1, 2)  # observable setting: the condition is alpha itself
    state_names = ("x", "z", "theta", "xdot", "zdot", "thetadot")
    JUDGE_REFINE = 8  # judged positions per simulator substep

    def __init__(self, start=(0.0, 1.0), goal=(8.0, 2.5), goal_radius=0.5, obstacles=(),
                 world=(-1.0, 10.0, 5.0), mass_range=(0.5, 1.5), inertia_range=(0.01, 0.04),
                 wind_range=(-3.0, 3.0), arm=0.2, drag=0.3, gravity=9.81, u_max=12.0,
                 max_substep=0.02, dt_clip=(0.5, 1.5), lqr_q=(10.0, 10.0, 1.0, 1.0, 1.0, 0.1),
                 lqr_r=(0.1, 0.1, 10.0), lqr_qf=(100.0, 100.0, 10.0, 10.0, 10.0, 1.0),
                 payload_range=(0.0, 1.0), body_mass=0.5, payload_density=1.0, payload_log_std=0.02,
                 partial_inertia=0.02, partial_wind=0.0):
        start = _vector("domain.start", start, (2, 6))
        self.x0 = np.concatenate([start, np.zeros(6 - len(start))])
        self.goal = _vector("domain.goal", goal, (2,))
        self.goal_radius = _positive("domain.goal_radius", goal_radius)
        self.obstacles = self._validate_obstacles(obstacles)
        x_lo, x_hi, z_hi = _vector("domain.world", world, (3,))
        if not (x_lo < x_hi and z_hi > 0):
            raise ConfigError("domain.world", list(world), "expected [x_lo, x_hi, z_hi] with x_lo < x_hi and z_hi > 0")
        self.world = (float(x_lo), float(x_hi), float(z_hi))
        self.mass_range = _range("domain.mass_range", mass_range)
        self.inertia_range = _range("domain.inertia_range", inertia_range)
        self.wind_range = _range("domain.wind_range", wind_range, positive=False)
        self.arm = _positive("domain.arm", arm)
        self.drag = _non_negative("domain.drag", drag)
        self.gravity = _positive("domain.gravity", gravity)
        self.u_max = _positive("domain.u_max", u_max)
        self.max_substep = _positive("domain.max_substep", max_substep)
        if self.max_substep > 0.05:
            raise ConfigError("domain.max_substep", max_substep, "must be at most 0.05 s")
        lo, hi = _vector("domain.dt_clip", dt_clip, (2,))
        if not 0 < lo <= 1 <= hi:
            raise ConfigError("domain.dt_clip", list(dt_clip), "expected [lo, hi] with 0 < lo <= 1 <= hi")
        self.dt_clip = (float(lo), float(hi))
        self._lqr = {"Q": self._weights("domain.lqr_q", lqr_q, 6), "R": self._weights("domain.lqr_r", lqr_r, 3),
                     "Qf": self._weights("domain.lqr_qf", lqr_qf, 6)}
        # setting=partial: o = payload size, the mass hidden
        self.payload_range = _range("domain.payload_range", payload_range, positive=False)
        if self.payload_range[0] < 0:
            raise ConfigError("domain.payload_range", list(payload_range), "expected [lo, hi] with 0 <= lo <= hi")
        self.body_mass = _positive("domain.body_mass", body_mass)
        self.payload_density = _positive("domain.payload_density", payload_density)
        self.payload_log_std = _non_negative("domain.payload_log_std", payload_log_std)
        if self.payload_log_std > 1:
            raise ConfigError("domain.payload_log_std", payload_log_std, "expected a number in [0, 1]")
        self.partial_inertia = _positive("domain.partial_inertia", partial_inertia)
        self.partial_wind = float(_vector("domain.partial_wind", [partial_wind], (1,))[0])
        self._check_geometry()
        self._check_thrust()

    # -- validation -------------------------------------------------------------------
    @staticmethod
    def _weights(key, value, n) -> np.ndarray:
        arr = _vector(key, value, (n,))
        if np.any(arr < 0):
            raise ConfigError(key, list(value), f"expected {n} non-negative numbers")
        return arr

    @staticmethod
    def _validate_obstacles(obstacles) -> np.ndarray:
        try:
            rows = [list(o) for o in obstacles]
        except TypeError:
            raise ConfigError("domain.obstacles", obstacles, "expected a list of [x, z, r]")
        if any(len(r) != 3 for r in rows):
            raise ConfigError("domain.obstacles", obstacles, "each obstacle must be [x, z, r]")
        try:
            arr = np.asarray(rows, dtype=float).reshape(-1, 3)
        except (TypeError, ValueError):
            raise ConfigError("domain.obstacles", obstacles, "each obstacle must be 3 numbers [x, z, r]")
        for i, row in enumerate(arr.tolist()):
            if not np.all(np.isfinite(row)) or row[2] <= 0:
                raise ConfigError(f"domain.obstacles[{i}]", row, "expected finite [x, z, r] with r > 0")
        return arr

    def _inside_world(self, xz, margin: float = 0.0) -> bool:
        x_lo, x_hi, z_hi = self.world
        return bool(x_lo + margin <= xz[0] <= x_hi - margin and margin <= xz[1] <= z_hi - margin)

    def _check_geometry(self):
        start = self.x0[:2]
        for i, (x, z, r) in enumerate(self.obstacles.tolist()):
            centre = np.array([x, z])
            if np.linalg.norm(start - centre) <= r:
                raise ConfigError(f"domain.obstacles[{i}]", [x, z, r], f"covers the start {start.tolist()}")
            if np.linalg.norm(self.goal - centre) <= r + self.goal_radius:
                raise ConfigError(f"domain.obstacles[{i}]", [x, z, r],
                                  f"overlaps the goal disk {self.goal.tolist()} r={self.goal_radius}")
        if not self._inside_world(start) or start[1] <= 0:
            raise ConfigError("domain.start", self.x0[:2].tolist(), f"must lie inside the world {list(self.world)} above z = 0")
        if not self._inside_world(self.goal, self.goal_radius):
            raise ConfigError("domain.goal", self.goal.tolist(),
                              f"the goal disk (r={self.goal_radius}) must lie inside the world {list(self.world)}")
        if np.linalg.norm(start - self.goal) <= self.goal_radius:
            raise ConfigError("domain.start", self.x0[:2].tolist(), "lies inside the goal disk already")

    def heaviest_mass(self) -> float:
        """The largest mass either setting draws (the partial one at +3 log-std)."""
        partial = self.body_mass + self.payload_range[1] * self.payload_density * math.exp(3 * self.payload_log_std)
        return max(self.mass_range[1], partial)

    def _check_thrust(self):
        need = dynamics.hover_thrust(self.heaviest_mass(), self.gravity)
        if self.u_max < 1.2 * need:  # a body that can barely hover cannot climb over anything
            raise ConfigError("domain.u_max", self.u_max,
                              f"must be at least 1.2 x the heaviest body's hover thrust per rotor ({1.2 * need:.3g} N; "
                              f"mass {self.heaviest_mass():.3g} kg)")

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
