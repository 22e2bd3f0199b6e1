"""The airplane domain (paper section 5.1): reach a goal disk around circular obstacles.

Geometry is configuration; the constructor validates it so a bad layout stops before
any oracle call with a one-line `ConfigError`.

Observable setting: the dynamics parameter is the speed, `v ~ U(speed_range)`, gain fixed.
Partially observable setting: the policy observes the mass `m ~ U(mass_range)`; the hidden
parameter is the control gain (angular acceleration per unit control), speed fixed at
`partial_speed`. A control deflection produces a moment whose effectiveness varies from
airframe to airframe (control-surface efficiency, centre of gravity, air density), and
the moment of inertia grows with the mass, so
    gain | m  ~  LogNormal(median = gain_scale / m, log-std = gain_log_std):
positive, mean proportional to 1/m (the paper's N(1/m, 1) without its negative gains),
and the spread is multiplicative. One shared control sequence then turns a heavier or
lighter airframe through proportionally smaller or larger angles (heading = gain x
integral of u), so a plan that weaves through the obstacles and ends straight on the
goal axis can stay valid for all samples; uncertain speed, by contrast, scales every
sample's path length differently for a shared duration (see docs/airplane.md).

More uncertain parameters (`domain.uncertain`, observable setting only): any subset of
UNCERTAIN_NAMES, each drawn uniformly from its range (speed_range, gain_range, wind_range for
both wind components, drag_range) and observed; the condition is their vector in the order
listed. The default [speed] keeps today's 2-element params [speed, gain]; any other choice
gives every task the 5-element params [speed, gain, wind_x, wind_y, drag], the ones not listed
fixed at their nominal values (speed partial_speed, gain `gain`, no wind, no drag). The wind
(m/s) is added to the ground velocity; drag (1/s) damps the turn rate:
thetadot' = gain * u - drag * thetadot (domains/airplane/dynamics.py).
"""

from __future__ import annotations


import numpy as np

from domains.airplane import dynamics
from domains.airplane.disturbance import AirplaneDisturbanceConfig, AirplaneDisturbances
from domains.airplane.schema import DEFAULT_UNCERTAIN, UNCERTAIN_NAMES, AirplaneConfig, AirplaneDisturbance
from toil.config_schema import built
from toil.domain import StepResult, Task
from toil.errors import ConfigError


class AirplaneDomain(AirplaneDisturbances):
    """Airplane: speed is alpha when observable; the gain is alpha, mass is o, when partial."""

    name = "airplane"
    state_dim = 4
    control_dim = 1
    param_names = ("speed", "gain")
    observed_param_indices = (0,)  # observable setting: the condition is the speed, params[0]
    state_names = ("x", "y", "theta", "thetadot")  # m, m, rad (heading), rad/s
    JUDGE_REFINE = 10  # judged positions per simulator substep (5 ms apart at the 0.05 s bound)

    def __init__(self, **config):
        """The `domain` keys: their types, ranges, defaults and the layout's checks are the record
        AirplaneConfig (domains/airplane/schema.py); a bad one is a one-line ConfigError."""
        c = built(AirplaneConfig, config, "domain")
        self.x0 = np.concatenate([c.start, np.zeros(4 - len(c.start))])
        self.goal = np.asarray(c.goal, dtype=float)
        self.goal_radius = c.goal_radius
        self.obstacles = np.asarray(c.obstacles, dtype=float).reshape(-1, 3)
        self.speed_range = tuple(c.speed_range)
        self.gain = c.gain
        self.u_max = c.u_max
        self.thetadot_max = c.thetadot_max
        self.max_substep = c.max_substep
        self.dt_clip = tuple(c.dt_clip)
        self._lqr = {"Q": np.asarray(c.lqr_q, dtype=float), "R": np.asarray(c.lqr_r, dtype=float),
                     "Qf": np.asarray(c.lqr_qf, dtype=float)}
        # partially observable setting (setting=partial): observe the mass, hidden gain
        self.mass_range = tuple(c.mass_range)
        self.partial_speed = c.partial_speed
        self.gain_scale = c.gain_scale
        self.gain_log_std = c.gain_log_std
        # run-time disturbances (off at level 0): domains/airplane/disturbance.py
        self.disturbance = AirplaneDisturbanceConfig(**(c.disturbance or AirplaneDisturbance()).model_dump())
        # uncertain parameters of the observable setting (module docstring)
        self.uncertain = tuple(c.uncertain)
        self.gain_range = tuple(c.gain_range)
        self.wind_range = tuple(c.wind_range)
        self.drag_range = tuple(c.drag_range)
        self.uncertain_weight = c.uncertain_weight
        self.uncertain_fallback = c.uncertain_fallback
        if self.uncertain != DEFAULT_UNCERTAIN:
            self.param_names = UNCERTAIN_NAMES
            self.observed_param_indices = tuple(UNCERTAIN_NAMES.index(n) for n in self.uncertain)

    # -- tasks and features -------------------------------------------------------------
    def sample_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        if self.uncertain == DEFAULT_UNCERTAIN:  # the paper's draws, unchanged
            speeds = rng.uniform(*self.speed_range, size=n)
            return [Task(params=np.array([v, self.gain]), condition=np.array([v])) for v in speeds]
        ranges = {"speed": self.speed_range, "gain": self.gain_range, "wind_x": self.wind_range,
                  "wind_y": self.wind_range, "drag": self.drag_range}
        params = np.tile([self.partial_speed, self.gain, 0.0, 0.0, 0.0], (n, 1))
        # one task (row) at a time, its parameters in the order listed: the first m tasks are the
        # same whatever n (a larger training set extends a smaller one, so their answers are shared)
        unit = rng.uniform(size=(n, len(self.uncertain)))
        for j, name in enumerate(self.uncertain):
            lo, hi = ranges[name]
            params[:, UNCERTAIN_NAMES.index(name)] = lo + (hi - lo) * unit[:, j]
        idx = list(self.observed_param_indices)
        return [Task(params=p, condition=p[idx].copy()) for p in params]

    def check_partial(self):
        """A ConfigError unless setting=partial can draw this airplane's tasks (the default [speed])."""
        if self.uncertain != DEFAULT_UNCERTAIN:
            raise ConfigError("domain.uncertain", list(self.uncertain),
                              "setting=partial hides the gain with the speed known; it serves only the "
                              "default [speed] (valid: setting=observable with any subset)")

    def sample_observation(self, rng: np.random.Generator) -> np.ndarray:
        """Partial setting: the observed mass m ~ U(mass_range), shape (1,)."""
        self.check_partial()
        return np.array([rng.uniform(*self.mass_range)])

    def sample_posterior(self, observation, n: int, rng: np.random.Generator) -> np.ndarray:
        """n draws of [speed, gain] given o = [m]: speed fixed, gain ~ LogNormal(gain_scale / m)."""
        self.check_partial()
        mass = float(np.asarray(observation, dtype=float).reshape(-1)[0])
        if not mass > 0:
            raise ValueError(f"mass must be positive, got {mass}")
        gains = self.gain_scale / mass * np.exp(self.gain_log_std * rng.standard_normal(n))
        return np.column_stack([np.full(n, self.partial_speed), gains])

    def selection_defaults(self) -> dict:
        """The selection variant (the `SelectionDefaults` capability): the paper's for the default
        [speed]; with more uncertain parameters, each condition column other than the speed weighs
        `uncertain_weight` (the TVLQR feedback on gain, wind and drag covers a wide band of them,
        so the speed and the state pick the plan) and an uncovered state falls back to
        `uncertain_fallback` (least_score would pick the most spread-out plan, whatever its speed)."""
        if self.uncertain == DEFAULT_UNCERTAIN:
            return {}
        weights = [1.0 if name == "speed" else self.uncertain_weight for name in self.uncertain]
        return {"condition_weight": weights, "fallback": self.uncertain_fallback}

    def features(self, states: np.ndarray, condition: np.ndarray) -> np.ndarray:
        states = np.atleast_2d(states)
        cond = np.broadcast_to(np.asarray(condition, dtype=float), (len(states), len(condition)))
        return np.concatenate([states, cond], axis=1)

    def state_difference(self, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
        diff = np.asarray(states, dtype=float) - reference
        diff[..., 2] = (diff[..., 2] + np.pi) % (2 * np.pi) - np.pi
        return diff

    def lqr_weights(self) -> dict:
        return self._lqr

    def hot_path_spec(self):
        """The compiled per-step path's promises (domains/airplane/hot_path.py)."""
        from domains.airplane.hot_path import hot_path_spec

        return hot_path_spec(self)

    def transition_kernel(self):
        """One-step predictions under many parameter rows, compiled (`TransitionKernel`, for
        `detector.identify`; domains/airplane/transition_kernel.py)."""
        from domains.airplane.transition_kernel import predict_states

        return predict_states

    # -- drawing (recordings and plots: the Draws2D capability) ---------------------------
    def world_2d(self) -> dict:
        """Obstacles and the goal as disks, the start as a point, in the plane's metres."""
        world = {}
        if len(self.obstacles):
            world["obstacles"] = {"type": "Points2D", "fixed": {
                "positions": self.obstacles[:, :2], "radii": self.obstacles[:, 2], "colors": [(60, 110, 220)],
                "labels": "obstacle", "show_labels": False}}
        world["goal"] = {"type": "Points2D", "fixed": {"positions": self.goal[None], "radii": self.goal_radius,
                                                       "colors": [(220, 40, 40)], "labels": "goal"}}
        world["start"] = {"type": "Points2D", "fixed": {"positions": self.x0[None, :2], "radii": 0.6,
                                                        "colors": [(235, 235, 235)], "labels": "start"}}
        return world

    def positions_2d(self, states) -> np.ndarray:
        return np.atleast_2d(np.asarray(states, float))[:, :2]

    # -- simulation and judgement -------------------------------------------------------
    def n_substeps(self, duration: float) -> int:
        return dynamics.n_substeps(duration, self.max_substep)

    @staticmethod
    def wind_and_drag(params):
        """(wind (..., 2), drag (...,)) of params (..., 2 or 5); None, None for [speed, gain]."""
        params = np.asarray(params, dtype=float)
        if params.shape[-1] == 2:
            return None, None
        return params[..., 2:4], params[..., 4]

    def step_batch(self, states, controls, durations, params, n_substeps: int) -> np.ndarray:
        params = np.atleast_2d(params)
        wind, drag = self.wind_and_drag(params)
        return dynamics.integrate(states, np.asarray(controls).reshape(len(np.atleast_2d(states)), -1)[:, 0],
                                  durations, params[:, 0], params[:, 1], n_substeps, wind, drag)[-1]

    def clip_control(self, control, duration, nominal_duration):
        u = np.clip(control, -self.u_max, self.u_max)
        dt = float(np.clip(duration, self.dt_clip[0] * nominal_duration, self.dt_clip[1] * nominal_duration))
        return u, dt

    # an environment step's held duration (s), with no plan to clip against: from one short
    # substep to beyond the longest knot a plan's clip gives at the slowest speed of speed_range
    ACTION_DURATION = (0.05, 3.0)

    def action_box(self) -> np.ndarray:
        """(2, 2): [u, dt] of an environment step (the `ActionBox` capability): |u| <= u_max and
        dt in ACTION_DURATION."""
        return np.array([[-self.u_max, self.ACTION_DURATION[0]], [self.u_max, self.ACTION_DURATION[1]]])

    def goal_distance(self, state) -> float:
        """Metres from the airplane's position to the goal's centre (`GoalDistance`)."""
        return float(np.hypot(*(np.asarray(state, dtype=float)[:2] - self.goal)))

    def judge_points(self, points: np.ndarray) -> tuple[str | None, int]:
        """First event along a fine path: ("goal" | "collision" | None, index of that point)."""
        xy = points[:, :2]
        if not np.all(np.isfinite(points)):
            return "invalid", int(np.argmin(np.all(np.isfinite(points), axis=1)))
        inside_goal = np.sum((xy - self.goal) ** 2, axis=1) <= self.goal_radius ** 2
        if len(self.obstacles):
            d2 = np.sum((xy[:, None, :] - self.obstacles[None, :, :2]) ** 2, axis=2)
            inside_obstacle = np.any(d2 < self.obstacles[None, :, 2] ** 2, axis=1)
        else:
            inside_obstacle = np.zeros(len(xy), bool)
        event = inside_goal | inside_obstacle
        if not event.any():
            return None, -1
        i = int(np.argmax(event))
        return ("collision" if inside_obstacle[i] else "goal"), i

    def dense_positions(self, points: np.ndarray, speed: float, h, wind=None) -> np.ndarray:
        """Positions between consecutive simulator points, `JUDGE_REFINE` per interval.

        Cubic Hermite interpolation with the exact velocity (-v sin(theta), v cos(theta)) (plus
        the steady `wind` (2,) m/s, when given) at both ends (error below 1e-6 m at 0.05 s substeps), so a path that grazes an obstacle
        edge between two substep points (0.75 m apart at 15 m/s) is still seen. Each interval
        ends exactly on the next simulator point; `h` is the interval's duration (scalar or
        one per interval). Returns ((len(points) - 1) * JUDGE_REFINE, 2).
        """
        p, theta = points[:, :2], points[:, 2]
        m = speed * np.column_stack([-np.sin(theta), np.cos(theta)])
        if wind is not None:
            m = m + np.asarray(wind, dtype=float)[None]
        h = np.broadcast_to(np.asarray(h, dtype=float), (len(p) - 1,))[:, None, None]
        s = (np.arange(self.JUDGE_REFINE) + 1.0) / self.JUDGE_REFINE
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        dense = (h00[None, :, None] * p[:-1, None] + h10[None, :, None] * h * m[:-1, None]
                 + h01[None, :, None] * p[1:, None] + h11[None, :, None] * h * m[1:, None])
        return dense.reshape(-1, 2)

    def step(self, state, control, duration, params) -> StepResult:
        control = np.asarray(control, dtype=float).reshape(-1)
        if (not np.isfinite(duration) or duration <= 0 or not np.all(np.isfinite(control))
                or np.any(np.abs(control) > self.u_max + 1e-9)):
            return StepResult(np.asarray(state, dtype=float), "invalid")
        n_sub = self.n_substeps(duration)
        wind, drag = self.wind_and_drag(params)
        points = dynamics.integrate(state, control[0], duration, params[0], params[1], n_sub, wind, drag)[:, 0]
        if not np.all(np.isfinite(points)):
            return StepResult(points[-1], "invalid")
        status, _ = self.judge_points(self.dense_positions(points, params[0], duration / n_sub, wind))
        return StepResult(points[-1], status)

    def judge_plan(self, x0, controls, durations, params) -> tuple[str | None, np.ndarray, np.ndarray]:
        """Judge an open-loop plan from its executed controls: (status, fine path, knot states)."""
        controls = np.asarray(controls, dtype=float).reshape(len(durations), -1)
        if np.any(np.abs(controls) > self.u_max + 1e-9) or np.any(np.asarray(durations) <= 0):
            return "invalid", np.atleast_2d(x0), np.atleast_2d(x0)
        wind, drag = self.wind_and_drag(params)
        fine, knots = dynamics.simulate_path(x0, controls, durations, params[0], params[1],
                                             self.max_substep, wind, drag)
        if not np.all(np.isfinite(fine)):
            return "invalid", fine, knots
        n_sub = np.array([self.n_substeps(dt) for dt in durations])
        h = np.repeat(np.asarray(durations, dtype=float) / n_sub, n_sub)  # one per fine interval
        status, i = self.judge_points(np.vstack([fine[:1, :2], self.dense_positions(fine, params[0], h, wind)]))
        if status is not None:  # the episode ends in control k's interval: stop where `step` stops
            ends = np.cumsum(n_sub)
            k = min(int(np.searchsorted(ends, max(i - 1, 0) // self.JUDGE_REFINE, side="right")), len(ends) - 1)
            fine, knots = fine[:ends[k] + 1], knots[:k + 2]
        return status, fine, knots
