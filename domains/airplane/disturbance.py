"""Run-time disturbances of the airplane (`domain.disturbance`, docs/robustness.md).

What no plan expects, drawn per rollout from the test task's own stream (toil/rollout.py):
- wind: the air moves, so the ground velocity is v (-sin theta, cos theta) + w. w = a steady
  wind of the rollout (each component ~ N(0, (level x wind_std)^2), m/s) plus a gust that
  changes from step to step (AR(1): g_0 ~ N(0, (level x gust_std)^2), g_t = rho g_{t-1} +
  sqrt(1 - rho^2) level x gust_std z_t, rho = gust_correlation), held over each step like the
  control;
- actuator noise: the control that acts is clip(u + e, -u_max, u_max), e ~ N(0,
  (level x actuator_std)^2) per step (units of u): the actuator saturates, so a control the
  domain accepts is never made invalid.
`level` (dimensionless, >= 0) scales all of them; 0 (the default) is off: the paper's setting.

A shock row (ds = 3) is [w_x, w_y, e] (m/s, m/s, units of u): what step t met. The episode starts
at x0 (no initial offset). The draws are standard normals in a fixed order (steady wind 2, gust
H x 2, actuator H), scaled by the level afterwards, so every level shares its random numbers.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np

from domains.airplane import dynamics
from toil.domain import Disturbance, StepResult

SHOCK_COLUMNS = ("wind_x", "wind_y", "actuator")  # m/s, m/s, units of u


@dataclass(frozen=True)
class AirplaneDisturbanceConfig:
    """The `domain.disturbance` keys (units in the module docstring; their ranges: the record
    AirplaneDisturbance in domains/airplane/schema.py, whose defaults these are)."""

    level: float  # scales every magnitude below; 0: off
    wind_std: float  # m/s, steady wind per component, at level 1
    gust_std: float  # m/s, gust per component, at level 1
    gust_correlation: float  # AR(1) coefficient of the gust from one step to the next, in [0, 1)
    actuator_std: float  # units of u (|u| <= u_max), per step, at level 1


class AirplaneDisturbances:
    """The `RunTimeDisturbances` capability of `AirplaneDomain` (toil/domain.py)."""

    shock_dim = len(SHOCK_COLUMNS)
    disturbance: AirplaneDisturbanceConfig

    @property
    def disturbance_level(self) -> float:
        return self.disturbance.level

    def at_disturbance_level(self, level: float):
        other = copy.copy(self)
        other.disturbance = replace(self.disturbance, level=level)
        return other

    def draw_disturbance(self, rng: np.random.Generator, max_steps: int) -> Disturbance:
        cfg, H = self.disturbance, int(max_steps)
        steady = rng.standard_normal(2)
        gust_z = rng.standard_normal((H, 2))
        actuator = rng.standard_normal(H)
        rho = cfg.gust_correlation
        gust = np.empty((H, 2))
        for t in range(H):
            gust[t] = gust_z[t] if t == 0 else rho * gust[t - 1] + math.sqrt(1 - rho * rho) * gust_z[t]
        wind = cfg.level * (cfg.wind_std * steady[None] + cfg.gust_std * gust)
        shocks = np.column_stack([wind, cfg.level * cfg.actuator_std * actuator])
        return Disturbance(start=np.array(self.x0, dtype=float), shocks=shocks)

    def step_disturbed(self, state, control, duration, params, shock) -> StepResult:
        """`step` in the row's wind (added to the task's own steady wind) with its actuator error
        (saturated at u_max); the same judge, its Hermite points with the ground velocity the wind gives."""
        control = np.asarray(control, dtype=float).reshape(-1)
        shock = np.asarray(shock, dtype=float).reshape(-1)
        if (not np.isfinite(duration) or duration <= 0 or not np.all(np.isfinite(control))
                or np.any(np.abs(control) > self.u_max + 1e-9)):
            return StepResult(np.asarray(state, dtype=float), "invalid")
        steady, drag = self.wind_and_drag(params)  # the task's own uncertain wind and drag, if any
        wind = shock[:2] if steady is None else shock[:2] + steady
        u = np.clip(control[0] + shock[2], -self.u_max, self.u_max)
        n_sub = self.n_substeps(duration)
        points = dynamics.integrate(state, u, duration, params[0], params[1], n_sub, wind=wind, drag=drag)[:, 0]
        if not np.all(np.isfinite(points)):
            return StepResult(points[-1], "invalid")
        status, _ = self.judge_points(dense_positions_in_wind(points, params[0], duration / n_sub, wind,
                                                              self.JUDGE_REFINE))
        return StepResult(points[-1], status)


def dense_positions_in_wind(points: np.ndarray, speed: float, h: float, wind, refine: int) -> np.ndarray:
    """`AirplaneDomain.dense_positions` with the ground velocity v (-sin, cos) + wind at both ends
    of each interval (with zero wind: the same numbers, bit for bit)."""
    p, theta = points[:, :2], points[:, 2]
    m = speed * np.column_stack([-np.sin(theta), np.cos(theta)]) + np.asarray(wind, dtype=float)[None]
    h = np.broadcast_to(np.asarray(h, dtype=float), (len(p) - 1,))[:, None, None]
    s = (np.arange(refine) + 1.0) / refine
    h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
    h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
    dense = (h00[None, :, None] * p[:-1, None] + h10[None, :, None] * h * m[:-1, None]
             + h01[None, :, None] * p[1:, None] + h11[None, :, None] * h * m[1:, None])
    return dense.reshape(-1, 2)
