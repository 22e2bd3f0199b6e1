"""The hand's config records (`domain=manip`, `oracle=cma` / `oracle=manip`): each key's type,
range, default and choices, and the checks a type cannot say (the goal on the table and in the
palm's reach, a fixed COM inside the cylinder), checked on the composed config before the run
directory exists (toil/config_schema.py finds them here from the `_target_`) and again when the
domain is built from Python. The hand's geometry, the judge's tolerances and the disturbance
magnitudes keep their names and defaults in their dataclasses; their records are made from them."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Annotated, Literal, Optional

from pydantic import AfterValidator, Field, create_model, model_validator

from domains.manip.disturbance import LIMITS, HandDisturbanceConfig
from domains.manip.judge import Tolerances as JudgeTolerances
from domains.manip.model import HandGeometry
from domains.manip.plans import FAMILIES
from toil.config_schema import Candidate, Count, Fraction, Positive, PositiveInt, Schema, numbers
from toil.errors import ConfigError


def _record_of(dataclass, name: str, types: dict):
    """A record with `dataclass`'s fields and defaults, each of the type `types` gives."""
    return create_model(name, __base__=Schema, __doc__=dataclass.__doc__,
                        **{f.name: (types[f.name], f.default) for f in fields(dataclass)})


Hand = _record_of(HandGeometry, "Hand", {f.name: Positive for f in fields(HandGeometry)})
Tolerances = _record_of(JudgeTolerances, "Tolerances", {f.name: Positive for f in fields(JudgeTolerances)})
HandDisturbance = _record_of(HandDisturbanceConfig, "HandDisturbance",
                             {name: Annotated[float, Field(ge=0, le=high)] for name, (high, _unit) in LIMITS.items()})


def at_most(high: float, low_open: bool = True):
    return Annotated[float, Field(gt=0, le=high)] if low_open else Annotated[float, Field(ge=0, le=high)]


def _pair(value):
    if not 0 < value[0] <= value[1]:
        raise ValueError("expected [lo, hi] with 0 < lo <= hi")
    return value


Pair = Annotated[numbers(2), AfterValidator(_pair)]


class Selection(Schema):
    """domain.selection: TOIL's selection variant on the hand, chosen on development instances
    (docs/manip.md; a `detector.<key>` given wins over it)."""

    condition_weight: Positive = 5.0  # alpha's 3 standardized columns against the 25 state columns (paper: 1)
    sticky: bool = True
    progress: bool = True
    knot_query: bool = True
    fallback: Literal["least_score", "nearest_knot"] = "nearest_knot"


class ManipConfig(Schema):
    target: str = Field(None, alias="_target_")
    radius: at_most(0.06) = 0.035  # m: the observable setting's cylinder
    length: at_most(0.2) = 0.16
    mass: at_most(5.0) = 0.4  # kg
    goal: numbers(2) = [0.2, 0.0]  # where the cylinder's base centre must end
    radius_range: Pair = [0.03, 0.04]  # setting=partial: o = (r, l) uniform over these
    length_range: Pair = [0.13, 0.17]
    dt_range: Pair = [0.02, 1.0]  # s, a knot's duration
    tolerances: Tolerances = Tolerances()
    hand: Hand = Hand()
    feedback_gain: at_most(2.0, low_open=False) = 0.0
    fixed_com: Optional[numbers(3)] = None  # [cx, cy, cz] inside the cylinder
    n_threads: Annotated[int, Field(ge=1, le=64)] = 2
    posterior_clip: at_most(1.0) = 0.85
    com_clip: at_most(1.0) = 0.95
    selection: Selection = Selection()
    bandwidth_candidates: Optional[list[Candidate]] = None  # what detector.bandwidth=auto tries here
    fingertip_features: bool = False
    hold_s: at_most(10.0, low_open=False) = 1.0  # s
    disturbance: HandDisturbance = HandDisturbance()
    register_start: bool = False

    @model_validator(mode="after")
    def _reach(self):
        if self.radius_range[1] > 0.06 or self.length_range[1] > 0.2:
            raise ConfigError("domain.radius_range / length_range", [self.radius_range, self.length_range],
                              "radius at most 0.06 m and length at most 0.2 m (the hand's reach)")
        x, y = self.goal
        half = self.hand.table_half - 0.1  # keep the hand's reach on the table too
        if abs(x) > half or abs(y) > half:
            raise ConfigError("domain.goal", self.goal, f"is off the table: expected [x, y] with |x|, |y| <= {half:g} m")
        if math.hypot(x, y) <= self.tolerances.goal_tolerance:
            raise ConfigError("domain.goal", self.goal, "is within the goal tolerance of the start already")
        if x > 0.4 or x < -0.2 or abs(y) > 0.25:
            raise ConfigError("domain.goal", self.goal, "outside the palm's reach: x in [-0.2, 0.4], |y| <= 0.25")
        if self.fixed_com is not None:
            inside_com(self.fixed_com, self.radius, self.length)
        return self


def inside_com(com, radius: float, length: float):
    """A COM inside the cylinder (base-centre frame), or a one-line ConfigError."""
    if math.hypot(com[0], com[1]) > radius or not 0.0 <= com[2] <= length:
        raise ConfigError("domain.fixed_com", com, f"is outside the cylinder (radius {radius:g}, length "
                                                   f"{length:g}: need cx^2 + cy^2 <= r^2, 0 <= cz <= l)")
    return com


class ManipOracleConfig(Schema):
    target: str = Field(None, alias="_target_")
    families: Annotated[list[Literal[tuple(FAMILIES)]], Field(min_length=1)] = None  # searched in this order
    stop_at_first_success: bool = None
    popsize: Annotated[int, Field(ge=2)] = None
    max_generations: PositiveInt = None
    min_generations: PositiveInt = None
    give_up_generations: PositiveInt = None
    sigma0: Annotated[float, Field(gt=0, le=1)] = None  # parameters live in [0, 1]
    robust_samples: Count = None
    finger_torque_weight: float = None
    failure_penalty: float = None
    margin_weight: float = None
    com_margin: Annotated[float, Field(ge=0)] = None  # m, below the radius: checked with the domain
    disturbance_draws: Count = None
    disturbance_level: Annotated[float, Field(gt=0, le=100)] = None  # of domain.disturbance's magnitudes
    disturbance_pass: Fraction = None
    disturbance_start: bool = None
    seed: int = None


SCHEMAS = {"domains.manip.domain.ManipDomain": ManipConfig,
           "domains.manip.oracle.ManipCMAOracle": ManipOracleConfig}
