"""The airplane's one-step prediction under many parameter rows, compiled (`TransitionKernel`).

`detector.identify` scores every step's transition under each candidate controller's
parameters; on the compiled path (toil/compiled_rules.py) that prediction is this kernel
instead of `step_batch` in numpy. It is `dynamics.integrate`'s RK4 written out per row with the
same operations in the same order (libm's sin and cos, as numpy's here), so the same floats;
the generator checks it against `step_batch` on probe states before it uses it.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def _derivative(t2, t3, u, v, gain, wx, wy, drag, disturbed):
    """`dynamics.derivative` of a state with heading t2 and turn rate t3 (wind and drag where
    the parameter row has them), as four numbers."""
    d0 = -v * math.sin(t2)
    d1 = v * math.cos(t2)
    d3 = gain * u
    if disturbed:
        d0 += wx
        d1 += wy
        d3 -= drag * t3
    return d0, d1, t3, d3


@njit(cache=True)
def predict_states(x, u, dt, params, n_substeps, out):
    """out[i] = the state after holding u[0] for dt from x under params[i] ([speed, gain] or
    [speed, gain, wind_x, wind_y, drag]): RK4 at n_substeps equal substeps."""
    disturbed = params.shape[1] == 5
    h = dt / n_substeps
    half = 0.5 * h
    sixth = h / 6.0
    w = u[0]
    for i in range(params.shape[0]):
        v, gain = params[i, 0], params[i, 1]
        wx, wy, drag = (params[i, 2], params[i, 3], params[i, 4]) if disturbed else (0.0, 0.0, 0.0)
        s0, s1, s2, s3 = x[0], x[1], x[2], x[3]
        for _ in range(n_substeps):
            a0, a1, a2, a3 = _derivative(s2, s3, w, v, gain, wx, wy, drag, disturbed)
            b0, b1, b2, b3 = _derivative(s2 + half * a2, s3 + half * a3, w, v, gain, wx, wy, drag, disturbed)
            c0, c1, c2, c3 = _derivative(s2 + half * b2, s3 + half * b3, w, v, gain, wx, wy, drag, disturbed)
            e0, e1, e2, e3 = _derivative(s2 + h * c2, s3 + h * c3, w, v, gain, wx, wy, drag, disturbed)
            s0 = s0 + sixth * (a0 + 2.0 * b0 + 2.0 * c0 + e0)
            s1 = s1 + sixth * (a1 + 2.0 * b1 + 2.0 * c1 + e1)
            s2 = s2 + sixth * (a2 + 2.0 * b2 + 2.0 * c2 + e2)
            s3 = s3 + sixth * (a3 + 2.0 * b3 + 2.0 * c3 + e3)
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = s0, s1, s2, s3
