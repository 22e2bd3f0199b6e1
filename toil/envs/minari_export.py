"""A run's oracle answers as a Minari dataset (docs/interop.md); needs the `interop` extra.

One episode per saved plan (`RUN_DIR/oracle/NNNN.npz`, in call order; failures have no plan):
the environment (`ToilEnv`) is reset to the plan's own question (its start state, its task's
alpha and condition) and steps the plan's knots [u..., dt], so observations, rewards,
terminations and truncations are the environment's own on that plan. The episode's infos (one
row per observation, so row t sits beside observations[t]) hold `alpha` (the true dynamics
parameters the plan was asked for), `condition` (what a policy sees: alpha[observed] or the
observation o), `gain` (the TVLQR gain K_t of the knot that acts on observation t,
w_t = w*_t - K_t [x - x*_t; p - p*], zeros after the last knot) and `knot` (t). The
gains are those every TOIL local controller is built with (`toil.learners.tvlqr.tvlqr_gains`
with the setting's feedback parameters), computed again here from the plan.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from toil.domain import Task
from toil.envs.env import ToilEnv, env_id
from toil.errors import ConfigError


def oracle_plans(run_dir: Path) -> list[tuple[int, object, dict]]:
    """(call index, trajectory, event) of every plan the run's oracle returned, in call order."""
    from toil.oracle_store import load_saved_calls

    folder = Path(run_dir) / "oracle"
    if not folder.is_dir():
        raise ConfigError("run_dir", str(run_dir), "holds no oracle/ folder (a run whose algorithm calls the oracle)")
    saved = load_saved_calls(folder)
    plans = [(call, result, event) for call, (result, event) in sorted(saved.items()) if result]
    if not plans:
        raise ConfigError("run_dir", str(run_dir), "has no oracle plan saved in oracle/ (every call failed)")
    return plans


def _run_overrides(run_dir: Path) -> list[str]:
    from omegaconf import OmegaConf

    saved = Path(run_dir) / ".hydra" / "overrides.yaml"
    if not saved.is_file():
        return []
    return [str(o) for o in OmegaConf.load(saved) if not str(o).startswith(("hydra.", "resume=", "algo"))]


def export_oracle_dataset(run_dir, dataset_id: str | None = None, data_format: str = "arrow"):
    """The run's oracle plans as the Minari dataset `dataset_id` (default
    `toil/<domain>-<setting>/oracle-v0`), written under MINARI_DATASETS_PATH in `data_format` (Minari's
    "arrow", or "hdf5" with h5py installed); returns it."""
    import gymnasium as gym
    from minari import DataCollector

    import toil.envs  # noqa: F401  (the ids registered, so the dataset names its environment)
    from minari.data_collector.callbacks import StepDataCallback

    from toil.cli import build_domain, saved_run_config
    from toil.learners.tvlqr import tvlqr_gains
    from toil.settings import feedback_param_indices

    run_dir = Path(run_dir)
    cfg = saved_run_config(run_dir)
    if cfg is None:
        raise ConfigError("run_dir", str(run_dir), "holds no .hydra/config.yaml or config.yaml (not a run directory)")
    domain = build_domain(cfg)
    plans = oracle_plans(run_dir)
    feedback = feedback_param_indices(domain, cfg.setting.name)
    tasks = [Task(params=np.asarray(event["params"], float), condition=np.asarray(traj.condition, float))
             for _, traj, event in plans]
    starts = [np.asarray(event["x0"], float) for _, _, event in plans]
    gains = [np.asarray(tvlqr_gains(domain, traj, feedback), float) for _, traj, _ in plans]
    horizon = max(int(cfg.max_steps), max(len(traj.durations) for _, traj, _ in plans))
    env = ToilEnv(domain, cfg.setting, horizon, tasks=tasks, starts=starts)
    ident = env_id(domain.name, cfg.setting.name)
    if ident in gym.registry:  # recover_environment() gives this run's environment (the task stream)
        spec = gym.spec(ident)
        env.spec = replace(spec, kwargs={**spec.kwargs, "overrides": _run_overrides(run_dir)})
    width = gains[0].shape[1:]

    class OracleInfos(StepDataCallback):
        def __call__(self, env, **kwargs):
            data = super().__call__(env, **kwargs)
            i, t = env.unwrapped.instance, env.unwrapped._t
            data["info"] = {"alpha": np.asarray(tasks[i].params, float), "condition": np.asarray(tasks[i].condition, float),
                            "gain": gains[i][t] if t < len(gains[i]) else np.zeros(width), "knot": np.int64(t)}
            return data

    collector = DataCollector(env, step_data_callback=OracleInfos, record_infos=True, data_format=data_format)
    for i, (call, traj, _) in enumerate(plans):
        collector.reset(seed=int(call), options={"instance": i})
        for u, dt in zip(traj.controls, traj.durations):
            _, _, terminated, truncated, _ = collector.step(np.append(np.asarray(u, float), float(dt)))
            if terminated or truncated:
                break
    dataset_id = dataset_id or f"toil/{domain.name}-{cfg.setting.name}/oracle-v0"
    dataset = collector.create_dataset(dataset_id=dataset_id, algorithm_name=f"oracle ({cfg.oracle._target_})",
                                       description=f"the oracle plans of the TOIL run {run_dir} replayed in {ident} "
                                                   "(docs/interop.md)")
    collector.close()
    return dataset
