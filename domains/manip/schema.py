"""The hand's config records (`domain=manip`, `oracle=cma` / `oracle=manip`): each key's type,
range and choices, checked before the run directory exists (toil/config_schema.py finds them
here from the `_target_`). What a record cannot express (the goal on the table and in the palm's
reach, a fixed COM inside the cylinder, com_margin against the radius) the domain and its oracle
check when they are built."""

from __future__ import annotations

import math
from typing import Annotated, Literal, Optional, Union

from pydantic import Field

from toil.config_schema import Count, Fraction, Positive, PositiveInt, Schema, numbers

Metres = Positive


def at_most(high: float, low_open: bool = True):
    return Annotated[float, Field(gt=0, le=high)] if low_open else Annotated[float, Field(ge=0, le=high)]


class Tolerances(Schema):
    """domain.tolerances (domains/manip/judge.py Tolerances): success and violations."""

    goal_tolerance: Positive = None  # m
    final_tilt: Positive = None  # deg
    max_tilt: Positive = None  # deg
    rest_speed: Positive = None  # m/s
    max_penetration: Positive = None  # m
    max_table_force: Positive = None  # N
    lift_height: Positive = None  # m


class Hand(Schema):
    """domain.hand (domains/manip/model.py HandGeometry)."""

    prox_len: Positive = None
    dist_len: Positive = None
    finger_radius: Positive = None
    mount_radius: Positive = None
    finger_friction: Positive = None
    table_friction: Positive = None
    kp_slide: Positive = None
    f_slide: Positive = None
    kp_wrist: Positive = None
    f_wrist: Positive = None
    kp_finger: Positive = None
    f_finger: Positive = None
    timestep: Positive = None
    table_half: Positive = None


class Selection(Schema):
    """domain.selection: TOIL's selection variant on the hand (a `detector.<key>` given wins)."""

    condition_weight: Positive = None
    sticky: bool = None
    progress: bool = None
    knot_query: bool = None
    fallback: Literal["least_score", "nearest_knot"] = None


class HandDisturbance(Schema):
    """domain.disturbance (domains/manip/disturbance.py LIMITS)."""

    level: at_most(100.0, low_open=False) = None
    pose_std: at_most(0.05, low_open=False) = None  # m
    yaw_std: at_most(math.pi, low_open=False) = None  # rad
    palm_noise: at_most(0.05, low_open=False) = None  # m
    joint_noise: at_most(0.5, low_open=False) = None  # rad
    friction_log_std: at_most(1.0, low_open=False) = None


class ManipConfig(Schema):
    target: str = Field(alias="_target_")
    radius: at_most(0.06) = None  # m
    length: at_most(0.2) = None
    mass: at_most(5.0) = None  # kg
    goal: numbers(2) = None
    radius_range: numbers(2, Annotated[float, Field(gt=0, le=0.06)]) = None
    length_range: numbers(2, Annotated[float, Field(gt=0, le=0.2)]) = None
    com_clip: at_most(1.0) = None
    posterior_clip: at_most(1.0) = None
    dt_range: numbers(2, Positive) = None
    fixed_com: Optional[numbers(3)] = None  # inside the cylinder: checked when built
    feedback_gain: at_most(2.0, low_open=False) = None
    n_threads: Annotated[int, Field(ge=1, le=64)] = None
    fingertip_features: bool = None
    hold_s: at_most(10.0, low_open=False) = None  # s
    tolerances: Optional[Tolerances] = None
    hand: Optional[Hand] = None
    bandwidth_candidates: Optional[list[Union[Positive, str]]] = None  # numbers, 'median' or 'F*median'
    selection: Optional[Selection] = None
    register_start: bool = None
    disturbance: Optional[HandDisturbance] = None


class ManipOracleConfig(Schema):
    target: str = Field(alias="_target_")
    families: Annotated[list[Literal["push", "lift"]], Field(min_length=1)] = None  # searched in this order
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
    com_margin: Annotated[float, Field(ge=0)] = None  # m, below the radius: checked when built
    disturbance_draws: Count = None
    disturbance_level: Annotated[float, Field(gt=0, le=100)] = None
    disturbance_pass: Fraction = None
    disturbance_start: bool = None
    seed: int = None


SCHEMAS = {"domains.manip.domain.ManipDomain": ManipConfig,
           "domains.manip.oracle.ManipCMAOracle": ManipOracleConfig}
