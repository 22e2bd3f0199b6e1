"""Every config group option composes and instantiates (a renamed _target_ fails here); every
oracle is built with a domain it serves, and refused (one ConfigError, naming the valid
oracles) for a domain it does not, before it is built."""

import math
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from toil.cli import CONF_DIR, build_domain, instantiate_checked, validate_config
from toil.domain import Oracle
from toil.errors import ConfigError, check_keys, check_number
from toil.generator import ControllerSpec
from toil.parallel import check_oracle_serves, oracle_class, serves

GROUPS = {p.name: sorted(q.stem for q in p.glob("*.yaml")) for p in Path(CONF_DIR).iterdir() if p.is_dir()}
# tuned is picked by a domain and setting and task by domain=mjcf: test_config_schema composes each through them
CASES = [(g, o) for g, opts in sorted(GROUPS.items()) for o in opts if g not in ("oracle", "tuned", "task")]
DOMAINS = GROUPS["domain"]


def composed(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def oracle_target(option: str) -> str:
    return composed(f"oracle={option}").oracle._target_


_BUILT_DOMAINS = {}


def domain_named(name: str):
    if name not in _BUILT_DOMAINS:
        _BUILT_DOMAINS[name] = build_domain(composed(f"domain={name}"))
    return _BUILT_DOMAINS[name]


def served_domains(option: str) -> list[str]:
    cls = oracle_class({"_target_": oracle_target(option)})
    return [d for d in DOMAINS if serves(cls, domain_named(d))]


@pytest.mark.parametrize("group, option", CASES, ids=[f"{g}={o}" for g, o in CASES])
def test_every_option_composes_and_instantiates(group, option):
    cfg = composed(*(["domain=mjcf"] if group == "task" else []), f"{group}={option}")  # task: domain=mjcf's
    validate_config(cfg)
    domain = build_domain(cfg)
    spec = instantiate_checked(cfg.learner)
    assert isinstance(spec, ControllerSpec) and spec.name == cfg.learner.name


@pytest.mark.parametrize("option", GROUPS["oracle"])
def test_every_oracle_is_built_with_a_domain_it_serves(option):
    domains = served_domains(option)
    assert domains, f"oracle={option} serves none of the domains {DOMAINS}"
    cfg = composed(f"domain={domains[0]}", f"oracle={option}")
    validate_config(cfg)
    domain = build_domain(cfg)
    check_oracle_serves(option, OmegaConf.to_container(cfg.oracle, resolve=True), domain, CONF_DIR)
    oracle = instantiate_checked(cfg.oracle, domain=domain)
    assert isinstance(oracle, Oracle)


@pytest.mark.parametrize("domain_name", DOMAINS)
def test_each_domains_default_oracle_serves_it(domain_name):
    cfg = composed(f"domain={domain_name}")  # oracle: ${domain}
    assert serves(oracle_class(OmegaConf.to_container(cfg.oracle, resolve=True)), domain_named(domain_name))


@pytest.mark.parametrize("option", GROUPS["oracle"])
@pytest.mark.slow
def test_an_oracle_on_a_domain_it_does_not_serve_is_refused_naming_the_valid_ones(option):
    served = set(served_domains(option))
    others = [d for d in DOMAINS if d not in served]
    if not others:
        pytest.skip(f"oracle={option} serves every domain ({', '.join(DOMAINS)})")
    for name in others:
        cfg = composed(f"domain={name}", f"oracle={option}")
        with pytest.raises(ConfigError) as info:
            check_oracle_serves(option, OmegaConf.to_container(cfg.oracle, resolve=True), domain_named(name),
                                CONF_DIR)
        message = str(info.value)
        assert f"does not serve domain {domain_named(name).name}" in message and "\n" not in message
        valid = [o for o in GROUPS["oracle"] if name in served_domains(o)]
        assert valid and message.endswith(", ".join(valid))


def test_defaults_are_the_documented_ones():
    cfg = composed()
    assert (cfg.domain._target_.endswith("AirplaneDomain") and cfg.setting.name == "observable"
            and cfg.algo.name == "toil" and cfg.n_train == 30 and cfg.n_test == 50 and cfg.seed == 0)
    assert cfg.learner.name == "tvlqr"


@pytest.mark.parametrize("value, low, high, options, message", [
    (0.0, 0.0, math.inf, {"low_open": True}, "expected a positive number"),
    (-1, 0.0, math.inf, {}, "expected a non-negative number"),
    (1.0, 0.0, 1.0, {"high_open": True}, "expected a number in [0, 1)"),
    (0.0, 0.0, 1.0, {"low_open": True}, "expected a number in (0, 1]"),
    (0.1, 0.0, 0.05, {"unit": "m"}, "expected a number in [0, 0.05] m"),
    (3, 5.0, math.inf, {}, "expected a number >= 5"),
    (float("nan"), -math.inf, math.inf, {}, "expected a finite number"),
    (float("inf"), 0.0, math.inf, {}, "expected a non-negative number"),
    (True, 0.0, math.inf, {"low_open": True, "parse": True}, "expected a positive number"),  # a bool is no number
    ("0.5", 0.0, math.inf, {}, "expected a non-negative number"),  # a string only with parse
    ("x", 0.0, math.inf, {"parse": True}, "expected a non-negative number"),
])
def test_check_number_names_the_key_the_value_and_the_range(value, low, high, options, message):
    with pytest.raises(ConfigError) as info:
        check_number("domain.k", value, low, high, **options)
    assert str(info.value) == f"invalid domain.k={value!r}: {message}"


def test_check_number_returns_a_float_for_a_number_in_range():
    assert check_number("k", 1, 0.0, 1.0) == 1.0 and isinstance(check_number("k", 1, 0.0, 1.0), float)
    assert check_number("k", 0.0, 0.0, 1.0, high_open=True) == 0.0
    assert check_number("k", "0.25", 0.0, low_open=True, parse=True) == 0.25


def test_check_keys_names_the_unknown_key_or_the_mapping_and_the_valid_keys():
    assert check_keys("domain.disturbance", {"level": 1}, ["level", "wind_std"]) == {"level": 1}
    with pytest.raises(ConfigError, match=r"^invalid domain.disturbance.gust=2: unknown key; valid keys are level, "
                                          r"wind_std$"):
        check_keys("domain.disturbance", {"level": 1, "gust": 2}, ["level", "wind_std"])
    with pytest.raises(ConfigError, match=r"^invalid domain.disturbance=3: expected a mapping of level, wind_std$"):
        check_keys("domain.disturbance", 3, ["level", "wind_std"])
