"""The airplane's config records (`domain=airplane`, `oracle=casadi`, `oracle=casadi_warm`): each
key's type, range, default and choices, and the layout checks a type cannot say (obstacles
against the start and the goal, the wind against the airspeed), checked on the composed config
before the run directory exists (toil/config_schema.py finds them here from the `_target_`) and
again when the domain is built from Python. Units: docs/airplane.md."""

from __future__ import annotations

import math
from typing import Annotated, Literal, Optional

from pydantic import AfterValidator, Field, model_validator

from toil.config_schema import Count, Fraction, NonNegative, Positive, PositiveInt, Schema, numbers
from toil.errors import ConfigError

UNCERTAIN_NAMES = ("speed", "gain", "wind_x", "wind_y", "drag")  # the full params vector's order
DEFAULT_UNCERTAIN = ("speed",)  # params [speed, gain], the paper's setting


def _increasing(low: float, low_open: bool = True):
    """[lo, hi] with low < lo < hi (low <= lo where not low_open)."""
    bound = f"{low:g} {'<' if low_open else '<='} lo < hi" if math.isfinite(low) else "lo < hi"

    def check(value):
        lo, hi = value
        if not ((lo > low if low_open else lo >= low) and lo < hi):
            raise ValueError(f"expected [lo, hi] with {bound} (a non-empty range)")
        return value

    return Annotated[numbers(2), AfterValidator(check)]


def _dt_clip(value):
    if not 0 < value[0] <= 1 <= value[1]:
        raise ValueError("expected [lo, hi] with 0 < lo <= 1 <= hi")
    return value


def _distinct(names):
    for name in names:
        if names.count(name) > 1:
            raise ValueError(f"names {name} twice; expected a non-empty list of distinct names from "
                             f"{', '.join(UNCERTAIN_NAMES)}")
    return names


def _obstacles(rows):
    for i, row in enumerate(rows):
        if row[2] <= 0:
            raise ConfigError(f"domain.obstacles[{i}]", row, "radius must be positive")
    return rows


class AirplaneDisturbance(Schema):
    """domain.disturbance (domains/airplane/disturbance.py): magnitudes at level 1."""

    level: Annotated[float, Field(ge=0, le=1e3)] = 0.0  # scales every magnitude below; 0: off
    wind_std: Annotated[float, Field(ge=0, le=1e3)] = 0.1  # m/s, steady wind per component
    gust_std: Annotated[float, Field(ge=0, le=1e3)] = 0.1  # m/s, gust per component
    gust_correlation: Annotated[float, Field(ge=0, lt=1)] = 0.8  # the gust's AR(1) coefficient
    actuator_std: Annotated[float, Field(ge=0, le=1e3)] = 0.03  # units of u, per step


class AirplaneConfig(Schema):
    target: str = Field(None, alias="_target_")
    start: Annotated[list[float], Field(min_length=2, max_length=4)] = [0.0, 0.0, 0.0, 0.0]  # [x, y(, theta(, thetadot))]
    goal: numbers(2) = [0.0, 100.0]
    goal_radius: Positive = 2.0
    obstacles: Annotated[list[numbers(3)], AfterValidator(_obstacles)] = []  # [x, y, r]
    speed_range: _increasing(0.0) = [5.0, 30.0]
    uncertain: Annotated[list[Literal[UNCERTAIN_NAMES]], Field(min_length=1), AfterValidator(_distinct)] = \
        list(DEFAULT_UNCERTAIN)
    gain_range: _increasing(0.0) = [0.8, 1.2]
    wind_range: _increasing(-math.inf) = [-1.0, 1.0]  # m/s
    drag_range: _increasing(0.0, low_open=False) = [0.0, 0.2]  # 1/s
    uncertain_weight: Positive = 0.1
    uncertain_fallback: Literal["least_score", "nearest_knot"] = "nearest_knot"
    gain: Positive = 1.0
    u_max: Positive = 3.0
    thetadot_max: Positive = 1.5
    max_substep: Annotated[float, Field(gt=0, le=0.05)] = 0.05  # s
    dt_clip: Annotated[numbers(2), AfterValidator(_dt_clip)] = [0.5, 1.5]
    lqr_q: numbers(4) = [1.0, 1.0, 10.0, 1.0]
    lqr_r: numbers(2) = [1.0, 10.0]
    lqr_qf: numbers(4) = [100.0, 100.0, 10.0, 1.0]
    mass_range: _increasing(0.0) = [0.5, 2.0]
    partial_speed: Positive = 15.0
    gain_scale: Positive = 1.0
    gain_log_std: Fraction = 0.25
    disturbance: Optional[AirplaneDisturbance] = None

    @model_validator(mode="after")
    def _layout(self):
        start = (self.start + [0.0, 0.0])[:2]
        for i, (x, y, r) in enumerate(self.obstacles):
            if math.dist(start, (x, y)) <= r:
                raise ConfigError(f"domain.obstacles[{i}]", [x, y, r],
                                  f"covers the start {start}; move it or shrink it")
            if math.dist(self.goal, (x, y)) <= r + self.goal_radius:
                raise ConfigError(f"domain.obstacles[{i}]", [x, y, r],
                                  f"overlaps the goal disk {self.goal} r={self.goal_radius}")
        if math.dist(start, self.goal) <= self.goal_radius:
            raise ConfigError("domain.start", (self.start + [0.0] * 4)[:4], "lies inside the goal disk already")
        if tuple(self.uncertain) != DEFAULT_UNCERTAIN and {"wind_x", "wind_y"} & set(self.uncertain):
            slowest = self.speed_range[0] if "speed" in self.uncertain else self.partial_speed
            strongest = math.hypot(*(2 * [max(abs(w) for w in self.wind_range)]))
            if strongest >= slowest:
                raise ConfigError("domain.wind_range", self.wind_range,
                                  f"the strongest wind ({strongest:.3g} m/s) must be slower than the slowest "
                                  f"airspeed ({slowest:.3g} m/s)")
        return self


class AirplaneOracleConfig(Schema):
    target: str = Field(None, alias="_target_")
    n_knots: Annotated[int, Field(ge=3)] = None
    substeps: PositiveInt = None
    obstacle_margin: NonNegative = None
    uncertain_obstacle_margin: Optional[NonNegative] = None  # null: obstacle_margin
    uncertain_u_margin: Annotated[float, Field(gt=0, le=1)] = None
    goal_fraction: Annotated[float, Field(gt=0, le=1)] = None
    w_clear: NonNegative = None
    clear_saturation: Positive = None
    v_ref: Positive = None
    time_bounds: _increasing(0.0) = None  # multiples of distance / v (plus turning time)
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
