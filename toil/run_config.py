"""Configs read from a run directory: someone else's input, so they build only our own code.

A run directory travels (a shared resume, `reuse_oracle_from=`, the archives under
results/oracle-answers/), and its `.hydra/config.yaml` and `.hydra/overrides.yaml` are plain
text anyone can edit. `hydra.utils.instantiate` calls whatever `_target_` names, and Hydra's
own blocklist stops `os.system`, not `shutil.copyfile`. So every `_target_` in a config read
from a run directory must name something under `toil.`, `domains.`, or a module that an
installed plug-in declares in the `toil.plugins` entry-point group:

    [project.entry-points."toil.plugins"]
    my_robot = "my_robot_package"     # allows _target_: my_robot_package.<anything>

Code of your own that is no installed package (a module on your PYTHONPATH) is trusted where the
person running the command says so, never the directory: `TOIL_TRUSTED_MODULES=mod_a,mod_b`.

Anything else is refused before anything is built (`UntrustedConfig`, a ConfigError: one
line, exit 2). The files are YAML (OmegaConf), never pickle.
"""

from __future__ import annotations

from pathlib import Path

from toil.errors import ConfigError

PLUGIN_GROUP = "toil.plugins"
PROJECT_PACKAGES = ("toil", "domains")
TRUSTED_MODULES_ENV = "TOIL_TRUSTED_MODULES"  # the caller's own modules, comma-separated


class UntrustedConfig(ConfigError):
    """A config from a run directory names code outside the project and its declared plug-ins."""


def trusted_packages() -> tuple[str, ...]:
    """The top modules a saved config may name: ours, each declared plug-in's module, and the
    modules the caller names in TOIL_TRUSTED_MODULES."""
    import os
    from importlib.metadata import entry_points

    plugins = tuple(ep.module for ep in entry_points(group=PLUGIN_GROUP))
    own = tuple(m.strip() for m in os.environ.get(TRUSTED_MODULES_ENV, "").split(",") if m.strip())
    return PROJECT_PACKAGES + plugins + own


def _is_trusted(target: str, packages: tuple[str, ...]) -> bool:
    return any(target == p or target.startswith(p + ".") for p in packages)


def _targets(node, where: str):
    """(dotted key, value) of every `_target_` in a plain container."""
    if isinstance(node, dict):
        for key, value in node.items():
            here = f"{where}.{key}" if where else str(key)
            if key == "_target_":
                yield here, value
            else:
                yield from _targets(value, here)
    elif isinstance(node, (list, tuple)):
        for i, value in enumerate(node):
            yield from _targets(value, f"{where}[{i}]")


def check_targets(cfg, source) -> None:
    """Raise `UntrustedConfig` naming `source` (the file) and the first `_target_` that is not
    ours or a declared plug-in's. Checked resolved and unresolved (an interpolation may build a
    target); Hydra's own `hydra` node is left to Hydra."""
    from omegaconf import DictConfig, OmegaConf

    packages = trusted_packages()
    nodes = []
    if isinstance(cfg, DictConfig):
        if "hydra" in cfg:  # Hydra's own node resolves only inside a Hydra run: left to Hydra
            cfg = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
        try:  # resolved first: the message names the target as Hydra would call it
            nodes.append(OmegaConf.to_container(cfg, resolve=True))
        except Exception as exc:  # an interpolation that cannot be resolved: say so, build nothing
            raise UntrustedConfig(str(source), "...", f"cannot be resolved ({' '.join(str(exc).split())})") from None
        nodes.append(OmegaConf.to_container(cfg, resolve=False))
    else:
        nodes.append(cfg)
    for node in nodes:
        for key, target in _targets(node, ""):
            if not (isinstance(target, str) and _is_trusted(target, packages)):
                raise UntrustedConfig(
                    f"{source}: {key}", target,
                    f"a config from a run directory may only name code under {', '.join(p + '.' for p in packages)} "
                    f"or a plug-in declared in the {PLUGIN_GROUP!r} entry-point group; nothing was built")


def load_run_config(path) -> object:
    """A run directory's saved config (OmegaConf, YAML), its targets checked (`check_targets`)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(Path(path))
    check_targets(cfg, path)
    return cfg


def check_replayed_overrides(overrides, source) -> list[str]:
    """`resume=DIR` replays DIR/.hydra/overrides.yaml: plain strings, and none of them Hydra's
    own (`hydra.callbacks`, `hydra/launcher=...` build code of their own; train.py never
    records those there). The composed config's targets are checked after (`check_targets`)."""
    out = []
    for o in overrides:
        if not isinstance(o, str):
            raise UntrustedConfig(str(source), o, "expected a list of override strings")
        key = o.split("=", 1)[0].lstrip("+~")
        if o.startswith("hydra.run.dir="):  # the callers replace it with the directory resumed
            out.append(o)
            continue
        if key == "hydra" or key.startswith(("hydra.", "hydra/")):
            raise UntrustedConfig(f"{source}: {key}", o, "a replayed run may not set Hydra's own config; "
                                                         "nothing was built")
        out.append(o)
    return out
