"""Time-varying LQR feedback around an oracle trajectory.

The discrete step map F(x, u, dt; params) of the domain's own simulator (zero-order
hold, RK4) is linearized at every knot by central finite differences (one batched
simulator call per knot). The duration is a control, and the dynamics parameters the
policy observes (the speed, when observable) are carried as constant extra states,
so the gain also says how to correct for a parameter that differs from the trajectory's.
No oracle call is made; the time counts as training time.
"""

from __future__ import annotations

import numpy as np

from toil.domain import FeedbackLaw
from toil.types import Trajectory


def linearize_step(domain, state, control, duration, params, feedback_params=(), eps=1e-5):
    """A (dz, dz), B (dz, du + 1) of z' = F(z, w), z = [x, params[feedback_params]], w = [u, dt]."""
    dx, du = len(state), len(control)
    p_idx = list(feedback_params)
    n_in = dx + du + 1 + len(p_idx)
    nominal = np.concatenate([state, control, [duration], params[p_idx]])
    scale = eps * np.maximum(1.0, np.abs(nominal))
    batch = np.repeat(nominal[None], 2 * n_in, axis=0)
    batch[np.arange(n_in), np.arange(n_in)] += scale
    batch[n_in + np.arange(n_in), np.arange(n_in)] -= scale
    P = np.repeat(np.asarray(params, float)[None], 2 * n_in, axis=0)
    P[:, p_idx] = batch[:, dx + du + 1:]
    out = domain.step_batch(batch[:, :dx], batch[:, dx:dx + du], batch[:, dx + du],
                            P, domain.n_substeps(duration))
    J = (out[:n_in] - out[n_in:]).T / (2 * scale)  # (dx, n_in)
    dz = dx + len(p_idx)
    A = np.zeros((dz, dz))
    B = np.zeros((dz, du + 1))
    A[:dx, :dx] = J[:, :dx]
    A[:dx, dx:] = J[:, dx + du + 1:]
    A[dx:, dx:] = np.eye(len(p_idx))
    B[:dx] = J[:, dx:dx + du + 1]
    return A, B


def tvlqr_gains(domain, trajectory: Trajectory, feedback_params=(), models=None) -> np.ndarray:
    """Gains K_k (N, du + 1, dx + n_fb): w_k = w_k* - K_k [x - x_k*; p - p*].

    `models` (n_models, n_params), when given: parameter vectors the law must hold up under
    (the posterior samples of a robust plan, in a partially observable setting). The step
    map is linearized along the same trajectory once per model, and one gain per knot
    minimizes the cost-to-go summed over the models (multiple-model LQR, averaged cost:
    K = (R + mean_j B_j' P_j B_j)^-1 mean_j B_j' P_j A_j, each P_j its own Riccati step with
    that shared K). With one model, or none, it is the ordinary TVLQR of `trajectory.params`.

    A domain whose simulator is too costly or too non-smooth to linearize by finite
    differences (contact-rich physics) supplies its own law (the `FeedbackLaw` capability).
    """
    if isinstance(domain, FeedbackLaw):
        return np.asarray(domain.feedback_gains(trajectory, tuple(feedback_params)), float)
    weights = domain.lqr_weights()
    n_fb = len(feedback_params)
    Q = np.diag(np.concatenate([weights["Q"], np.zeros(n_fb)]))
    Qf = np.diag(np.concatenate([weights["Qf"], np.zeros(n_fb)]))
    R = np.diag(weights["R"])
    N = trajectory.horizon
    models = (np.asarray(trajectory.params, float)[None] if models is None
              else np.atleast_2d(np.asarray(models, dtype=float)))
    gains = np.zeros((N, R.shape[0], Q.shape[0]))
    linear = [[linearize_step(domain, trajectory.states[k], trajectory.controls[k],
                              trajectory.durations[k], params, feedback_params) for params in models]
              for k in range(N)]
    P = [Qf] * len(models)
    for k in reversed(range(N)):
        S = R + np.mean([B.T @ Pj @ B for (A, B), Pj in zip(linear[k], P)], axis=0)
        K = np.linalg.solve(S, np.mean([B.T @ Pj @ A for (A, B), Pj in zip(linear[k], P)], axis=0))
        P = [0.5 * (Pn + Pn.T) for Pn in (Q + A.T @ Pj @ (A - B @ K) for (A, B), Pj in zip(linear[k], P))]
        gains[k] = K
    return gains
