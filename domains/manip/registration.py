"""The hand's start registration (`domain.register_start`, the `StartRegistration` capability).

Every plan of the library starts with the cylinder upright at home and pushes or carries it to
the fixed goal. An episode whose cylinder starts elsewhere (a run-time start-pose disturbance,
docs/robustness.md) runs its plan in the *goal frame* of that start: the world turned about the
goal's vertical axis by `angle` and scaled radially about the goal by `scale`, so that the
cylinder's start maps onto home. Turning about a vertical axis is an exact symmetry of the
scene (the palm's yaw hinge sits on its three world-axis slides, gravity is vertical, the table
is flat), so the turn alone loses nothing; the radial scale (the push is `scale` times as long)
is an approximation, close to 1 for offsets small against the goal distance. The cylinder is
round, so a start turned about its own axis by yaw is the home start with its centre of mass
turned instead: the plan frame relabels the cylinder's body axes so it starts at yaw 0, and an
observable condition (the COM in the body frame, 3 numbers) turns with them by `body_turn` =
yaw - angle (the partial setting's condition, radius and length, is the same in every frame).
The frame is fixed at the episode's start: a deviation that arises during the episode is not
chased (that is the controller's feedback's job).

`restart_frame(state, start)` (the `RestartRegistration` capability, for recovery plans,
toil/recovery.py) is the same kind of frame between two mid-episode states: turned about the goal
so the cylinder's offset from the goal points the same way as in `start`, scaled so its distance
is the same, the body axes relabelled to start's yaw. The hand turns with the world; a palm yaw
target turned past the yaw hinge's range saturates (the push holds the palm near +-pi), so there
the turn is no longer exact.

Plan frame <- world: a point p (palm, cylinder base, palm servo target, in the plane) maps to
g + R(-angle) (p - g) / scale, planar velocities to R(-angle) v / scale, the palm's yaw and its
target to yaw - angle, the cylinder's orientation to q_z(-angle) q (the free joint's angular
velocity is in the body frame: turned by `body_turn` with the body axes), then the body relabel
q -> q q_z(-body_turn). World <- plan (controls): the inverse on the palm's x, y and yaw targets,
clipped to the servo ranges (the servo saturates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from domains.manip.model import CTRL, N_HAND, NQ, OBJ_LINVEL, OBJ_POS, OBJ_QUAT

PALM_XY, PALM_YAW = slice(0, 2), 3
CTRL_XY = slice(CTRL.start, CTRL.start + 2)
CTRL_YAW = CTRL.start + PALM_YAW
PALM_VXY = slice(NQ, NQ + 2)
OBJ_XY = slice(OBJ_POS.start, OBJ_POS.start + 2)
OBJ_VXY = slice(OBJ_LINVEL.start, OBJ_LINVEL.start + 2)
OBJ_ANGVEL = slice(OBJ_LINVEL.stop, OBJ_LINVEL.stop + 3)  # the free joint's, in the body frame


def _turn(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _yaw_quat(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def _yaw(q) -> float:
    """The turn about the vertical axis of a (w, x, y, z) quaternion (exact for an upright body)."""
    return 2 * math.atan2(q[3], q[0])


def quat_mul(a, b) -> np.ndarray:
    """The Hamilton product a * b of two (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


@dataclass(frozen=True)
class GoalFrame:
    """One episode's goal frame: turned by `angle` (rad) and scaled by `scale` about `goal`, the
    cylinder's body axes turned by `body_turn` (rad) about its own (the module docstring); `low`,
    `high` (14,) the servo ranges its controls are clipped to."""

    goal: np.ndarray
    angle: float
    scale: float
    body_turn: float
    low: np.ndarray
    high: np.ndarray

    def __post_init__(self):
        if not all(math.isfinite(v) for v in (self.angle, self.scale, self.body_turn)) or self.scale <= 0:
            raise ValueError(f"a goal frame needs finite angles and a positive scale, got "
                             f"{self.angle}, {self.scale}, {self.body_turn}")

    def plan_condition(self, condition) -> np.ndarray:
        """An observable condition (the body-frame COM) turned with the body axes; else as it is."""
        c = np.array(condition, dtype=float)
        if c.shape == (3,):
            c[:2] = _turn(self.body_turn) @ c[:2]
        return c

    def to_plan(self, state) -> np.ndarray:
        x = np.array(state, dtype=float)
        back, g = _turn(-self.angle) / self.scale, self.goal
        for xy in (PALM_XY, OBJ_XY, CTRL_XY):
            x[xy] = g + back @ (x[xy] - g)
        for vxy in (PALM_VXY, OBJ_VXY):
            x[vxy] = back @ x[vxy]
        x[PALM_YAW] -= self.angle
        x[CTRL_YAW] -= self.angle
        x[OBJ_QUAT] = quat_mul(quat_mul(_yaw_quat(-self.angle), x[OBJ_QUAT]), _yaw_quat(-self.body_turn))
        x[OBJ_ANGVEL] = np.r_[_turn(self.body_turn) @ x[OBJ_ANGVEL][:2], x[OBJ_ANGVEL][2]]
        return x

    def from_plan(self, control) -> np.ndarray:
        u = np.array(control, dtype=float)
        u[PALM_XY] = self.goal + self.scale * _turn(self.angle) @ (u[PALM_XY] - self.goal)
        u[PALM_YAW] += self.angle
        return np.minimum(np.maximum(u, self.low), self.high)


class HandStartRegistration:
    """The `StartRegistration` capability of `ManipDomain` (toil/domain.py)."""

    registers_start: bool  # domain.register_start

    def start_frame(self, start):
        """The goal frame of an episode start (the hand at home, its servo targets home, the
        cylinder upright at rest somewhere other than home); None for home itself or any other state
        (a mid-episode state of the coverage loop, say: its plans start where they are asked)."""
        x = np.asarray(start, float)
        home = self.x0
        hand_home = np.array_equal(x[:N_HAND], home[:N_HAND]) and np.array_equal(x[CTRL], home[CTRL])
        q = x[OBJ_QUAT]
        upright = abs(q[1]) < 1e-9 and abs(q[2]) < 1e-9  # turned about the vertical axis only
        at_rest = not np.any(x[NQ:NQ + N_HAND + 6])
        offset = x[OBJ_XY] - home[OBJ_XY]
        if not (hand_home and upright and at_rest) or not (np.any(offset) or q[3] != 0.0):
            return None
        return self.restart_frame(x, home)  # home: the plans' own start, upright at yaw 0

    def restart_frame(self, state, start):
        """The goal frame in which mid-episode `state` looks like `start` (a recovery plan's first
        state, `RestartRegistration`): turned about the goal so the cylinder's offset from the goal
        points as in `start`, scaled radially so its distance is the same, the body axes relabelled
        so the cylinder's yaw is start's. The hand is turned with the world and keeps its own
        place, so the feature distance between the two says how alike they are. None where
        either cylinder is within a millimetre of the goal (no direction to turn onto)."""
        x, s = np.asarray(state, float), np.asarray(start, float)
        g = np.asarray(self.goal, float)
        here, there = x[OBJ_XY] - g, s[OBJ_XY] - g
        if min(np.linalg.norm(here), np.linalg.norm(there)) < 1e-3:
            return None
        angle = math.remainder(math.atan2(here[1], here[0]) - math.atan2(there[1], there[0]), 2 * math.pi)
        scale = float(np.linalg.norm(here) / np.linalg.norm(there))
        body_turn = math.remainder(_yaw(x[OBJ_QUAT]) - angle - _yaw(s[OBJ_QUAT]), 2 * math.pi)
        return GoalFrame(goal=g, angle=angle, scale=scale, body_turn=body_turn, low=self._ctrl_low,
                         high=self._ctrl_high)
