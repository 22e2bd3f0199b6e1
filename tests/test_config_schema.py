"""The declared config records (toil/config_schema.py, domains/<name>/schema.py): every option in
conf/ has one and passes it, every record names exactly its target's parameters, an unknown key
(a `+key` too) stops the run with one line naming the nearest valid key, and a rejected run
leaves no run directory and imports nothing heavy."""

import inspect
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from conftest import one_error_line, run_script
from toil.cli import CONF_DIR
from toil.config_schema import DISCRIMINATORS, RUN_GROUPS, record_for, validate_run_config
from toil.errors import ConfigError

GROUPS = {p.name: sorted(q.stem for q in p.glob("*.yaml")) for p in Path(CONF_DIR).iterdir() if p.is_dir()}
# every option of every group, and each oracle with the domain it serves
OPTIONS = [[f"{g}={o}"] for g, opts in sorted(GROUPS.items()) for o in opts if g not in ("oracle", "domain", "task", "tuned")]
OPTIONS += [["domain=mjcf", f"task={t}"] for t in GROUPS.get("task", [])]  # domain=mjcf's task files
OPTIONS += [[f"domain={d}", f"oracle={o}"] for d, o in (("airplane", "airplane"), ("airplane", "casadi"),
                                                         ("airplane", "casadi_warm"), ("manip", "manip"),
                                                         ("manip", "cma"), ("quadrotor", "quadrotor"))]
OPTIONS += [["setting=partial", f"domain={d}"] for d in GROUPS["domain"]]
OPTIONS += [["log=rerun"], ["parallel=ray"], ["parallel=processes"]]
# each tuned default through the domain and setting that pick it, undisturbed and disturbed
OPTIONS += [[f"domain={t.rsplit('_', 1)[0]}", f"setting={t.rsplit('_', 1)[1]}", *level]
            for t in GROUPS["tuned"] for level in ([], ["domain.disturbance.level=1.5"])
            if not level or "disturbance:" in (Path(CONF_DIR) / "domain" / f"{t.rsplit('_', 1)[0]}.yaml").read_text()]


def composed(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_every_group_is_declared():
    # experiment and instances set keys; task is domain=mjcf's (its record checks it); tuned is picked by domain and setting
    assert set(RUN_GROUPS) == {g for g in GROUPS if g not in ("experiment", "instances", "task", "tuned")}


@pytest.mark.parametrize("overrides", OPTIONS, ids=[" ".join(o) for o in OPTIONS])
def test_every_option_has_a_record_and_passes_it(overrides):
    cfg = composed(*overrides)
    validate_run_config(cfg)
    for group in RUN_GROUPS:
        node = OmegaConf.to_container(cfg[group], resolve=True)
        assert record_for(group, node, group) is not None, f"{group}: {node.get(DISCRIMINATORS[group])} undeclared"


def _record_keys(group: str, node: dict) -> set:
    return {f.alias or n for n, f in record_for(group, node, group).model_fields.items()} - {"_target_"}


@pytest.mark.parametrize("overrides", OPTIONS, ids=[" ".join(o) for o in OPTIONS])
def test_each_record_names_exactly_its_targets_parameters(overrides):
    """A record that lacked a parameter would refuse a valid key; one with a key the target lacks
    would let a key through that the target then refuses (or ignores)."""
    from hydra.utils import get_class, get_method

    cfg = composed(*overrides)
    for group in ("domain", "oracle", "learner", "detector"):
        node = OmegaConf.to_container(cfg[group], resolve=True)
        target = node["_target_"]
        if group == "detector":
            params = set(get_class(target)._get_param_names())
            params |= {"name", "condition_weight", "sticky", "progress", "knot_query", "fallback", "identify",
                       "candidates"} & set(node)  # read by the selection rule and the bandwidth choice
            assert _record_keys(group, node) >= params and set(node) - {"_target_"} <= _record_keys(group, node)
            continue
        fn = get_method(target)
        signature = inspect.signature(fn)
        params = {n for n, p in signature.parameters.items() if p.kind is p.POSITIONAL_OR_KEYWORD and n != "domain"}
        if not params and group == "domain":  # `__init__(self, **config)`: built from its record itself
            continue
        if group == "learner" and any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values()):
            from dataclasses import fields

            from toil.controllers import ControllerSpec

            params |= {f.name for f in fields(ControllerSpec)}
        if group == "oracle" and any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values()):
            base = inspect.signature(fn.__mro__[1])  # the oracle it extends takes the rest
            params |= {n for n in base.parameters if n != "domain"}
        assert _record_keys(group, node) == params, (group, target)
    for key in ("learner.regressor", "algo.regressor"):
        node = OmegaConf.select(cfg, key)
        if node is not None:
            node = OmegaConf.to_container(node, resolve=True)
            params = set(inspect.signature(get_class(node["_target_"])).parameters)
            assert _record_keys("regressor", node) == params, key


@pytest.mark.parametrize("group", RUN_GROUPS)
def test_an_unknown_key_in_any_group_is_refused_naming_the_nearest(group):
    cfg = composed(f"+{group}.bogus_key=1")
    with pytest.raises(ConfigError, match=rf"^invalid {group}.bogus_key=1: unknown key; valid keys of {group} are "):
        validate_run_config(cfg)


@pytest.mark.parametrize("override, nearest", [
    ("+detector.bandwith=0.3", "detector.bandwidth"),
    ("+n_trian=3", "n_train"),
    ("+algo.recovery.draw=3", "algo.recovery.draws"),
    ("+domain.disturbance.levl=1", "domain.disturbance.level"),
    ("+oracle.n_knot=3", "oracle.n_knots"),
])
def test_a_misspelt_key_names_the_nearest_valid_one(override, nearest):
    with pytest.raises(ConfigError, match=rf"unknown key; did you mean {nearest}\? "):
        validate_run_config(composed(override))


@pytest.mark.parametrize("overrides, message", [
    (["detector.bandwidth=-1"], "invalid detector.bandwidth=-1: expected auto, median or a positive number"),
    (["n_train=0"], "invalid n_train=0: expected an integer >= 1"),
    (["n_train=true"], "invalid n_train=True: expected an integer >= 1"),  # a bool is no number
    (["n_train=2.0"], "invalid n_train=2.0: expected an integer >= 1"),
    (["algo.coverage=fast"], "invalid algo.coverage='fast': expected one of sequential, batched, adaptive"),
    (["algo.start_rating.level=-1"], "invalid algo.start_rating.level=-1: expected a number in [0, 100]"),
    (["domain.goal=[1,2,3]"], "invalid domain.goal=[1, 2, 3]: expected a list of 2 (a finite number each)"),
    (["domain=manip", "domain.selection.sticky=3"], "invalid domain.selection.sticky=3: expected true or false"),
    (["learner=rf", "learner.regressor.n_estimators=0"],
     "invalid learner.regressor.n_estimators=0: expected an integer >= 1"),
    (["setting=partial", "setting.n_samples=0"], "invalid setting.n_samples=0: expected an integer >= 1"),
])
def test_a_bad_value_names_the_key_the_value_and_what_is_valid(overrides, message):
    with pytest.raises(ConfigError) as info:
        validate_run_config(composed(*overrides))
    assert str(info.value) == message


@pytest.mark.parametrize("override, key", [
    ("+detector.bandwith=0.3", "did you mean detector.bandwidth?"),
    ("detector.bandwith=0.3", "did you mean detector.bandwidth?"),  # without `+`: named the same way
    ("+foo=1", "invalid foo=1: unknown key"),
    ("detector.bandwidth=-1", "invalid detector.bandwidth=-1"),
])
def test_a_rejected_run_leaves_no_run_directory(tmp_path, override, key):
    """Checked before the run directory is claimed: no outputs/, no .hydra/, lock or log."""
    res = run_script("train.py", override, cwd=tmp_path, timeout=120)
    assert key in one_error_line(res)
    res = run_script("train.py", f"hydra.run.dir={tmp_path / 'run'}", override, cwd=tmp_path, timeout=120)
    assert key in one_error_line(res)
    assert list(tmp_path.iterdir()) == [], list(tmp_path.rglob("*"))


def test_the_check_imports_nothing_heavy():
    """A bad value is answered before torch, casadi, mujoco, numba or ray are imported (each costs
    seconds), so the answer comes at once."""
    code = ("import sys, json\n"
            "from toil.cli import check_overrides\n"
            "try:\n    check_overrides(['domain=manip', 'oracle.popsize=1'])\nexcept SystemExit:\n    pass\n"
            "print(json.dumps(sorted(m for m in ('torch', 'casadi', 'mujoco', 'numba', 'ray', 'sklearn')"
            " if m in sys.modules)))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "invalid oracle.popsize=1: expected an integer >= 2" in res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1]) == []
