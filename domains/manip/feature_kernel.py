"""The hand's standardized feature row in one compiled call (the per-step hot path).

`ManipDomain.features` followed by the scaler's `(f - mean) / scale` costs about fifteen small
numpy calls a step; after each step's MuJoCo simulation has evicted the caches, those cost
about 20 us together. This kernel computes the same row (same operations in the same order,
so the same floats) in one call. `toil.compiled.RowKernels` uses it through
`ManipDomain.feature_row_kernel()` and checks it against the reference on probe states first.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from domains.manip.model import OBJ_LINVEL, OBJ_QUAT, PLAIN_FEATURES

PLAIN = PLAIN_FEATURES.astype(np.int64)  # the state columns features() copies as they are
QUAT, LINVEL = OBJ_QUAT.start, OBJ_LINVEL.start


@njit(cache=True)
def _row(x, c, mean, scale, plain, quat, linvel):
    n = plain.shape[0]
    out = np.empty(n + 5 + c.shape[0])
    for i in range(n):
        out[i] = (x[plain[i]] - mean[i]) / scale[i]
    q0, q1, q2, q3 = x[quat], x[quat + 1], x[quat + 2], x[quat + 3]
    out[n] = (2 * (q1 * q3 + q0 * q2) - mean[n]) / scale[n]
    out[n + 1] = (2 * (q2 * q3 - q0 * q1) - mean[n + 1]) / scale[n + 1]
    for i in range(3):
        out[n + 2 + i] = (x[linvel + i] - mean[n + 2 + i]) / scale[n + 2 + i]
    for i in range(c.shape[0]):
        out[n + 5 + i] = (c[i] - mean[n + 5 + i]) / scale[n + 5 + i]
    return out


def feature_row(state, condition, mean, scale) -> np.ndarray:
    """Standardized features of one state (without fingertip features)."""
    return _row(np.asarray(state, float), np.asarray(condition, float).reshape(-1), mean, scale, PLAIN, QUAT, LINVEL)
