"""Planar quadrotor dynamics in numpy: the simulator every success verdict comes from.

State [x, z, theta, xdot, zdot, thetadot] (theta = 0 upright, positive counter-clockwise),
control u = [left thrust, right thrust] (N), parameters alpha = [mass, inertia, wind]:
    m xddot   = -(u_l + u_r) sin(theta) + drag (wind - xdot)
    m zddot   =  (u_l + u_r) cos(theta) - drag zdot - m g
    I thetaddot = arm (u_r - u_l)
Wind is the horizontal air speed (m/s); the linear drag pulls the body towards it. A control
is held for its duration (zero-order hold) and integrated with classical RK4 at
`n_substeps(duration)` equal substeps of at most `max_substep` seconds.
"""

from __future__ import annotations

import math

import numpy as np


def derivative(states, u_left, u_right, mass, inertia, wind, arm, drag, gravity):
    """Time derivative of a batch of states (B, 6); every other argument (B,) or scalar."""
    theta = states[:, 2]
    thrust = u_left + u_right
    out = np.empty_like(states)
    out[:, :3] = states[:, 3:]
    out[:, 3] = (-thrust * np.sin(theta) + drag * (wind - states[:, 3])) / mass
    out[:, 4] = (thrust * np.cos(theta) - drag * states[:, 4]) / mass - gravity
    out[:, 5] = arm * (u_right - u_left) / inertia
    return out


def n_substeps(duration: float, max_substep: float) -> int:
    """Smallest number of equal substeps no longer than `max_substep` (at least 1)."""
    return max(1, int(math.ceil(duration / max_substep - 1e-9)))


def integrate(states, controls, durations, params, n_sub: int, arm: float, drag: float,
              gravity: float) -> np.ndarray:
    """RK4 over one held control for a batch; every substep point (n_sub + 1, B, 6).

    states (B, 6) or (6,), controls (B, 2) or (2,), durations (B,) or scalar, params (B, 3) or (3,).
    """
    x = np.array(states, dtype=float, ndmin=2)
    B = len(x)
    u = np.broadcast_to(np.asarray(controls, dtype=float).reshape(-1, 2), (B, 2))
    p = np.broadcast_to(np.asarray(params, dtype=float).reshape(-1, 3), (B, 3))
    args = (u[:, 0], u[:, 1], p[:, 0], p[:, 1], p[:, 2], arm, drag, gravity)
    h = (np.broadcast_to(np.asarray(durations, dtype=float), (B,)) / n_sub)[:, None]
    points = np.empty((n_sub + 1, B, 6))
    points[0] = x
    for i in range(n_sub):
        k1 = derivative(x, *args)
        k2 = derivative(x + 0.5 * h * k1, *args)
        k3 = derivative(x + 0.5 * h * k2, *args)
        k4 = derivative(x + h * k3, *args)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        points[i + 1] = x
    return points


def hover_thrust(mass: float, gravity: float) -> float:
    """Each rotor's thrust that holds the body still (upright, no wind)."""
    return 0.5 * mass * gravity
