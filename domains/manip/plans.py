"""Push and lift parameterizations: a few numbers in [0, 1] -> a plan of 12 knots.

A plan is `targets (12, 14)` (the desired hand configuration at each knot end: the paper's
q_{t+1}) and `durations (12,)` (dt_{t+1}); the servo target ramps linearly between knots.
Both families start from whatever hand configuration and cylinder position the state holds,
so the oracle can also plan from mid-episode states (the coverage loop asks for that).

Geometry is in the "push frame": s along the line from the cylinder's base centre to the
goal, t across it. The push leads with fingers 1 and 2 (palm yawed by pi, fingers tilted
forward, thumb curled away): their tips touch the cylinder at height h. The lift is a
top-down three-finger grasp, carried to the goal and put down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from domains.manip.model import N_HAND, NQ, NV, OBJ_POS

N_KNOTS = 12

# finger joint preshapes (f1 spread/prox/dist, f2 spread/prox/dist, f3 prox/dist)
PUSH_FINGERS = np.array([0.5, -0.35, 0.0, 0.5, -0.35, 0.0, 1.8, 1.2])


@dataclass(frozen=True)
class Family:
    name: str
    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray

    def physical(self, z: np.ndarray) -> dict:
        """Parameters in [0, 1] -> named physical values."""
        values = self.lower + np.clip(z, 0.0, 1.0) * (self.upper - self.lower)
        return dict(zip(self.names, values))

    def normalized(self, **values) -> np.ndarray:
        v = np.array([values[n] for n in self.names], float)
        return np.clip((v - self.lower) / (self.upper - self.lower), 0.0, 1.0)


PUSH = Family("push", ("height_frac", "lateral", "push_time", "end_s", "end_t", "decel"),
              np.array([0.0, -0.02, 0.6, -0.03, -0.03, 0.5]), np.array([1.0, 0.02, 4.0, 0.03, 0.03, 3.0]))
LIFT = Family("lift", ("clearance", "open", "close", "lift", "carry_time", "end_s", "end_t", "squeeze_time"),
              np.array([0.0, -0.6, 0.3, 0.02, 0.8, -0.02, -0.02, 0.1]),
              np.array([0.04, -0.2, 1.0, 0.08, 3.0, 0.02, 0.02, 0.6]))
FAMILIES = {"push": PUSH, "lift": LIFT}


@dataclass(frozen=True)
class Scene:
    """What a plan needs to know: cylinder size, where it is, the goal, the hand's push geometry."""

    radius: float
    length: float
    goal: np.ndarray
    finger_radius: float
    push_reach: float  # forward distance palm -> fingertip centres in the push preshape
    push_drop: float  # vertical distance palm -> fingertip centres in the push preshape
    push_half_gap: float  # lateral half distance between the two pushing tips
    min_tip_height: float  # lowest fingertip-centre height allowed (above the table)


def _frame(state, goal):
    start = np.asarray(state[OBJ_POS][:2], float)
    delta = np.asarray(goal, float) - start
    dist = float(np.linalg.norm(delta))
    direction = delta / dist if dist > 1e-9 else np.array([1.0, 0.0])
    return start, direction, dist


def _palm(start, direction, s, t, z, yaw):
    normal = np.array([-direction[1], direction[0]])
    xy = start + s * direction + t * normal
    return np.array([xy[0], xy[1], z, yaw, 0.0, 0.0])


def _wrap_towards(yaw, current):
    """The yaw equal to `yaw` modulo 2 pi that is nearest the current one (shortest turn)."""
    return current + (yaw - current + np.pi) % (2 * np.pi) - np.pi


def safe_height(scene: Scene) -> float:
    return max(scene.length + 0.17, 0.30)


def push_plan(state: np.ndarray, scene: Scene, p: dict):
    start, d, dist = _frame(state, scene.goal)
    current = state[:N_HAND]
    yaw = _wrap_towards(np.arctan2(d[1], d[0]) + np.pi, current[3])
    z_safe = safe_height(scene)
    h = scene.min_tip_height + p["height_frac"] * (0.85 * scene.length - scene.min_tip_height)
    z_push = h + scene.push_drop
    touch = -np.sqrt(max((scene.radius + scene.finger_radius) ** 2 - scene.push_half_gap ** 2, 1e-6))
    s_contact = touch - scene.push_reach  # palm s at which the tips touch the resting cylinder
    s_end = dist + s_contact + p["end_s"]
    t0, t1 = p["lateral"], p["lateral"] + p["end_t"]

    def hand(s, t, z):
        return np.concatenate([_palm(start, d, s, t, z, yaw), PUSH_FINGERS])

    rise = np.concatenate([current[:2], [z_safe], [yaw, 0.0, 0.0], PUSH_FINGERS])
    targets = [rise, hand(s_contact - 0.04, t0, z_safe), hand(s_contact - 0.04, t0, z_push),
               hand(s_contact - 0.005, t0, z_push)]
    weights = np.array([1.0, 1.0, 1.0, 1.0, p["decel"]])
    for k, frac in enumerate(np.cumsum(weights) / weights.sum()):  # 5 push segments
        targets.append(hand(s_contact - 0.005 + frac * (s_end - s_contact + 0.005), t0 + frac * (t1 - t0), z_push))
    targets += [hand(s_end - 0.02, t1, z_push), hand(s_end - 0.02, t1, z_safe), hand(s_end - 0.02, t1, z_safe)]
    durations = np.concatenate([[0.5, 0.5, 0.5, 0.3], p["push_time"] * weights / weights.sum(), [0.3, 0.4, 0.4]])
    return np.array(targets), durations


def lift_fingers(open_or_close: float) -> np.ndarray:
    """All three fingers flexed by the same proximal angle (negative: open), distal half of it."""
    a = open_or_close
    return np.array([0.0, a, 0.5 * max(a, 0.0), 0.0, a, 0.5 * max(a, 0.0), a, 0.5 * max(a, 0.0)])


def lift_plan(state: np.ndarray, scene: Scene, p: dict):
    start, d, dist = _frame(state, scene.goal)
    current = state[:N_HAND]
    yaw = _wrap_towards(np.arctan2(d[1], d[0]), current[3])
    z_safe = safe_height(scene)
    z_grasp = scene.length + 0.02 + p["clearance"]  # palm bottom clears the cylinder's top
    z_lift = z_grasp + p["lift"]
    opened, closed = lift_fingers(p["open"]), lift_fingers(p["close"])

    def hand(s, t, z, fingers):
        return np.concatenate([_palm(start, d, s, t, z, yaw), fingers])

    s_goal, t_goal = dist + p["end_s"], p["end_t"]
    targets = [np.concatenate([current[:2], [z_safe], [yaw, 0.0, 0.0], opened]),
               hand(0.0, 0.0, z_safe, opened), hand(0.0, 0.0, z_grasp, opened),
               hand(0.0, 0.0, z_grasp, closed), hand(0.0, 0.0, z_grasp, closed),
               hand(0.0, 0.0, z_lift, closed),
               hand(0.5 * s_goal, 0.5 * t_goal, z_lift, closed), hand(s_goal, t_goal, z_lift, closed),
               hand(s_goal, t_goal, z_grasp + 0.002, closed), hand(s_goal, t_goal, z_grasp + 0.002, opened),
               hand(s_goal, t_goal, z_safe, opened), hand(s_goal, t_goal, z_safe, opened)]
    durations = np.array([0.5, 0.5, 0.5, 0.4, p["squeeze_time"], 0.5, 0.5 * p["carry_time"],
                          0.5 * p["carry_time"], 0.5, 0.3, 0.4, 0.3])
    return np.array(targets), durations


BUILDERS = {"push": push_plan, "lift": lift_plan}


def build_plan(family: str, state, scene: Scene, z: np.ndarray):
    return BUILDERS[family](np.asarray(state, float), scene, FAMILIES[family].physical(np.asarray(z, float)))


def initial_guess(family: str, scene: Scene, coms: np.ndarray, table_friction: float) -> np.ndarray:
    """A quasi-static starting point for the search.

    Push: a slow push tips the cylinder about its leading edge once the push height exceeds
    about (r - c_s) / mu (c_s: the COM's offset towards the goal), so start at half of the
    worst sample's bound; slow and symmetric. Lift: the middle of every range.
    """
    fam = FAMILIES[family]
    if family == "lift":
        return np.full(len(fam.names), 0.5)
    d = scene.goal / max(np.linalg.norm(scene.goal), 1e-9)  # push direction from the start at [0, 0]
    c_s = np.atleast_2d(coms)[:, :2] @ d
    h_safe = float(np.min((scene.radius - c_s) / table_friction))
    h = np.clip(0.5 * h_safe, scene.min_tip_height, 0.85 * scene.length)
    frac = (h - scene.min_tip_height) / max(0.85 * scene.length - scene.min_tip_height, 1e-9)
    return fam.normalized(height_frac=frac, lateral=0.0, push_time=2.0, end_s=0.0, end_t=0.0, decel=1.5)


def effort(targets: np.ndarray, durations: np.ndarray, start_q: np.ndarray, angle_weight: float = 0.01) -> float:
    """Sum over knots of |W dq|^2 / dt (= integral of |qdot|^2 for linear ramps), angles weighted."""
    q = np.vstack([start_q, targets])
    dq = np.diff(q, axis=0)
    w = np.ones(N_HAND)
    w[3:] = angle_weight
    return float(np.sum((dq ** 2 * w).sum(axis=1) / durations))


__all__ = ["N_KNOTS", "PUSH", "LIFT", "FAMILIES", "Scene", "build_plan", "initial_guess", "effort",
           "safe_height", "NQ", "NV"]
