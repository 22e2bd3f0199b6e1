"""`ToilEnv`: one domain in one setting as a `gymnasium.Env` (docs/interop.md).

An episode is one task, as TOIL's own rollouts run it (toil/rollout.py):
- `reset` draws the task: alpha (and, in the partial setting, the observation o with alpha one
  of the posterior samples) from the task stream `sample_tasks(domain, setting, 1, np_random)`,
  with the domain's run-time disturbance drawn from the same generator where the domain has one
  on. Given `tasks`, episodes run those instead, in order (the benchmark's test instances).
- The observation is what a policy may see: `[state, condition]`, the condition being alpha in
  the observable setting and o in the partial one (never alpha there).
- The action is `[u..., dt]`, a control held for dt seconds, in the domain's box (`ControlBox`,
  else `ActionBox`); an action outside it is clipped to it, never refused.
- Each step is the domain's own `step` (`step_disturbed` with the task's shock row), so the
  verdict is the domain's judge: `terminated` when it ends the episode (the goal or a failure),
  `truncated` when `max_steps` steps ran out first (a "timeout", a failure as in TOIL).
- The reward is progress to the goal, `(d(s) - d(s')) / d(x0)` with d the domain's
  `goal_distance` (a straight run from the start to the goal sums to about 1), plus
  `goal_bonus` on reaching the goal and minus `failure_penalty` when the judge ends the episode
  in any failure (a collision, an invalid control, ...). A timeout has no penalty beyond the
  progress it did not make.
- `info` always holds `is_success` (the episode ended at the goal) and `outcome` (the judge's
  status, "timeout" at truncation, "running" before the end); the reset info holds `params`
  (the true alpha, for analysis only: never part of the observation) and `instance`.
"""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from omegaconf import DictConfig, OmegaConf

from toil.domain import ActionBox, ControlBox, GoalDistance, RunTimeDisturbances, Task
from toil.errors import ConfigError
from toil.rollout import start_state
from toil.settings import check_setting, sample_tasks
from toil.streams import FixedStream, fixed_rng


def env_id(domain: str, setting: str) -> str:
    """The registered id of a domain config's environment in a setting."""
    return f"toil/{domain}-{setting}-v0"


def action_box(domain) -> np.ndarray:
    """(2, du + 1): the [u..., dt] box of the domain's environment actions."""
    if isinstance(domain, ControlBox):
        return np.asarray(domain.control_box(), dtype=float)
    if isinstance(domain, ActionBox):
        return np.asarray(domain.action_box(), dtype=float)
    raise ConfigError("domain", domain.name, "has no control box (ControlBox or ActionBox, toil/domain.py): "
                                             "an environment needs one for its action space")


class ToilEnv(gym.Env):
    """One domain in one setting as an environment (module docstring).

    `domain`: a built domain; `setting`: the setting's config (`name`, and `n_samples` for
    partial); `max_steps`: the episode's step budget (the config's `max_steps`); `tasks`: fixed
    instances run in order (reset with `options={"instance": i}` picks one; `starts`, one state
    per task, replaces the start state: an oracle plan asked from mid-rollout); None draws from
    the stream.
    """

    metadata = {"render_modes": []}

    def __init__(self, domain, setting, max_steps: int, tasks: list[Task] | None = None,
                 starts: list | None = None, failure_penalty: float = 1.0, goal_bonus: float = 1.0):
        if not isinstance(domain, GoalDistance):
            raise ConfigError("domain", domain.name, "has no goal_distance (GoalDistance, toil/domain.py): "
                                                     "an environment's reward needs it")
        setting = setting if isinstance(setting, DictConfig) else OmegaConf.create(dict(setting))
        check_setting(domain, setting)
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ConfigError("max_steps", max_steps, "expected an integer >= 1")
        if tasks is not None and not len(tasks):
            raise ConfigError("tasks", tasks, "expected a non-empty list of tasks, or None (the task stream)")
        if starts is not None and (tasks is None or len(starts) != len(tasks)):
            raise ConfigError("starts", starts, "expected one start state per task")
        self.domain, self.setting, self.max_steps = domain, setting, int(max_steps)
        self.tasks = None if tasks is None else list(tasks)
        self.starts = None if starts is None else [np.asarray(s, dtype=float) for s in starts]
        self.failure_penalty, self.goal_bonus = float(failure_penalty), float(goal_bonus)
        self.box = action_box(domain)
        self.state_dim, self.control_dim = int(domain.state_dim), int(domain.control_dim)
        probe = self.tasks[0] if self.tasks else sample_tasks(domain, setting, 1, fixed_rng(FixedStream.ENV_PROBE))[0]
        self.condition_dim = len(np.atleast_1d(probe.condition))
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.state_dim + self.condition_dim,), np.float64)
        self.action_space = spaces.Box(self.box[0], self.box[1], dtype=np.float64)
        self.distance_scale = max(float(domain.goal_distance(domain.x0)), 1e-12)
        self._next_instance = 0
        self.task: Task | None = None
        self._state = None
        self._t = 0
        self._distance = 0.0
        self.instance = -1

    # -- what the policy sees and does --------------------------------------------------------
    def observation(self, state, condition) -> np.ndarray:
        return np.concatenate([np.asarray(state, dtype=np.float64), np.atleast_1d(np.asarray(condition, np.float64))])

    def split_observation(self, observation) -> tuple[np.ndarray, np.ndarray]:
        """(state, condition) of an observation (or a batch of them, along the last axis)."""
        obs = np.asarray(observation, dtype=float)
        return obs[..., :self.state_dim], obs[..., self.state_dim:]

    def control_of(self, action) -> tuple[np.ndarray, float]:
        """The (u, dt) an action holds: clipped to the box."""
        w = np.clip(np.asarray(action, dtype=float).reshape(self.control_dim + 1), self.box[0], self.box[1])
        return w[:self.control_dim], float(w[self.control_dim])

    # -- gymnasium --------------------------------------------------------------------------
    def _draw_task(self, options) -> Task:
        if self.tasks is None:
            task = sample_tasks(self.domain, self.setting, 1, self.np_random)[0]
            if isinstance(self.domain, RunTimeDisturbances) and self.domain.disturbance_level > 0:
                task = replace(task, disturbance=self.domain.draw_disturbance(self.np_random, self.max_steps))
            self.instance = -1
            return task
        index = options.get("instance") if options else None
        if index is None:
            index = self._next_instance
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(self.tasks):
            raise ConfigError("options.instance", index, f"expected an integer in [0, {len(self.tasks) - 1}]")
        self.instance = int(index)
        self._next_instance = (self.instance + 1) % len(self.tasks)
        return self.tasks[self.instance]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._next_instance = 0  # a seeded reset starts the fixed instances over
        self.task = self._draw_task(options)
        start = start_state(self.domain, self.task)
        if self.starts is not None:
            start = self.starts[self.instance]
        self._state, self._t = np.asarray(start, dtype=float).copy(), 0
        self._distance = float(self.domain.goal_distance(self._state))
        info = {"params": np.asarray(self.task.params, dtype=float).copy(), "instance": self.instance,
                "is_success": False, "outcome": "running"}
        return self.observation(self._state, self.task.condition), info

    def step(self, action):
        if self.task is None:
            raise RuntimeError("call reset() before step()")
        u, dt = self.control_of(action)
        disturbance = self.task.disturbance
        if disturbance is None:
            result = self.domain.step(self._state, u, dt, self.task.params)
        else:
            result = self.domain.step_disturbed(self._state, u, dt, self.task.params, disturbance.shocks[self._t])
        self._t += 1
        next_state = np.asarray(result.next_state, dtype=float)
        if np.all(np.isfinite(next_state)):  # an invalid step may leave no finite state: keep the last
            self._state = next_state
        distance = float(self.domain.goal_distance(self._state))
        reward = (self._distance - distance) / self.distance_scale
        self._distance = distance
        status = result.status
        terminated = status is not None
        truncated = not terminated and self._t >= self.max_steps
        if status == "goal":
            reward += self.goal_bonus
        elif terminated:
            reward -= self.failure_penalty
        outcome = status if terminated else ("timeout" if truncated else "running")
        info = {"is_success": status == "goal", "outcome": outcome}
        return self.observation(self._state, self.task.condition), float(reward), terminated, truncated, info
