"""TOIL's domains in the Gymnasium ecosystem (docs/interop.md); needs the `interop` extra.

`import toil.envs` registers one environment per domain config (conf/domain/*.yaml) and
setting (conf/setting/*.yaml), `toil/<domain>-<setting>-v0`; `gymnasium.make(id, overrides=[...], instances=None)`
composes the project's config with those Hydra overrides (an experiment, domain keys) and builds
a `ToilEnv` (toil/envs/env.py). `instances="dev"` or `"final"`: episodes run the config's test
instances in order, the very tasks every benchmark row is scored on; None: fresh tasks from the
stream, seeded by `reset(seed=...)`.
`GeneratorPolicy` (toil/envs/policy.py): a trained generator as an SB3-shaped policy.
`toil.envs.minari_export.export_oracle_dataset`: a run's oracle answers as a Minari dataset.
"""

from __future__ import annotations

import gymnasium as gym

from toil.cli import CONF_DIR
from toil.envs.env import ToilEnv, action_box, env_id
from toil.envs.policy import GeneratorPolicy

__all__ = ["ToilEnv", "GeneratorPolicy", "action_box", "compose_config", "env_id", "env_ids", "make_env",
           "env_from_config"]


def env_ids() -> list[str]:
    """Every registered id: each domain config with each setting."""
    settings = sorted(p.stem for p in (CONF_DIR / "setting").glob("*.yaml"))
    return [env_id(p.stem, s) for p in sorted((CONF_DIR / "domain").glob("*.yaml")) for s in settings]


def compose_config(domain: str, setting: str, overrides=()):
    """The project's config for this domain and setting, with Hydra overrides."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    args = [f"domain={domain}", f"setting={setting}", *map(str, overrides)]
    if GlobalHydra.instance().is_initialized():  # inside a Hydra app (or a test's compose)
        return compose("config", overrides=args)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=args)


def env_from_config(cfg, domain=None, instances: bool = False, **env_kwargs) -> ToilEnv:
    """The environment of a composed config (its domain built unless given): the stream, or with
    `instances` the config's test tasks (`toil.cli.make_tasks`: every row's instances)."""
    from toil.cli import build_domain, make_tasks

    domain = build_domain(cfg) if domain is None else domain
    tasks = make_tasks(domain, cfg)[2] if instances else None
    return ToilEnv(domain, cfg.setting, int(cfg.max_steps), tasks=tasks, **env_kwargs)


def make_env(domain: str, setting: str, overrides=(), instances: str | None = None, **env_kwargs) -> ToilEnv:
    """The entry point of every registered id (module docstring)."""
    from toil.errors import ConfigError

    if instances not in (None, "dev", "final"):
        raise ConfigError("instances", instances, "valid: None (the task stream), dev, final")
    extra = [] if instances is None else [f"instances={instances}"]
    cfg = compose_config(domain, setting, [*overrides, *extra])
    return env_from_config(cfg, instances=instances is not None, **env_kwargs)


for _id in env_ids():
    if _id not in gym.registry:
        _domain, _setting = _id[len("toil/"):-len("-v0")].rsplit("-", 1)
        gym.register(_id, entry_point="toil.envs:make_env", kwargs={"domain": _domain, "setting": _setting})
