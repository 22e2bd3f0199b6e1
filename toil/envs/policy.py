"""A trained generator as a policy in Stable-Baselines3's shape (docs/interop.md).

`GeneratorPolicy.predict(observation, state=None, episode_start=None, deterministic=True)` ->
(action, None), as SB3's `BasePolicy.predict`, so `stable_baselines3.common.evaluation.
evaluate_policy(policy, env)` scores TOIL on a `toil.envs` environment. Each environment index
of a batch runs its own episode of `toil.rollout.generator_policy` (a stateful selection rule's
memory, a start frame, recovery plans: all as TOIL's own rollouts), started afresh where
`episode_start` is true (a vectorized environment's done flags, as `evaluate_policy` passes
them); without `episode_start`, the first call starts every episode. The generator is
deterministic: `deterministic` changes nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toil.rollout import generator_policy


class GeneratorPolicy:
    """`predict` over observations `[state, condition]` of a generator's domain."""

    def __init__(self, generator):
        self.generator = generator
        self.state_dim = int(generator.domain.state_dim)
        self._episodes: list = []  # per environment index: [policy, step]

    @classmethod
    def load(cls, run_dir) -> "GeneratorPolicy":
        """The generator a train.py run saved (`RUN_DIR/generator.npz`), on the domain of its config."""
        from toil.cli import build_domain, saved_run_config
        from toil.errors import ConfigError
        from toil.generator import TrajectoryGenerator

        cfg = saved_run_config(Path(run_dir))
        if cfg is None:
            raise ConfigError("run_dir", str(run_dir), "holds no .hydra/config.yaml or config.yaml (not a run directory)")
        return cls(TrajectoryGenerator.load(Path(run_dir) / "generator.npz", build_domain(cfg)))

    def reset(self):
        """Forget every episode in progress."""
        self._episodes = []

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(observation, dtype=float)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        starts = np.ones(len(batch), bool) if episode_start is None else np.asarray(episode_start, bool).reshape(-1)
        if episode_start is None and len(self._episodes) == len(batch):
            starts[:] = False  # no flags: the episodes in progress go on
        if len(self._episodes) != len(batch):
            self._episodes = [None] * len(batch)
            starts[:] = True
        actions = []
        for i, row in enumerate(batch):
            if starts[i] or self._episodes[i] is None:
                self._episodes[i] = [generator_policy(self.generator), 0]
            policy, step = self._episodes[i]
            u, dt, _ = policy(row[:self.state_dim], row[self.state_dim:], step)
            self._episodes[i][1] = step + 1
            actions.append(np.append(np.asarray(u, dtype=float).reshape(-1), float(dt)))
        actions = np.stack(actions)
        return (actions[0] if single else actions), None
