"""Small end-to-end runs of the scripts, as a user runs them."""

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import run_script
import yaml

ROOT = Path(__file__).resolve().parent.parent
TINY = ["n_train=4", "n_test=4", "n_val=4"]


def run(script, *args, cwd=ROOT):
    return run_script(script, *args, timeout=600, cwd=cwd)


@pytest.fixture(scope="module")
def toil_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("toil_run")
    res = run("train.py", f"hydra.run.dir={out}", *TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


@pytest.mark.slow
def test_train_writes_the_output_contract(toil_run):
    m = json.loads((toil_run / "metrics.json").read_text())
    for key in ("algo", "domain", "setting", "learner", "success_rate", "n_test", "generation_time_s",
                "training_time_s", "oracle_calls", "n_controllers"):
        assert key in m
    assert m["algo"] == "toil" and m["n_test"] == 4 and m["oracle_calls"] >= 4
    assert (toil_run / ".hydra" / "config.yaml").is_file() and (toil_run / "generator.npz").is_file()
    z = np.load(toil_run / "rollouts.npz", allow_pickle=False)
    H = yaml.safe_load((toil_run / ".hydra" / "config.yaml").read_text())["max_steps"]
    assert z["states"].shape == (4, H + 1, 4) and z["controls"].shape == (4, H, 1)
    for key, shape in (("durations", (4, H)), ("speed", (4,)), ("gain", (4,)), ("success", (4,)),
                       ("selected", (4, H)), ("covered", (4, H))):
        assert z[key].shape == shape, key
    assert z["success"].mean() == pytest.approx(m["success_rate"])
    n = z["n_steps"]
    for i in range(4):  # padding after the episode ends has duration 0
        assert np.all(z["durations"][i, n[i]:] == 0) and np.all(z["durations"][i, :n[i]] > 0)
    assert len(list((toil_run / "oracle").glob("*.npz"))) == m["oracle_calls"] - m["oracle_failures"]


def test_the_log_shows_progress_and_which_policy_path_ran(toil_run):
    m = json.loads((toil_run / "metrics.json").read_text())
    assert m["policy_path"] == "compiled"  # the airplane's default: the full compiled step
    log = (toil_run / "train.log").read_text()
    for phase in ("oracle calls (initial): 0/4 (0%), elapsed", "oracle calls (initial): 4/4, done in",
                  "coverage pass 1: 4/4, done in", "evaluation rollouts (compiled path): 4/4, done in",
                  "policy path: compiled"):
        assert phase in log, phase


def test_default_run_directories_name_domain_setting_algo_and_learner(tmp_path):
    from toil.cli import check_overrides, claim_run_dir

    run_dir = check_overrides(["domain=manip", "setting=partial", "learner=rf"])
    assert run_dir.startswith("outputs/manip-partial-toil-rf/")
    pattern = f"hydra.run.dir={tmp_path}/${{hydra.runtime.choices.domain}}-${{setting.name}}-${{algo.name}}"
    run_dir = check_overrides(["algo=nearest", pattern])
    assert run_dir == f"{tmp_path}/airplane-observable-nearest"
    argv = claim_run_dir(["algo=nearest", pattern], run_dir)  # locked, and pinned for Hydra
    assert argv == ["algo=nearest", f"hydra.run.dir={run_dir}"] and (tmp_path / "airplane-observable-nearest").is_dir()


def test_every_algorithm_is_its_configs_target():
    from hydra import compose, initialize_config_dir

    from toil.cli import ALGORITHMS, CONF_DIR, algorithm_entry, validate_config
    from toil.errors import ConfigError

    assert set(ALGORITHMS) == {"toil", "trajopt", "supervised", "dagger", "nearest", "sb3"}
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for name in ALGORITHMS:
            cfg = compose("config", overrides=[f"algo={name}"])
            entry = algorithm_entry(cfg)
            assert entry.__module__ == f"toil.algorithms.{name}" and entry.__name__ == "run"
        cfg = compose("config", overrides=["algo=nearest", "algo._target_=toil.algorithms.nearest.missing"])
        with pytest.raises(ConfigError, match="algo._target_"):
            validate_config(cfg)


def test_outside_checker_agrees_with_every_verdict(toil_run):
    res = run("check_rollouts.py", str(toil_run))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "4/4 verdicts agree" in res.stdout


@pytest.mark.slow
def test_evaluate_reloads_the_generator(toil_run, tmp_path):
    res = run("evaluate.py", f"run_dir={toil_run}", "n_test=3", "seed=7", f"out_dir={tmp_path}")
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((tmp_path / "metrics.json").read_text())["n_test"] == 3
    # the same test seed reproduces the training run's own evaluation
    res = run("evaluate.py", f"run_dir={toil_run}", f"out_dir={tmp_path / 'same'}")
    a = np.load(toil_run / "rollouts.npz")
    b = np.load(tmp_path / "same" / "rollouts.npz")
    np.testing.assert_array_equal(a["states"], b["states"])


@pytest.mark.slow
def test_evaluate_rejects_tampered_and_truncated_generators(toil_run, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(toil_run, bad)
    data = (bad / "generator.npz").read_bytes()
    (bad / "generator.npz").write_bytes(data[: len(data) // 3])
    res = run("evaluate.py", f"run_dir={bad}")
    assert res.returncode == 2 and "truncated or corrupt" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_trajopt_runs_and_counts_online_calls(tmp_path):
    res = run("train.py", f"hydra.run.dir={tmp_path}", "algo=trajopt", "n_test=3")
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["algo"] == "trajopt" and m["online_oracle_calls"] == 3 and m["oracle_calls"] == 0
    assert m["policy_path"] == "online_oracle"
    assert "online oracle calls: 3/3, done in" in (tmp_path / "train.log").read_text()


@pytest.mark.parametrize("override, key", [
    ("domain.obstacles=[[0,0,3]]", "domain.obstacles[0]"),
    ("domain.obstacles=[[0,99,3]]", "domain.obstacles[0]"),
    ("domain.obstacles=[[5,50,-1]]", "domain.obstacles[0]"),
    ("domain.speed_range=[10,10]", "domain.speed_range"),
    ("learner=foo", "learner"),
    ("detector.bandwidth=-1", "detector.bandwidth"),
    ("n_train=0", "n_train"),
])
def test_bad_input_stops_before_any_oracle_call(tmp_path, override, key):
    res = run("train.py", f"hydra.run.dir={tmp_path}", override)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "oracle").exists()


@pytest.mark.slow
def test_unseen_layout_from_the_command_line_trains_and_succeeds(tmp_path):
    layout = ["domain.goal=[10,80]", "domain.goal_radius=3",
              "domain.obstacles=[[-1,15,3],[4,35,3.5],[9,58,3]]", "domain.speed_range=[8,20]"]
    res = run("train.py", f"hydra.run.dir={tmp_path}", "n_train=8", "n_test=10", "n_val=8", *layout)
    assert res.returncode == 0, res.stderr[-3000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["success_rate"] >= 0.8, m
