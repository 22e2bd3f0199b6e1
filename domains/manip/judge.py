"""Success and violations of a fine (per physics step) path, from states and sensor data.

Every step is checked: the cylinder never tipped (tilt <= max_tilt), no contact penetrates
deeper than `max_penetration`, the hand never presses the table harder than
`max_table_force`, everything finite, the cylinder stays on the table. Success is checked at
knot ends: the cylinder's base centre within `goal_tolerance` of the goal (in the plane, and
resting on the table), tilt under `final_tilt`, speed under `rest_speed`.

A knot at the goal is a success only after the hold (`hold_verdict`, `domain.hold_s`): the hand
keeps its last target for that long, nothing may be violated meanwhile, and the cylinder must
still be at the goal, upright and at rest, at the end. A failed hold is `hold_<violation>` or
`hold_unsettled` (no violation, but no longer at the goal at the end).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from domains.manip.model import OBJ_LINVEL, OBJ_POS, OBJ_QUAT

# sensor layout (hand_cylinder.xml): min contact distance, hand-table net force (3), finger forces (8)
SENS_MIN_DIST, SENS_TABLE_FORCE, SENS_FINGER = 0, slice(1, 4), slice(4, 12)


@dataclass(frozen=True)
class Tolerances:
    goal_tolerance: float = 0.02  # m, base centre to goal, in the plane
    final_tilt: float = 10.0  # deg, at the end
    max_tilt: float = 25.0  # deg, at every step ("never tipped")
    rest_speed: float = 0.05  # m/s, cylinder speed at the end
    max_penetration: float = 0.006  # m, any contact
    max_table_force: float = 30.0  # N, hand on table
    lift_height: float = 0.01  # m, base above the table that counts as "lifted" (push/lift report)


def tilt_deg(states: np.ndarray) -> np.ndarray:
    """Angle between the cylinder's axis and the vertical, per row (degrees)."""
    q = np.asarray(states)[..., OBJ_QUAT]
    qn = q / np.linalg.norm(q, axis=-1, keepdims=True)
    cos_tilt = 1.0 - 2.0 * (qn[..., 1] ** 2 + qn[..., 2] ** 2)
    return np.degrees(np.arccos(np.clip(cos_tilt, -1.0, 1.0)))


def first_violation(states: np.ndarray, sensors: np.ndarray, tol: Tolerances, table_half: float):
    """(status, step index) of the first violating physics step, or (None, -1)."""
    finite = np.all(np.isfinite(states), axis=1) & np.all(np.isfinite(sensors), axis=1)
    tipped = tilt_deg(np.nan_to_num(states)) > tol.max_tilt
    penetrating = -sensors[:, SENS_MIN_DIST] > tol.max_penetration
    pressing = np.linalg.norm(sensors[:, SENS_TABLE_FORCE], axis=1) > tol.max_table_force
    off_table = np.any(np.abs(states[:, OBJ_POS][:, :2]) > table_half, axis=1)
    checks = (("invalid", ~finite), ("tipped", tipped), ("collision", penetrating | pressing),
              ("off_table", off_table))
    first, status = len(states), None
    for name, mask in checks:
        if mask.any() and int(np.argmax(mask)) < first:
            first, status = int(np.argmax(mask)), name
    return (status, first) if status is not None else (None, -1)


def at_goal(state: np.ndarray, goal, tol: Tolerances) -> bool:
    """The resting-upright-at-the-goal test, on one state (a knot end)."""
    pos = state[OBJ_POS]
    return bool(np.hypot(*(pos[:2] - np.asarray(goal))) <= tol.goal_tolerance
                and abs(pos[2]) <= 0.005
                and tilt_deg(state) <= tol.final_tilt
                and np.linalg.norm(state[OBJ_LINVEL]) <= tol.rest_speed)


def goal_distance(state: np.ndarray, goal) -> float:
    return float(np.hypot(*(state[OBJ_POS][:2] - np.asarray(goal))))


HOLD_FAILURES = tuple(f"hold_{v}" for v in ("invalid", "tipped", "collision", "off_table", "unsettled"))


def hold_verdict(states: np.ndarray, sensors: np.ndarray, reset: bool, goal, tol: Tolerances,
                 table_half: float) -> str:
    """The verdict after the hold that follows a knot at the goal, from the hold's fine path:
    "goal", or why the hold failed (`HOLD_FAILURES`)."""
    if reset:
        return "hold_invalid"
    status, _ = first_violation(states, sensors, tol, table_half)
    if status is not None:
        return f"hold_{status}"
    return "goal" if at_goal(states[-1], goal, tol) else "hold_unsettled"
