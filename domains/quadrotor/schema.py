"""The quadrotor's config records (`domain=quadrotor`, `oracle=quadrotor`): each key's type,
range, default and choices, and the checks a type cannot say (obstacles against the start, the
goal and the world, the thrust against the heaviest body), checked on the composed config before
the run directory exists (toil/config_schema.py finds them here from the `_target_`) and again
when the domain is built from Python."""

from __future__ import annotations

import math
from typing import Annotated, Optional

from pydantic import AfterValidator, Field, model_validator

from domains.quadrotor.dynamics import hover_thrust
from toil.config_schema import Count, NonNegative, Positive, PositiveInt, Schema, numbers
from toil.errors import ConfigError


def _ordered(positive: bool):
    def check(value):
        lo, hi = value
        if positive and not 0 < lo <= hi:
            raise ValueError("expected [lo, hi] with 0 < lo <= hi")
        if not lo <= hi:
            raise ValueError("expected [lo, hi] with lo <= hi")
        return value

    return Annotated[numbers(2), AfterValidator(check)]


def _check(condition, message: str):
    def check(value):
        if not condition(value):
            raise ValueError(message)
        return value

    return AfterValidator(check)


def _obstacles(rows):
    for i, row in enumerate(rows):
        if row[2] <= 0:
            raise ConfigError(f"domain.obstacles[{i}]", row, "expected finite [x, z, r] with r > 0")
    return rows


class QuadrotorConfig(Schema):
    target: str = Field(None, alias="_target_")
    start: Annotated[list[float], Field(min_length=2, max_length=6),
                     _check(lambda v: len(v) in (2, 6), "expected [x, z] or the full 6-state")] = [0.0, 1.0]
    goal: numbers(2) = [8.0, 2.5]
    goal_radius: Positive = 0.5
    obstacles: Annotated[list[numbers(3)], AfterValidator(_obstacles)] = []  # [x, z, r]
    world: Annotated[numbers(3), _check(lambda w: w[0] < w[1] and w[2] > 0, "expected [x_lo, x_hi, z_hi] with "
                                        "x_lo < x_hi and z_hi > 0")] = [-1.0, 10.0, 5.0]
    mass_range: _ordered(True) = [0.5, 1.5]  # kg
    inertia_range: _ordered(True) = [0.01, 0.04]  # kg m^2
    wind_range: _ordered(False) = [-3.0, 3.0]  # m/s
    arm: Positive = 0.2  # m
    drag: NonNegative = 0.3  # N s/m
    gravity: Positive = 9.81
    u_max: Positive = 12.0  # N per rotor
    max_substep: Annotated[float, Field(gt=0, le=0.05)] = 0.02  # s
    dt_clip: Annotated[numbers(2), _check(lambda v: 0 < v[0] <= 1 <= v[1], "expected [lo, hi] with "
                                          "0 < lo <= 1 <= hi")] = [0.5, 1.5]
    lqr_q: numbers(6, NonNegative) = [10.0, 10.0, 1.0, 1.0, 1.0, 0.1]
    lqr_r: numbers(3, NonNegative) = [0.1, 0.1, 10.0]  # [u_left, u_right, dt]
    lqr_qf: numbers(6, NonNegative) = [100.0, 100.0, 10.0, 10.0, 10.0, 1.0]
    payload_range: Annotated[_ordered(False), _check(lambda v: v[0] >= 0, "expected [lo, hi] with "
                                                     "0 <= lo <= hi")] = [0.0, 1.0]  # litres
    body_mass: Positive = 0.5  # kg
    payload_density: Positive = 1.0  # kg/l, median
    payload_log_std: Annotated[float, Field(ge=0, le=1)] = 0.02
    partial_inertia: Positive = 0.02
    partial_wind: float = 0.0

    def heaviest_mass(self) -> float:
        """The largest mass either setting draws (the partial one at +3 log-std)."""
        partial = self.body_mass + self.payload_range[1] * self.payload_density * math.exp(3 * self.payload_log_std)
        return max(self.mass_range[1], partial)

    @model_validator(mode="after")
    def _layout_and_thrust(self):
        start, goal = self.start[:2], self.goal
        x_lo, x_hi, z_hi = self.world

        def inside(xz, margin=0.0):
            return x_lo + margin <= xz[0] <= x_hi - margin and margin <= xz[1] <= z_hi - margin

        for i, (x, z, r) in enumerate(self.obstacles):
            if math.dist(start, (x, z)) <= r:
                raise ConfigError(f"domain.obstacles[{i}]", [x, z, r], f"covers the start {start}")
            if math.dist(goal, (x, z)) <= r + self.goal_radius:
                raise ConfigError(f"domain.obstacles[{i}]", [x, z, r],
                                  f"overlaps the goal disk {goal} r={self.goal_radius}")
        if not inside(start) or start[1] <= 0:
            raise ConfigError("domain.start", start, f"must lie inside the world {self.world} above z = 0")
        if not inside(goal, self.goal_radius):
            raise ConfigError("domain.goal", goal,
                              f"the goal disk (r={self.goal_radius}) must lie inside the world {self.world}")
        if math.dist(start, goal) <= self.goal_radius:
            raise ConfigError("domain.start", start, "lies inside the goal disk already")
        need = hover_thrust(self.heaviest_mass(), self.gravity)
        if self.u_max < 1.2 * need:  # a body that can barely hover cannot climb over anything
            raise ConfigError("domain.u_max", self.u_max,
                              f"must be at least 1.2 x the heaviest body's hover thrust per rotor ({1.2 * need:.3g} N; "
                              f"mass {self.heaviest_mass():.3g} kg)")
        return self


class QuadrotorOracleConfig(Schema):
    target: str = Field(None, alias="_target_")
    n_knots: Annotated[int, Field(ge=2)] = None
    substeps: PositiveInt = None
    obstacle_margin: NonNegative = None
    ground_margin: NonNegative = None
    goal_fraction: Annotated[float, Field(gt=0, le=1)] = None
    thrust_margin: Annotated[float, Field(ge=0, le=0.45)] = None
    theta_max: Positive = None
    thetadot_max: Positive = None
    w_rate: NonNegative = None
    w_clear: NonNegative = None
    clear_saturation: Positive = None
    cruise_speed: Positive = None
    time_bounds: Annotated[numbers(2), _check(lambda t: 0 < t[0] < t[1], "expected [lo, hi] seconds with "
                                              "0 < lo < hi")] = None
    n_retries: Count = None
    retry_bulge: NonNegative = None
    max_iter: PositiveInt = None
    max_cpu_time: Positive = None
    robust_samples: Optional[PositiveInt] = None
    robust_goal_fraction: Annotated[float, Field(gt=0, le=1)] = None
    robust_mu_init: Positive = None
    robust_max_iter: PositiveInt = None


SCHEMAS = {"domains.quadrotor.domain.QuadrotorDomain": QuadrotorConfig,
           "domains.quadrotor.oracle.QuadrotorOracle": QuadrotorOracleConfig}
