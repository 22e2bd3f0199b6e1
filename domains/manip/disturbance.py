"""Run-time disturbances of the hand and cylinder (`domain.disturbance`, docs/robustness.md).

What no plan expects, drawn per rollout from the test task's own stream (toil/rollout.py):
- initial pose offset of the cylinder: its base centre starts at (dx, dy), each ~ N(0,
  (level x pose_std)^2) m, turned about its axis by yaw ~ N(0, (level x yaw_std)^2) rad (with
  an off-axis centre of mass the yaw moves the COM in the world);
- actuation noise: each knot's servo targets are offset by e ~ N(0, (level x palm_noise)^2) m
  on the palm's 3 slides and N(0, (level x joint_noise)^2) rad on its 11 hinges, then clipped to
  the joint ranges (the servo saturates, so a target the domain accepts is never made invalid);
  the noisy target is what the servo ramps to and what the state records;
- friction spread: the fingers' and the table's (cylinder-table) friction coefficients are
  multiplied by exp(level x friction_log_std x z), one z each per rollout.
`level` (dimensionless, >= 0) scales all of them; 0 (the default) is off: the paper's setting.

A shock row (ds = 16) is [target offsets (14: palm x, y, z in m, then the 11 hinges in rad, in
`model.HAND_JOINTS` order), log finger-friction factor, log table-friction factor]; the two last
columns are the same in every row of a rollout. The zero row is the no-op. The draws are
standard normals in a fixed order (pose 2, yaw 1, friction 2, targets H x 14), scaled by the level
afterwards, so every level shares its random numbers.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np

from domains.manip.model import N_HAND, OBJ_POS, OBJ_QUAT
from toil.domain import Disturbance, StepResult

N_SLIDES = 3  # palm_x, palm_y, palm_z: metres; the other hand joints are hinges (radians)
SHOCK_DIM = N_HAND + 2

# the largest magnitude (at level 1) each key accepts, with its unit
LIMITS = {"level": (100.0, ""), "pose_std": (0.05, "m"), "yaw_std": (math.pi, "rad"), "palm_noise": (0.05, "m"),
          "joint_noise": (0.5, "rad"), "friction_log_std": (1.0, "")}


@dataclass(frozen=True)
class HandDisturbanceConfig:
    """The `domain.disturbance` keys (units in the module docstring; their ranges, LIMITS: the record
    HandDisturbance in domains/manip/schema.py, checked when the domain is built)."""

    level: float = 0.0  # scales every magnitude below; 0: off
    pose_std: float = 0.01  # m, the cylinder's start offset per planar component, at level 1
    yaw_std: float = 0.3  # rad, the cylinder's start turn about its axis, at level 1
    palm_noise: float = 0.002  # m, per knot, on each palm slide target, at level 1
    joint_noise: float = 0.02  # rad, per knot, on each hinge target, at level 1
    friction_log_std: float = 0.15  # log-std of each friction factor, at level 1


class HandDisturbances:
    """The `RunTimeDisturbances` capability of `ManipDomain` (toil/domain.py)."""

    shock_dim = SHOCK_DIM
    disturbance: HandDisturbanceConfig

    @property
    def disturbance_level(self) -> float:
        return self.disturbance.level

    def at_disturbance_level(self, level: float):
        other = copy.copy(self)  # shares the compiled models and the simulator
        other.disturbance = replace(self.disturbance, level=level)
        return other

    def target_noise_scale(self) -> np.ndarray:
        """(14,) the std of each servo target's offset at level 1 (m for slides, rad for hinges)."""
        cfg = self.disturbance
        return np.where(np.arange(N_HAND) < N_SLIDES, cfg.palm_noise, cfg.joint_noise)

    def draw_disturbance(self, rng: np.random.Generator, max_steps: int) -> Disturbance:
        cfg, H, level = self.disturbance, int(max_steps), self.disturbance.level
        pose, yaw, friction = rng.standard_normal(2), rng.standard_normal(), rng.standard_normal(2)
        targets = rng.standard_normal((H, N_HAND))
        start = np.array(self.x0, dtype=float)
        start[OBJ_POS.start:OBJ_POS.start + 2] += level * cfg.pose_std * pose
        half = 0.5 * level * cfg.yaw_std * yaw
        start[OBJ_QUAT] = (math.cos(half), 0.0, 0.0, math.sin(half))  # a turn about the vertical axis
        shocks = np.empty((H, SHOCK_DIM))
        shocks[:, :N_HAND] = level * self.target_noise_scale() * targets
        shocks[:, N_HAND:] = level * cfg.friction_log_std * friction
        return Disturbance(start=start, shocks=shocks)

    def disturbed_model(self, params, shock):
        """The instance's model with the shock row's friction factors."""
        cx, cy, cz, r, l = np.asarray(params, float)
        return self.models.get(r, l, (cx, cy, cz), friction_scale=np.exp(np.asarray(shock, float)[N_HAND:]))

    def step_disturbed(self, state, control, duration, params, shock) -> StepResult:
        """`step` with the row's target offsets (clipped to the joint ranges) and friction factors;
        the same judge and hold (under the same friction)."""
        control = np.asarray(control, float).reshape(-1)
        state = np.asarray(state, float)
        shock = np.asarray(shock, float).reshape(-1)
        if (not np.isfinite(duration) or duration <= 0 or control.shape != (N_HAND,)
                or not self.targets_valid(control)):
            return StepResult(state, "invalid")
        target = np.minimum(np.maximum(control + shock[:N_HAND], self._ctrl_low), self._ctrl_high)
        models = [self.disturbed_model(params, shock)]
        fine, sensors, reset, ends = self.simulate([params], state[None], target[None, None], [[duration]],
                                                   models=models)
        status, _ = self.judge_fine(fine[0], sensors[0], reset[0], ends[0], params)
        if status == "goal":
            status = self.hold_verdicts(fine[0, -1:], [params], models=models)[0]
        return StepResult(fine[0, -1].copy(), status)
