import csv
import json
from pathlib import Path

from conftest import run_script


def fake_run(root: Path, num: int, overrides: list[str], success: float, calls: int):
    run = root / str(num)
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    seed = int([o for o in overrides if o.startswith("seed=")][0].split("=")[1])
    (run / "metrics.json").write_text(json.dumps({
        "seed": seed, "success_rate": success, "oracle_calls": calls, "n_controllers": calls,
        "generation_time_s": 0.001, "training_time_s": 3.0, "covered_step_fraction": 0.5}))


def test_seeds_are_pooled_per_configuration(tmp_path):
    fake_run(tmp_path, 0, ["learner=rf", "detector=mmd", "seed=0"], 1.0, 30)
    fake_run(tmp_path, 1, ["learner=rf", "detector=mmd", "seed=1"], 0.5, 40)
    fake_run(tmp_path, 2, ["learner=mlp", "detector=mmd", "seed=0"], 0.25, 30)
    (tmp_path / "not_a_run").mkdir()
    res = run_script("aggregate.py", str(tmp_path))
    assert res.returncode == 0, res.stderr
    out = res.stdout
    assert "detector=mmd learner=rf" in out and "0.75 ± 0.25" in out and "35.0 ± 5.0" in out
    rows = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert len(rows) == 2
    rf = [r for r in rows if "learner=rf" in r["configuration"]][0]
    assert rf["runs"] == "2" and float(rf["success_rate_mean"]) == 0.75 and float(rf["success_rate_min"]) == 0.5
    assert (tmp_path / "summary.md").read_text().startswith("| configuration")


def test_an_empty_directory_is_a_clear_error(tmp_path):
    res = run_script("aggregate.py", str(tmp_path))
    assert res.returncode == 2 and "no run directories" in res.stderr
