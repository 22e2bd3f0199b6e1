"""scripts/check_rollouts.py: an outside replay of every verdict, importing nothing of ours.

The checker must import neither `toil` nor `domains` (a subprocess that forbids both runs it).
The hand (domain=manip): rebuild the domain's exact model from the MJCF template, replay the
stored knots bit for bit, judge them with its own judge, the hold after the goal included. The
quadrotor: its own RK4 and judge from the run's config, knot states to the bit. Both exit 1 on a
disagreement; a domain the checker does not serve is one line and exit 2.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import CHECKER, HAS_HAND, ROOT, check, needs_hand, run_script

if HAS_HAND:
    from domains.manip.domain import ManipDomain
    from domains.manip.model import CTRL, OBJ_POS, model_xml


def checker_module():
    spec = importlib.util.spec_from_file_location("check_rollouts_under_test", CHECKER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def tamper(run_dir: Path, out: Path, **changes) -> Path:
    """A copy of the run with some rollouts.npz arrays changed: name=(index, value)."""
    shutil.copytree(run_dir, out)
    data = dict(np.load(run_dir / "rollouts.npz", allow_pickle=False))
    for key, (i, value) in changes.items():
        data[key] = data[key].astype("<U32") if data[key].dtype.kind == "U" else data[key].copy()  # room for a longer name
        data[key][i] = value
    np.savez_compressed(out / "rollouts.npz", **data)
    return out


@pytest.fixture(scope="module")
def hand_run(tmp_path_factory):
    """experiment=manip_ci (3 training COMs, 3 test rollouts of at most 14 knots, short CMA-ES)."""
    run_dir = tmp_path_factory.mktemp("hand") / "run"
    out = run_script("train.py", "experiment=manip_ci", f"hydra.run.dir={run_dir}", timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return run_dir


@needs_hand
def test_the_checker_compiles_the_domains_own_model():
    """Same MJCF text as the domain for any instance (so the same compiled model and physics)."""
    cr = checker_module()
    domain = ManipDomain()
    template = cr.MJCF_TEMPLATE.read_text()
    for com, r, l in (([0.01, -0.005, 0.07], 0.035, 0.16), ([-0.02, 0.013, 0.001], 0.031, 0.13)):
        mine = cr.instance_mjcf(template, r, l, com, domain.mass, domain.goal, cr.HAND)
        assert mine == model_xml(r, l, com, domain.mass, domain.goal, domain.hand)
    other = cr.instance_mjcf(template, 0.035, 0.16, [0.0, 0.0, 0.08], domain.mass, domain.goal,
                             {**cr.HAND, "table_friction": 0.5})
    assert other != model_xml(0.035, 0.16, [0.0, 0.0, 0.08], domain.mass, domain.goal, domain.hand)


@pytest.mark.slow
@needs_hand
def test_the_checker_agrees_with_every_verdict_of_a_hand_run(hand_run):
    cfg = yaml.safe_load((hand_run / ".hydra" / "config.yaml").read_text())
    assert cfg["domain"]["hold_s"] == 1.0
    res = check(hand_run)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "3/3 verdicts agree" in res.stdout and "hold 1 s" in res.stdout
    assert "max knot state difference 0.00e+00" in res.stdout  # the replay is bit for bit


@pytest.mark.slow
@needs_hand
def test_a_tampered_verdict_or_control_is_caught(hand_run, tmp_path):
    z = np.load(hand_run / "rollouts.npz")
    i = 0
    flipped = "tipped" if z["success"][i] else "goal"
    bad = tamper(hand_run, tmp_path / "verdict", success=(i, not z["success"][i]), outcome=(i, flipped))
    res = check(bad)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "2/3 verdicts agree" in res.stdout and f"instance {i} disagrees" in res.stdout
    # the same success with another reason is a disagreement too
    other = "collision" if z["outcome"][i] != "collision" else "tipped"
    if not z["success"][i]:
        res = check(tamper(hand_run, tmp_path / "reason", outcome=(i, other)))
        assert res.returncode == 1 and f"outcome {z['outcome'][i]} vs stored {other}" in res.stdout, res.stdout
    # a stored control moved by 1 mm: the replayed knot states no longer match the stored ones
    u = z["controls"][i].copy()
    u[1, 0] += 1e-3
    res = check(tamper(hand_run, tmp_path / "control", controls=(i, u)))
    line = res.stdout.splitlines()[0]
    assert "max knot state difference 0.00e+00" not in line, res.stdout


def fake_hand_run(tmp_path: Path, domain: ManipDomain, config_hold_s) -> Path:
    """A run directory of three one-knot rollouts from a cylinder resting at the goal, as the
    domain judges them: the palm's last target is short of the cylinder (it stays: goal), just
    reaches it (the palm keeps moving during the hold and slides it off the goal), or sweeps
    through its upper part (tips it during the hold). At the knot's end (20 ms) nothing has
    touched the cylinder yet: each knot ends at the goal."""
    x = domain.x0.copy()
    x[OBJ_POS] = [*domain.goal, 0.0]
    p = np.array([0.0, 0.0, 0.02, domain.radius, domain.length])
    rows = {k: [] for k in ("states", "controls", "durations", "n_steps", "success", "outcome", "params")}
    for palm in ([0.12, 0.0, 0.175], [0.15, 0.0, 0.175], [0.3, 0.0, 0.2]):
        u = x[CTRL].copy()
        u[:3] = palm
        result = domain.step(x, u, 0.02, p)
        rows["states"].append(np.stack([x, result.next_state, result.next_state]))
        rows["controls"].append(np.stack([u, np.zeros_like(u)]))
        rows["durations"].append([0.02, 0.0])
        rows["n_steps"].append(1)
        rows["outcome"].append(result.status)
        rows["success"].append(result.status == "goal")
        rows["params"].append(p)
    run = tmp_path / f"hold{domain.hold_s:g}-config{config_hold_s}"
    (run / ".hydra").mkdir(parents=True)
    cfg = yaml.safe_load((ROOT / "conf" / "domain" / "manip.yaml").read_text())
    if config_hold_s is None:
        cfg.pop("hold_s")
    else:
        cfg["hold_s"] = config_hold_s
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"domain": cfg}))
    np.savez_compressed(run / "rollouts.npz", **{k: np.array(v) for k, v in rows.items()})
    return run


@needs_hand
def test_the_hold_decides_and_both_judges_apply_it(tmp_path):
    with_hold = fake_hand_run(tmp_path, ManipDomain(), 1.0)
    outcomes = np.load(with_hold / "rollouts.npz")["outcome"].tolist()
    assert outcomes == ["goal", "hold_unsettled", "hold_tipped"]
    res = check(with_hold)
    assert res.returncode == 0 and "3/3 verdicts agree" in res.stdout, res.stdout + res.stderr
    # the domain's plan judge and the same knot executed with no hold
    domain = ManipDomain()
    z = np.load(with_hold / "rollouts.npz")
    plan = [domain.judge_plan(z["states"][i, 0], z["controls"][i, :1], z["durations"][i, :1], z["params"][i])[0]
            for i in range(3)]
    assert plan == outcomes
    without = fake_hand_run(tmp_path, ManipDomain(hold_s=0.0), 0.0)
    assert np.load(without / "rollouts.npz")["outcome"].tolist() == ["goal"] * 3
    assert check(without).returncode == 0
    # verdicts given without the hold, checked under a config that asks for one: caught
    stale = tmp_path / "stale"
    shutil.copytree(without, stale)
    (stale / ".hydra" / "config.yaml").write_text((with_hold / ".hydra" / "config.yaml").read_text())
    res = check(stale)
    assert res.returncode == 1 and "1/3 verdicts agree" in res.stdout, res.stdout
    assert "instance 1 disagrees: success False vs stored True; outcome hold_unsettled vs stored goal" in res.stdout
    # a run from before the hold (no domain.hold_s in its config) is checked as it was judged: no hold
    old = fake_hand_run(tmp_path, ManipDomain(hold_s=0.0), None)
    res = check(old)
    assert res.returncode == 0 and "no domain.hold_s in the config" in res.stdout, res.stdout


@needs_hand
def test_hold_s_is_validated_like_the_other_domain_keys():
    from toil.errors import ConfigError

    for bad in (-0.5, "long", float("nan"), 11.0):
        with pytest.raises(ConfigError, match=r"domain\.hold_s"):
            ManipDomain(hold_s=bad)
    assert ManipDomain(hold_s=0.0).hold_steps() == 0 and ManipDomain().hold_steps() == 500


def test_an_unserved_domain_is_named(tmp_path):
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"domain": {"_target_": "domains.boat.Boat"}}))
    res = check(tmp_path)
    assert res.returncode == 2 and "'boat' is not served" in res.stderr and "airplane, manip, quadrotor, mjcf" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


# -- the quadrotor ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quad_run(tmp_path_factory):
    """A run directory as scripts/train.py writes one (the domain's config, rollouts.npz): two
    oracle plans executed on their own instance (successes) and the light body's plan flown by
    a heavy body (a failure)."""
    from domains.quadrotor.domain import QuadrotorDomain
    from domains.quadrotor.oracle import QuadrotorOracle
    from toil.domain import Task
    from toil.evaluation import save_rollouts
    from toil.rollout import plan_policy, rollout

    cfg = yaml.safe_load((ROOT / "conf" / "domain" / "quadrotor.yaml").read_text())
    domain = QuadrotorDomain(**{k: v for k, v in cfg.items() if k != "_target_"})
    oracle = QuadrotorOracle(domain)
    light, heavy = (Task(params=np.array(p), condition=np.array(p)) for p in ([0.6, 0.02, -1.0], [1.4, 0.03, 1.5]))
    plans = [oracle.solve(domain.x0, t) for t in (light, heavy)]
    assert all(plans)
    runs = [rollout(domain, plan_policy(plan.controls, plan.durations), task, 30)
            for plan, task in ((plans[0], light), (plans[1], heavy), (plans[0], heavy))]
    assert [r.success for r in runs] == [True, True, False]
    run_dir = tmp_path_factory.mktemp("quad") / "run"
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"domain": cfg}))
    save_rollouts(run_dir / "rollouts.npz", domain, runs)
    return run_dir


def test_the_checker_agrees_with_every_quadrotor_verdict(quad_run):
    res = check(quad_run)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "3/3 verdicts agree" in res.stdout and "outside check: 2 successes, stored: 2" in res.stdout
    assert "max knot state difference 0.00e+00" in res.stdout  # the same RK4, to the bit


def test_a_tampered_quadrotor_verdict_or_thrust_is_caught(quad_run, tmp_path):
    z = np.load(quad_run / "rollouts.npz")
    res = check(tamper(quad_run, tmp_path / "verdict", success=(2, True), outcome=(2, "goal")))
    assert res.returncode == 1 and "2/3 verdicts agree" in res.stdout and "instance 2 disagrees" in res.stdout
    u = z["controls"][0].copy()
    u[3] += [0.5, -0.5]  # a turn the stored states never made
    res = check(tamper(quad_run, tmp_path / "thrust", controls=(0, u)))
    assert "max knot state difference 0.00e+00" not in res.stdout.splitlines()[0], res.stdout
    other = "out_of_bounds" if z["outcome"][2] != "out_of_bounds" else "collision"
    res = check(tamper(quad_run, tmp_path / "other", outcome=(2, other)))
    assert res.returncode == 1 and f"vs stored {other}" in res.stdout, res.stdout


def test_a_quadrotor_config_without_a_judged_key_is_one_line(tmp_path):
    cfg = yaml.safe_load((ROOT / "conf" / "domain" / "quadrotor.yaml").read_text())
    cfg.pop("goal_radius")
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"domain": cfg}))
    res = check(tmp_path)
    assert res.returncode == 2 and "no 'goal_radius'" in res.stderr and len(res.stderr.strip().splitlines()) == 1
