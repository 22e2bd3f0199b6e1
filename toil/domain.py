"""The protocols at the seams: what TOIL needs from a domain and from an oracle.

Nothing in `toil/` knows which domain it runs; every domain-specific fact comes
through these methods.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from toil.types import OracleFailure, Trajectory


@dataclass(frozen=True)
class StepResult:
    """The outcome of holding one control for its duration from one state."""

    next_state: np.ndarray
    status: str | None  # None: still running; "goal", "collision" or "invalid": the episode ended


@dataclass(frozen=True)
class Task:
    """One problem instance: the true dynamics parameters and what the policy conditions on.

    In the partially observable setting `posterior_samples` holds the M draws from
    P(alpha | o) that a robust oracle optimizes over (Eqn. 3); `params` is the one alpha
    the instance is simulated with, and only `condition` (= o) reaches the policy.
    """

    params: np.ndarray  # true dynamics parameters used in simulation
    condition: np.ndarray  # what the policy sees: alpha (observable) or the observation (partial)
    posterior_samples: np.ndarray | None = None  # (M, n_params) for the robust oracle, or None

    def __post_init__(self):
        samples = self.posterior_samples
        if samples is not None:
            samples = np.atleast_2d(np.asarray(samples, dtype=float))
            if samples.shape[1] != len(np.atleast_1d(self.params)) or len(samples) < 1:
                raise ValueError(f"posterior_samples must be (M >= 1, {len(self.params)}), got {samples.shape}")
            object.__setattr__(self, "posterior_samples", samples)


@runtime_checkable
class Domain(Protocol):
    name: str
    state_dim: int
    control_dim: int
    param_names: tuple[str, ...]
    x0: np.ndarray

    def sample_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        """Draw `n` problem instances (dynamics parameters and conditions)."""

    def features(self, states: np.ndarray, condition: np.ndarray) -> np.ndarray:
        """Regression / detector features of states (n, dx) under one condition: (n, d)."""

    def state_difference(self, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """states - reference, with angles wrapped (for feedback laws)."""

    def step(self, state: np.ndarray, control: np.ndarray, duration: float,
             params: np.ndarray) -> StepResult:
        """Simulate one held control with the true dynamics and judge the fine path."""

    def step_batch(self, states: np.ndarray, controls: np.ndarray, durations: np.ndarray,
                   params: np.ndarray, n_substeps: int) -> np.ndarray:
        """The discrete step map for a batch, with a fixed substep count (for linearization)."""

    def n_substeps(self, duration: float) -> int:
        """How many integration substeps the simulator uses for a held control."""

    def clip_control(self, control: np.ndarray, duration: float, nominal_duration: float
                     ) -> tuple[np.ndarray, float]:
        """Project a proposed control and duration onto what the system accepts."""

    def lqr_weights(self) -> dict:
        """Q (dx), R (du + 1, the last for the duration) and Qf (dx) diagonals for TVLQR."""


@runtime_checkable
class PartiallyObservableDomain(Domain, Protocol):
    """A domain that also supports `setting=partial`: an observation model and a posterior."""

    def sample_observation(self, rng: np.random.Generator) -> np.ndarray:
        """One observation o (do,): what the policy will see instead of alpha."""

    def sample_posterior(self, observation: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """`n` draws of the full dynamics parameters from P(alpha | o): (n, len(param_names))."""


@runtime_checkable
class Oracle(Protocol):
    def solve(self, x0: np.ndarray, task: Task, rng: np.random.Generator | None = None
              ) -> Trajectory | OracleFailure:
        """Optimize from state `x0` for `task`; a verified plan or a failure, never a guess.

        A task with `posterior_samples` asks for one plan robust to all of them (Eqn. 3).
        """
