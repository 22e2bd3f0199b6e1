"""What a setting changes, for any domain: which tasks are drawn and what the policy sees.

observable: the policy conditions on the dynamics parameters alpha (`domain.sample_tasks`).
partial (paper section 4): the policy conditions on an observation o only. Each task
draws o, then M samples alpha_1..M ~ P(alpha | o) for the robust oracle (Eqn. 3), and is
simulated with one of those M samples, picked at random: the paper's protocol, so online
robust trajopt and every learned method are judged on the same alpha.

Nothing here knows a domain: a domain supports `partial` by offering the
`PartiallyObservableDomain` capability (toil/domain.py: `sample_observation(rng)` and
`sample_posterior(o, n, rng)`).
"""

from __future__ import annotations

import numpy as np

from toil.domain import PartiallyObservableDomain, Task
from toil.errors import ConfigError
from toil.types import Trajectory



def check_setting(domain, setting) -> None:
    """A ConfigError (before any oracle call) when the domain cannot run this setting (its keys'
    types and ranges: toil/config_schema.py)."""
    name = setting.name
    if name == "partial":
        if not isinstance(domain, PartiallyObservableDomain):
            raise ConfigError("setting", name, f"domain {domain.name} has no observation model "
                                               "(sample_observation / sample_posterior); valid: observable")


def sample_partial_tasks(domain, n: int, n_samples: int, rng: np.random.Generator) -> list[Task]:
    """`n` tasks: o ~ P(o), M samples of P(alpha | o), simulated with one of them."""
    tasks = []
    for _ in range(n):
        observation = np.atleast_1d(np.asarray(domain.sample_observation(rng), dtype=float))
        samples = np.atleast_2d(np.asarray(domain.sample_posterior(observation, n_samples, rng), dtype=float))
        true_index = int(rng.integers(len(samples)))
        tasks.append(Task(params=samples[true_index].copy(), condition=observation,
                          posterior_samples=samples))
    return tasks


def sample_tasks(domain, setting, n: int, rng: np.random.Generator) -> list[Task]:
    if setting.name == "partial":
        return sample_partial_tasks(domain, n, int(setting.n_samples), rng)
    return domain.sample_tasks(n, rng)


def feedback_param_indices(domain, setting_name: str) -> tuple[int, ...]:
    """Dynamics parameters a feedback law may use: the observed ones (`Domain.observed_param_indices`);
    none when only o is seen."""
    if setting_name == "partial":
        return ()
    return tuple(domain.observed_param_indices)


def local_trajectories(traj: Trajectory) -> list[Trajectory]:
    """What local controllers are fit to: one per posterior sample for a robust plan.

    A robust plan (Eqn. 3) is one control sequence with a state trajectory per sample;
    each (sample states, shared controls) pair is a verified trajectory under that
    sample's parameters, so a robust solve yields M local controllers that all condition
    on the same observation. A robust oracle reports them as `info["sample_states"]`
    (M, N+1, dx) and `info["posterior_samples"]` (M, n_params); any other trajectory is
    its own single local trajectory.
    """
    states = traj.info.get("sample_states")
    if states is None:
        return [traj]
    samples = np.asarray(traj.info["posterior_samples"], dtype=float)
    return [Trajectory(states=np.asarray(x, dtype=float), controls=traj.controls, durations=traj.durations,
                       params=p, condition=traj.condition, info={"robust_sample": i})
            for i, (x, p) in enumerate(zip(states, samples))]
