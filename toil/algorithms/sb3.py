"""`algo=sb3`: reinforcement learning from Stable-Baselines3 as a benchmark row (docs/interop.md).

The agent (`algo.agent`: PPO, SAC, or any SB3 algorithm by name) trains on the domain's
`toil.envs.ToilEnv`, with fresh tasks from the environment's own stream (SB3 seeds its own
generators and the environments, `seed` + their index, with `seed`: none of TOIL's streams),
actions rescaled to [-1, 1] (SB3's advice for Box actions), for `algo.total_timesteps`
environment steps, `algo.max_wall_s` seconds or `algo.max_cpu_s` seconds of this process's CPU
time (on a shared machine, the budget other loads do not shrink), whichever comes first. It never calls the
oracle. It is then scored like every other row: `toil.rollout.rollout` on the run's test tasks,
its deterministic action executed by the domain's own simulator and judge, so its verdicts are
the environment's and every row's.

RUN_DIR gets `training_curve.json` (every `algo.curve_every` steps: steps, wall time, episodes,
mean return and success over the last 100 training episodes), the agent `sb3_model.zip` and, with
`normalize`, its `vecnormalize.pkl` (both at every curve point, so a stop loses at most one
interval). metrics.json: `env_steps`, `env_episodes`, `training_time_s` (wall), `training_cpu_s`,
`sb3_stopped_by` (steps | wall | cpu), `sb3_hyperparameters` as run and where they come from.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from toil.errors import ConfigError

HYPERPARAMETER_SOURCE = ("rl-baselines3-zoo hyperparams/{agent}.yml mujoco-defaults (SB3 defaults; "
                         "PPO normalize: true; SAC learning_starts: 10000)")


def _imports():
    try:
        import gymnasium  # noqa: F401
        import stable_baselines3
    except ImportError as exc:
        raise ConfigError("algo", "sb3", f"needs the interop extra (pip install -e '.[interop]'): {exc}") from None
    return stable_baselines3


def agent_class(name):
    """The SB3 algorithm class called `name` (a ConfigError naming the valid ones)."""
    sb3 = _imports()
    from stable_baselines3.common.base_class import BaseAlgorithm

    valid = sorted(n for n in dir(sb3) if isinstance(getattr(sb3, n), type)
                   and issubclass(getattr(sb3, n), BaseAlgorithm))
    cls = getattr(sb3, str(name), None) if isinstance(name, str) else None
    if not (isinstance(cls, type) and issubclass(cls, BaseAlgorithm)):
        raise ConfigError("algo.agent", name, f"valid agents are {', '.join(valid)}")
    return cls


def _positive_int(cfg, key):
    value = OmegaConf.select(cfg, key)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(key, value, "expected an integer >= 1")
    return value


def _container(node):
    return {} if node is None else OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def hyperparameters(cfg) -> dict:
    """The agent's preset (conf/algo/sb3.yaml `presets`) with `algo.hyperparameters` over it."""
    presets, own = (_container(cfg.algo.get(key)) for key in ("presets", "hyperparameters"))
    if not isinstance(own, dict):
        raise ConfigError("algo.hyperparameters", own, "expected a mapping of SB3 constructor keys")
    merged = {**presets.get(str(cfg.algo.agent), {}), **own}
    if not isinstance(merged.get("normalize", False), bool):
        raise ConfigError("algo.hyperparameters.normalize", merged["normalize"], "expected true or false")
    return merged


def check_config(cfg):
    """Every key of the group, before the agent is built."""
    agent_class(cfg.algo.agent)
    for key in ("algo.total_timesteps", "algo.n_envs", "algo.curve_every", "algo.torch_threads"):
        _positive_int(cfg, key)
    wall = OmegaConf.select(cfg, "algo.max_wall_s")
    if isinstance(wall, bool) or not isinstance(wall, (int, float)) or not wall > 0:
        raise ConfigError("algo.max_wall_s", wall, "expected a number of seconds > 0")
    cpu = OmegaConf.select(cfg, "algo.max_cpu_s", default=None)
    if cpu is not None and (isinstance(cpu, bool) or not isinstance(cpu, (int, float)) or not cpu > 0):
        raise ConfigError("algo.max_cpu_s", cpu, "expected a number of seconds > 0, or null (no CPU-time budget)")
    return hyperparameters(cfg)


def training_monitor(*args, **kwargs):
    """The SB3 callback (defined here: SB3 is imported only when the row runs): training curve,
    checkpoints, progress, the wall budget and stop signals."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Monitor(BaseCallback):
        def __init__(self, run_dir: Path, total: int, every: int, max_wall_s: float, max_cpu_s, vecnorm):
            super().__init__()
            from toil.progress import Progress

            self.run_dir, self.every, self.max_wall_s, self.vecnorm = run_dir, every, max_wall_s, vecnorm
            self.max_cpu_s = float("inf") if max_cpu_s is None else float(max_cpu_s)
            self.cpu_started = time.process_time()
            self.curve: list[dict] = []
            self.episodes = 0
            self.stopped_by = "steps"
            self.progress = Progress("sb3 training", total=total, unit="steps")
            self.started = time.perf_counter()
            self._next_point, self._shown = every, 0

        def _on_step(self) -> bool:
            from toil import interrupt

            self.episodes += int(np.sum(self.locals.get("dones", 0)))
            steps = self.num_timesteps
            if steps - self._shown >= 1000:
                self.progress.advance(steps - self._shown, detail=self._detail())
                self._shown = steps
            if steps >= self._next_point:
                self._next_point += self.every
                self.point()
            if interrupt.requested() is not None:
                self.point()
                interrupt.check()  # everything up to here is saved
            if time.perf_counter() - self.started >= self.max_wall_s:
                self.stopped_by = "wall"
                return False
            if time.process_time() - self.cpu_started >= self.max_cpu_s:
                self.stopped_by = "cpu"
                return False
            return True

        def _detail(self) -> str:
            rate = self._success()
            return f"episodes {self.episodes}" + ("" if rate is None else f", recent success {rate:.2f}")

        def _success(self):
            buffer = self.model.ep_success_buffer
            return float(np.mean(buffer)) if len(buffer) else None

        def point(self):
            from toil.evaluation import save_json

            returns = [e["r"] for e in self.model.ep_info_buffer]
            self.curve.append({"env_steps": int(self.num_timesteps), "wall_s": time.perf_counter() - self.started,
                                   "cpu_s": time.process_time() - self.cpu_started,
                               "episodes": self.episodes,
                               "mean_return": float(np.mean(returns)) if returns else None,
                               "success_rate": self._success()})
            save_json(self.run_dir / "training_curve.json", {"window_episodes": 100, "points": self.curve})
            self.model.save(self.run_dir / "sb3_model.zip")
            if self.vecnorm is not None:
                self.vecnorm.save(str(self.run_dir / "vecnormalize.pkl"))

        def close(self):
            self.progress.advance(self.num_timesteps - self._shown, detail=self._detail())
            self.progress.close()

    return Monitor(*args, **kwargs)




def sb3_policy(model, env, rescale, vecnorm):
    """The trained agent as a rollout policy: its deterministic action on the (normalized)
    observation, mapped back to the box exactly as the training wrapper maps it."""
    def policy(state, condition, step):
        obs = env.observation(state, condition)
        if vecnorm is not None:
            obs = vecnorm.normalize_obs(obs[None])[0]
        action, _ = model.predict(obs, deterministic=True)
        u, dt = env.control_of(rescale.action(np.asarray(action, dtype=np.float64)))
        return u, dt, None
    return policy


def training_domain(ctx):
    """The domain the agent trains in: the run's, at `train_disturbance_level` where it has
    run-time disturbances (as every learner's training tasks meet them)."""
    from toil.domain import RunTimeDisturbances

    level = float(OmegaConf.select(ctx.cfg, "train_disturbance_level", default=0.0) or 0.0)
    return ctx.domain.at_disturbance_level(level) if isinstance(ctx.domain, RunTimeDisturbances) else ctx.domain


def run(ctx):
    """`algo=sb3`: (test rollouts, metrics, None)."""
    import torch

    hp = check_config(ctx.cfg)
    cls = agent_class(ctx.cfg.algo.agent)
    from gymnasium.wrappers import RescaleAction
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from toil.envs import ToilEnv
    from toil.progress import Progress
    from toil.rollout import rollout

    algo = ctx.cfg.algo
    torch.set_num_threads(int(algo.torch_threads))
    domain = training_domain(ctx)

    def make():
        return Monitor(RescaleAction(ToilEnv(domain, ctx.cfg.setting, int(ctx.cfg.max_steps)), -1.0, 1.0))

    venv = DummyVecEnv([make for _ in range(int(algo.n_envs))])
    kwargs = {k: v for k, v in hp.items() if k != "normalize"}
    vecnorm = None
    if hp.get("normalize", False):
        vecnorm = venv = VecNormalize(venv, gamma=float(kwargs.get("gamma", 0.99)))
    try:
        model = cls("MlpPolicy", venv, seed=int(ctx.cfg.seed), device="cpu", verbose=0, **kwargs)
    except (TypeError, ValueError, AssertionError) as exc:  # SB3's own checks name the key or the space
        raise ConfigError("algo.hyperparameters", hp, " ".join(str(exc).split()) or type(exc).__name__) from None
    monitor = training_monitor(Path(ctx.run_dir), int(algo.total_timesteps), int(algo.curve_every),
                               float(algo.max_wall_s), algo.get("max_cpu_s"), vecnorm)
    t0, cpu0 = time.perf_counter(), time.process_time()
    try:
        model.learn(total_timesteps=int(algo.total_timesteps), callback=monitor)
    finally:
        monitor.close()
    training_time, training_cpu = time.perf_counter() - t0, time.process_time() - cpu0
    monitor.point()  # the last point and the final agent
    if vecnorm is not None:
        vecnorm.training, vecnorm.norm_reward = False, False
    scorer = ToilEnv(ctx.domain, ctx.cfg.setting, int(ctx.cfg.max_steps))
    rescale = RescaleAction(scorer, -1.0, 1.0)
    policy = sb3_policy(model, scorer, rescale, vecnorm)
    rollouts = [rollout(ctx.domain, policy, task, ctx.cfg.max_steps)
                for task in Progress("evaluation rollouts (sb3 agent)", total=len(ctx.test_tasks)).iterate(ctx.test_tasks)]
    metrics = {"learner": None, "training_time_s": training_time, "training_cpu_s": training_cpu, "oracle_calls": 0, "oracle_failures": 0,
               "oracle_solve_time_s": 0.0, "n_controllers": 0, "policy_path": f"sb3_{str(algo.agent).lower()}",
               "sb3_agent": str(algo.agent), "env_steps": int(model.num_timesteps), "env_episodes": monitor.episodes,
               "sb3_stopped_by": monitor.stopped_by, "sb3_budget": {"total_timesteps": int(algo.total_timesteps),
                                                                    "max_wall_s": float(algo.max_wall_s),
                                                                    "max_cpu_s": algo.get("max_cpu_s")},
               "sb3_hyperparameters": hp,
               "sb3_hyperparameters_source": HYPERPARAMETER_SOURCE.format(agent=str(algo.agent).lower())
               if str(algo.agent) in _container(algo.get("presets")) else "stable-baselines3 defaults",
               "torch_threads": int(algo.torch_threads), "training_curve": "training_curve.json"}
    return rollouts, metrics, None
