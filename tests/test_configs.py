"""Every config group option composes and instantiates (a renamed _target_ fails here)."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from toil.cli import CONF_DIR, build_domain, instantiate_checked, validate_config
from toil.generator import ControllerSpec

GROUPS = {p.name: sorted(q.stem for q in p.glob("*.yaml")) for p in Path(CONF_DIR).iterdir() if p.is_dir()}
CASES = [(g, o) for g, opts in sorted(GROUPS.items()) for o in opts]


@pytest.mark.parametrize("group, option", CASES, ids=[f"{g}={o}" for g, o in CASES])
def test_every_option_composes_and_instantiates(group, option):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=[f"{group}={option}"])
    validate_config(cfg)
    domain = build_domain(cfg)
    spec = instantiate_checked(cfg.learner)
    assert isinstance(spec, ControllerSpec) and spec.name == cfg.learner.name
    if group == "oracle":
        oracle = instantiate_checked(cfg.oracle, domain=domain)
        assert hasattr(oracle, "solve")


def test_defaults_are_the_documented_ones():
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config")
    assert (cfg.domain._target_.endswith("AirplaneDomain") and cfg.setting.name == "observable"
            and cfg.algo.name == "toil" and cfg.n_train == 30 and cfg.n_test == 50 and cfg.seed == 0)
    assert cfg.learner.name == "tvlqr"
