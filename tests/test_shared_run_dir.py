"""A run directory from someone else builds only our code (toil/run_config.py).

Each reader of another's run directory is given a planted config whose `_target_` is
`shutil.copyfile` with two paths: it must stop with one line and exit 2, and the file must not
have been written. The plant is live: instantiated directly, it does write the file.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import yaml
from omegaconf import OmegaConf

from conftest import ROOT, check, one_error_line, run_script

PLANT = "shutil.copyfile"


def composed(*overrides) -> dict:
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return OmegaConf.to_container(compose("config", overrides=list(overrides)))


def planted_run(tmp_path, name="shared"):
    """A run directory whose config's domain is `shutil.copyfile(secret, written)`."""
    src, dst = tmp_path / "secret.txt", tmp_path / f"{name}-written.txt"
    src.write_text("copied by a planted config\n")
    cfg = composed("n_train=2", "n_val=1", "n_test=1")
    cfg["domain"] = {"_target_": PLANT, "_args_": [str(src), str(dst)]}
    run = tmp_path / name
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg))
    return run, src, dst


def test_the_plant_is_live(tmp_path):
    """Without the check, instantiating the planted domain writes the file (so the tests below can fail)."""
    from hydra.utils import instantiate

    run, _, dst = planted_run(tmp_path)
    instantiate(OmegaConf.load(run / ".hydra" / "config.yaml").domain)
    assert dst.read_text() == "copied by a planted config\n"


def test_evaluate_refuses_a_planted_target(tmp_path):
    run, _, dst = planted_run(tmp_path)
    line = one_error_line(run_script("evaluate.py", f"run_dir={run}", timeout=120))
    assert PLANT in line and "domain._target_" in line and "config.yaml" in line
    assert not dst.exists()


@pytest.mark.slow
def test_export_refuses_a_planted_target(tmp_path):
    pytest.importorskip("onnx")
    run, _, dst = planted_run(tmp_path)
    np.savez(run / "generator.npz", nothing=np.zeros(1))
    line = one_error_line(run_script("export.py", f"run_dir={run}", timeout=120))
    assert PLANT in line
    assert not dst.exists() and not (run / "generator.onnx").exists()


def test_resume_refuses_planted_overrides(tmp_path):
    src, dst = tmp_path / "secret.txt", tmp_path / "written.txt"
    src.write_text("x")
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(
        ["n_train=2", f"domain._target_={PLANT}", f"+domain._args_=[{src},{dst}]"]))
    line = one_error_line(run_script("train.py", f"resume={run}", timeout=120))
    assert PLANT in line and "overrides.yaml" in line
    assert not dst.exists() and not (run / "train.log").exists()


def test_resume_refuses_replayed_hydra_overrides(tmp_path):
    """Hydra builds its callbacks and launcher from `_target_`s of its own: a replayed run sets none."""
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(
        ["n_train=2", f"+hydra.callbacks.c._target_={PLANT}"]))
    line = one_error_line(run_script("train.py", f"resume={run}", timeout=120))
    assert "hydra.callbacks.c._target_" in line


def test_resume_of_a_file_that_is_not_overrides_is_one_line(tmp_path):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text("{a: [unclosed\n")
    assert "overrides.yaml" in one_error_line(run_script("train.py", f"resume={run}", timeout=120))


@pytest.mark.slow
def test_reuse_oracle_from_refuses_a_planted_target(tmp_path):
    other, _, dst = planted_run(tmp_path, "other")
    (other / "oracle").mkdir()
    out = run_script("train.py", f"hydra.run.dir={tmp_path / 'mine'}", "n_train=2", "n_val=1", "n_test=1",
                     f"reuse_oracle_from=[{other}]", timeout=180)
    assert out.returncode == 2, out.stderr[-2000:]
    assert PLANT in out.stderr and "Traceback" not in out.stderr
    assert not dst.exists()
    assert not (tmp_path / "mine" / "oracle").exists()  # stopped before any oracle call


def test_check_rollouts_refuses_a_planted_target(tmp_path):
    """The outside checker reads YAML with safe_load and builds no target at all: one line, exit 2."""
    run, _, dst = planted_run(tmp_path)
    np.savez(run / "rollouts.npz", success=np.zeros(1, bool))
    out = check(run)
    assert out.returncode == 2 and PLANT in out.stderr, out.stderr[-2000:]
    assert len([ln for ln in out.stderr.splitlines() if ln.strip()]) == 1
    assert not dst.exists()


def test_saved_run_config_refuses_a_planted_target(tmp_path):
    """scripts/push_lift.py and scripts/bench_generation.py read other runs through it too."""
    from toil.cli import saved_run_config
    from toil.run_config import UntrustedConfig

    run, _, dst = planted_run(tmp_path)
    with pytest.raises(UntrustedConfig, match="shutil.copyfile"):
        saved_run_config(run)
    assert not dst.exists()


def test_an_interpolated_or_nested_target_is_checked(tmp_path):
    from toil.run_config import UntrustedConfig, check_targets

    nested = OmegaConf.create({"learner": {"_target_": "toil.controllers.ControllerSpec",
                                           "regressor": {"_target_": "builtins.exec", "_args_": ["1"]}}})
    with pytest.raises(UntrustedConfig, match="learner.regressor._target_"):
        check_targets(nested, "x.yaml")
    interpolated = OmegaConf.create({"where": "shutil", "domain": {"_target_": "${where}.copyfile"}})
    with pytest.raises(UntrustedConfig, match="shutil.copyfile"):
        check_targets(interpolated, "x.yaml")
    check_targets(OmegaConf.create(composed()), "ours.yaml")  # every shipped config passes


def test_a_declared_plugin_is_trusted(monkeypatch):
    import importlib.metadata

    from toil.run_config import PLUGIN_GROUP, UntrustedConfig, check_targets

    cfg = OmegaConf.create({"domain": {"_target_": "my_robot.domain.Robot"}})
    with pytest.raises(UntrustedConfig):
        check_targets(cfg, "x.yaml")
    declared = importlib.metadata.EntryPoint("my_robot", "my_robot", PLUGIN_GROUP)
    real = importlib.metadata.entry_points
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda **kw: [declared] if kw.get("group") == PLUGIN_GROUP else real(**kw))
    check_targets(cfg, "x.yaml")
    with pytest.raises(UntrustedConfig):  # a prefix of the name is not the module
        check_targets(OmegaConf.create({"domain": {"_target_": "my_robotics.Evil"}}), "x.yaml")



def test_a_module_the_caller_names_is_trusted_and_only_it(monkeypatch):
    from toil.run_config import TRUSTED_MODULES_ENV, UntrustedConfig, check_targets

    cfg = OmegaConf.create({"oracle": {"_target_": "my_oracle.Solver"}})
    monkeypatch.delenv(TRUSTED_MODULES_ENV, raising=False)
    with pytest.raises(UntrustedConfig):
        check_targets(cfg, "x.yaml")
    monkeypatch.setenv(TRUSTED_MODULES_ENV, "other, my_oracle")
    check_targets(cfg, "x.yaml")
    with pytest.raises(UntrustedConfig, match="shutil.copyfile"):
        check_targets(OmegaConf.create({"domain": {"_target_": "shutil.copyfile"}}), "x.yaml")


def test_check_rollouts_on_a_damaged_rollouts_file_is_one_line(tmp_path):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(composed()))
    (run / "rollouts.npz").write_bytes(b"PK\x03\x04 cut short")
    out = check(run)
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(lines) == 1, out.stderr[-2000:]
    assert "rollouts.npz: unreadable or incomplete" in lines[0]
