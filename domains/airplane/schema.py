"""The airplane's config records (`domain=airplane`, `oracle=casadi`, `oracle=casadi_warm`): each
key's type, range and choices, checked before the run directory exists (toil/config_schema.py
finds them here from the `_target_`). What a record cannot express (obstacles against the start
and the goal, the wind against the airspeed) the domain checks when it is built."""

from __future__ import annotations

from typing import Annotated, Literal, Optional

from pydantic import Field

from toil.config_schema import Count, Fraction, NonNegative, Positive, PositiveInt, Schema, numbers

UNCERTAIN_NAMES = ("speed", "gain", "wind_x", "wind_y", "drag")  # domain.py's params order


class AirplaneDisturbance(Schema):
    """domain.disturbance (domains/airplane/disturbance.py)."""

    level: Annotated[float, Field(ge=0, le=1e3)] = None
    wind_std: Annotated[float, Field(ge=0, le=1e3)] = None
    gust_std: Annotated[float, Field(ge=0, le=1e3)] = None
    gust_correlation: Annotated[float, Field(ge=0, lt=1)] = None  # an AR(1) coefficient
    actuator_std: Annotated[float, Field(ge=0, le=1e3)] = None


class AirplaneConfig(Schema):
    target: str = Field(alias="_target_")
    start: Annotated[list[float], Field(min_length=2, max_length=4)] = None  # [x, y(, theta(, thetadot))]
    goal: numbers(2) = None
    goal_radius: Positive = None
    obstacles: list[numbers(3)] = None  # [x, y, r]
    speed_range: numbers(2) = None
    uncertain: Annotated[list[Literal[UNCERTAIN_NAMES]], Field(min_length=1)] = None
    gain_range: numbers(2) = None
    wind_range: numbers(2) = None
    drag_range: numbers(2) = None
    uncertain_weight: Positive = None
    uncertain_fallback: Literal["least_score", "nearest_knot"] = None
    gain: Positive = None
    u_max: Positive = None
    thetadot_max: Positive = None
    max_substep: Annotated[float, Field(gt=0, le=0.05)] = None  # s
    dt_clip: numbers(2) = None
    lqr_q: numbers(4) = None
    lqr_r: numbers(2) = None
    lqr_qf: numbers(4) = None
    mass_range: numbers(2) = None
    partial_speed: Positive = None
    gain_scale: Positive = None
    gain_log_std: Fraction = None
    disturbance: Optional[AirplaneDisturbance] = None


class AirplaneOracleConfig(Schema):
    target: str = Field(alias="_target_")
    n_knots: Annotated[int, Field(ge=3)] = None
    substeps: PositiveInt = None
    obstacle_margin: NonNegative = None
    uncertain_obstacle_margin: Optional[NonNegative] = None  # null: obstacle_margin
    uncertain_u_margin: Annotated[float, Field(gt=0, le=1)] = None
    goal_fraction: Annotated[float, Field(gt=0, le=1)] = None
    w_clear: NonNegative = None
    clear_saturation: Positive = None
    v_ref: Positive = None
    time_bounds: numbers(2) = None
    n_retries: Count = None
    retry_bulge: float = None
    max_iter: PositiveInt = None
    max_cpu_time: Positive = None
    robust_samples: Optional[PositiveInt] = None
    robust_goal_softness: Positive = None
    robust_goal_window: PositiveInt = None
    robust_max_iter: PositiveInt = None
    robust_max_dropped: Count = None
    robust_u_margin: Annotated[float, Field(gt=0, le=1)] = None


class WarmStartOracleConfig(AirplaneOracleConfig):
    mu_init: Positive = None
    bound_push: Positive = None
    remember: bool = None
    max_stored: PositiveInt = None


SCHEMAS = {"domains.airplane.domain.AirplaneDomain": AirplaneConfig,
           "domains.airplane.oracle.AirplaneOracle": AirplaneOracleConfig,
           "domains.airplane.fast_oracle.WarmStartAirplaneOracle": WarmStartOracleConfig}
