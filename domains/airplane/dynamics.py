"""Airplane dynamics in numpy: the simulator every success verdict comes from.

State [x, y, theta, thetadot], control u = thetaddot / gain:
    xdot = -v sin(theta) + w_x, ydot = v cos(theta) + w_y, thetadot' = gain * u - drag * thetadot.
The wind (w_x, w_y) (m/s, a steady uncertain wind plus any run-time gust) and the aerodynamic
damping of the turn rate `drag` (1/s) are optional: left out, they are zero (the paper's model).
A control is held for its duration (zero-order hold) and integrated with classical
RK4 at `n_substeps(duration)` equal substeps of at most `max_substep` seconds.
"""

from __future__ import annotations

import math

import numpy as np


def derivative(states: np.ndarray, u: np.ndarray, v: np.ndarray, gain: np.ndarray, wind=None,
               drag=None) -> np.ndarray:
    """Time derivative of a batch of states (..., 4); `wind` (..., 2) m/s, when given, is added to
    the ground velocity (an uncertain steady wind and/or run-time gusts); `drag` (...,) 1/s, when
    given, damps the turn rate."""
    theta = states[..., 2]
    out = np.empty_like(states)
    out[..., 0] = -v * np.sin(theta)
    out[..., 1] = v * np.cos(theta)
    if wind is not None:
        out[..., 0] += wind[..., 0]
        out[..., 1] += wind[..., 1]
    out[..., 2] = states[..., 3]
    out[..., 3] = gain * u
    if drag is not None:
        out[..., 3] -= drag * states[..., 3]
    return out


def n_substeps(duration: float, max_substep: float) -> int:
    """Smallest number of equal substeps no longer than `max_substep` (at least 1)."""
    return max(1, int(math.ceil(duration / max_substep - 1e-9)))


def integrate(states: np.ndarray, u: np.ndarray, durations: np.ndarray, v: np.ndarray,
              gain: np.ndarray, n_sub: int, wind=None, drag=None) -> np.ndarray:
    """RK4 over one held control for a batch; returns every substep point (n_sub + 1, B, 4).
    `wind` (2,) or (B, 2) m/s, held over the step like the control, and `drag` (scalar or (B,),
    1/s): see `derivative`."""
    x = np.array(states, dtype=float, ndmin=2)
    u = np.broadcast_to(np.asarray(u, dtype=float), x.shape[:1])
    v = np.broadcast_to(np.asarray(v, dtype=float), x.shape[:1])
    gain = np.broadcast_to(np.asarray(gain, dtype=float), x.shape[:1])
    if wind is not None:
        wind = np.broadcast_to(np.asarray(wind, dtype=float), x.shape[:1] + (2,))
    if drag is not None:
        drag = np.broadcast_to(np.asarray(drag, dtype=float), x.shape[:1])
    h = (np.broadcast_to(np.asarray(durations, dtype=float), x.shape[:1]) / n_sub)[:, None]
    points = np.empty((n_sub + 1,) + x.shape)
    points[0] = x
    for i in range(n_sub):
        k1 = derivative(x, u, v, gain, wind, drag)
        k2 = derivative(x + 0.5 * h * k1, u, v, gain, wind, drag)
        k3 = derivative(x + 0.5 * h * k2, u, v, gain, wind, drag)
        k4 = derivative(x + h * k3, u, v, gain, wind, drag)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        points[i + 1] = x
    return points


def simulate_path(x0: np.ndarray, controls: np.ndarray, durations: np.ndarray, v: float,
                  gain: float, max_substep: float, wind=None, drag=None) -> tuple[np.ndarray, np.ndarray]:
    """Fine path of a control sequence: (all substep points (M, 4), knot states (N+1, 4))."""
    x = np.asarray(x0, dtype=float)
    fine = [x[None]]
    knots = [x]
    for u, dt in zip(np.asarray(controls, dtype=float).reshape(len(durations), -1)[:, 0], durations):
        pts = integrate(x, u, dt, v, gain, n_substeps(dt, max_substep), wind, drag)[:, 0]
        fine.append(pts[1:])
        x = pts[-1]
        knots.append(x)
    return np.concatenate(fine), np.array(knots)
