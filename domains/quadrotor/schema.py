"""The quadrotor's config records (`domain=quadrotor`, `oracle=quadrotor`): each key's type, range
and choices, checked before the run directory exists (toil/config_schema.py finds them here from
the `_target_`). What a record cannot express (obstacles against the start, the goal and the
world, the thrust against the heaviest body) the domain checks when it is built."""

from __future__ import annotations

from typing import Annotated, Optional

from pydantic import Field

from toil.config_schema import Count, NonNegative, Positive, PositiveInt, Schema, numbers


class QuadrotorConfig(Schema):
    target: str = Field(alias="_target_")
    start: Annotated[list[float], Field(min_length=2, max_length=6)] = None  # [x, z] or the full 6-state
    goal: numbers(2) = None
    goal_radius: Positive = None
    obstacles: list[numbers(3)] = None  # [x, z, r]
    world: numbers(3) = None  # [x_lo, x_hi, z_hi]
    mass_range: numbers(2) = None
    inertia_range: numbers(2) = None
    wind_range: numbers(2) = None
    arm: Positive = None
    drag: NonNegative = None
    gravity: Positive = None
    u_max: Positive = None
    max_substep: Annotated[float, Field(gt=0, le=0.05)] = None  # s
    dt_clip: numbers(2) = None
    lqr_q: numbers(6, NonNegative) = None
    lqr_r: numbers(3, NonNegative) = None
    lqr_qf: numbers(6, NonNegative) = None
    payload_range: numbers(2) = None
    body_mass: Positive = None
    payload_density: Positive = None
    payload_log_std: Annotated[float, Field(ge=0, le=1)] = None
    partial_inertia: Positive = None
    partial_wind: float = None


class QuadrotorOracleConfig(Schema):
    target: str = Field(alias="_target_")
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
    time_bounds: numbers(2) = None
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
