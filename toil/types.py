"""Frozen, self-validating records that flow between the pieces of TOIL.

A `Trajectory` is what an oracle returns (and what a local controller is fit to);
an `OracleFailure` is what it returns instead when it could not produce a verified
plan, an `OracleError` what a call that raised becomes. A `Rollout` is one closed-loop execution of a policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _as_float_array(name: str, value, ndim: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


@dataclass(frozen=True)
class Trajectory:
    """An open-loop plan verified by simulation.

    states[k] is the state at knot k (k = 0..N), controls[k] is held for
    durations[k] seconds between knot k and knot k+1 (zero-order hold).
    `params` are the dynamics parameters it was planned for, `condition` the vector a
    policy conditions on (the dynamics parameter when observable, the observation when
    partially observable).
    """

    states: np.ndarray
    controls: np.ndarray
    durations: np.ndarray
    params: np.ndarray
    condition: np.ndarray
    info: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        states = _as_float_array("states", self.states, 2)
        controls = _as_float_array("controls", self.controls, 2)
        durations = _as_float_array("durations", self.durations, 1)
        params = _as_float_array("params", self.params, 1)
        condition = _as_float_array("condition", self.condition, 1)
        if len(states) != len(controls) + 1:
            raise ValueError(
                f"len(states) must be len(controls) + 1, got {len(states)} and {len(controls)}"
            )
        if len(durations) != len(controls):
            raise ValueError(
                f"len(durations) must equal len(controls), got {len(durations)} and {len(controls)}"
            )
        if np.any(durations <= 0):
            raise ValueError(f"durations must be positive, got min {durations.min()}")
        for name, arr in (("states", states), ("controls", controls), ("durations", durations),
                          ("params", params), ("condition", condition)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_knots(self) -> int:
        return len(self.states)

    @property
    def horizon(self) -> int:
        return len(self.controls)


@dataclass(frozen=True)
class HotPathSpec:
    """What a domain tells the compiled kernels (toil/compiled.py) about its per-step methods.

    A domain offers it through `hot_path_spec()` (the `HotPath` capability, toil/domain.py).
    It promises: `features(x, c)` is `[x, c]`; `state_difference(x, r)` is `x - r` with
    `wrap_columns` wrapped to [-pi, pi); `clip_control(u, dt, nominal)` clips u to
    [control_low, control_high] and dt to `duration_clip` times the nominal duration; with
    `control_norm_bound` r (a norm-bounded control), the boxed u is then scaled into the
    Euclidean ball of radius r (`u * min(1, r / |u|)`; a pure ball has an infinite box). The
    generator checks every promise on probes before it trusts them.
    """

    wrap_columns: tuple[int, ...]
    control_low: tuple[float, ...]
    control_high: tuple[float, ...]
    duration_clip: tuple[float, float]
    control_norm_bound: float | None = None

    def __post_init__(self):
        if len(self.control_low) != len(self.control_high):
            raise ValueError(f"control_low and control_high differ in length: {len(self.control_low)}, "
                             f"{len(self.control_high)}")
        if any(lo > hi for lo, hi in zip(self.control_low, self.control_high)):
            raise ValueError(f"control_low {self.control_low} exceeds control_high {self.control_high}")
        if len(self.duration_clip) != 2 or not 0 < self.duration_clip[0] <= self.duration_clip[1]:
            raise ValueError(f"duration_clip must be (lo, hi) with 0 < lo <= hi, got {self.duration_clip}")
        if self.control_norm_bound is not None and not self.control_norm_bound > 0:
            raise ValueError(f"control_norm_bound must be None or > 0, got {self.control_norm_bound}")


@dataclass(frozen=True)
class OracleFailure:
    """An oracle call that produced no usable trajectory, and why."""

    reason: str
    info: dict = field(default_factory=dict, compare=False)

    def __bool__(self) -> bool:  # a failure is falsy, so `if result:` reads naturally
        return False


@dataclass(frozen=True)
class OracleError:
    """An oracle call that raised: the oracle (or its worker) is broken, which is not "no plan".

    Falsy like a failure, so an algorithm that only asks `if result:` goes on, but the ledger
    counts it apart (`OracleLedger.errors`) and a run stops when the oracle raised on every one
    of its first calls (toil/oracle_store.py, `FATAL_FIRST_ERRORS`).
    """

    exception: str  # the exception's type name, e.g. "KeyError"
    message: str  # its message (first line)
    info: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        if not self.exception:
            raise ValueError("OracleError needs the exception's type name")

    @property
    def reason(self) -> str:
        return f"oracle raised {self.exception}: {self.message}"

    def __bool__(self) -> bool:
        return False


@dataclass(frozen=True)
class Rollout:
    """One closed-loop execution, padded to `max_steps` steps after it ends.

    Steps after the episode ended (goal reached, collision, or error) have duration 0,
    control 0, and repeat the final state; `n_steps` says how many steps were real.
    """

    states: np.ndarray  # (H+1, dx)
    controls: np.ndarray  # (H, du)
    durations: np.ndarray  # (H,)
    selected: np.ndarray  # (H,) int, -1 where no controller was used (padding / trajopt)
    covered: np.ndarray  # (H,) bool
    success: bool
    outcome: str  # "goal", "collision", "timeout", "invalid"
    n_steps: int
    control_time_s: float  # wall time spent computing controls (select + predict)
    params: np.ndarray
    condition: np.ndarray
    mmd: np.ndarray | None = None  # (H, K) MMD scores of each step, when recorded
    # (H, ds) the run-time disturbance applied at each step (toil/domain.py RunTimeDisturbances;
    # zero rows after the episode ended), None for an undisturbed rollout; states[0] is its start
    shocks: np.ndarray | None = None

    def __post_init__(self):
        H = len(self.controls)
        if len(self.states) != H + 1:
            raise ValueError(f"rollout states must have {H + 1} rows, got {len(self.states)}")
        if self.shocks is not None and (np.ndim(self.shocks) != 2 or len(self.shocks) != H):
            raise ValueError(f"rollout shocks must be (H={H}, ds), got {np.shape(self.shocks)}")
        for name in ("durations", "selected", "covered"):
            if len(getattr(self, name)) != H:
                raise ValueError(f"rollout {name} must have {H} rows, got {len(getattr(self, name))}")
        if not 0 <= self.n_steps <= H:
            raise ValueError(f"n_steps must be in [0, {H}], got {self.n_steps}")
