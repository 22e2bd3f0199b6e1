"""scripts/budget.py: success against oracle calls, at tiny sizes (a 2-point grid, 3 test instances)."""

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from conftest import load_script, run_script
from toil.stats import mcnemar_exact, wilson_interval

ROOT = Path(__file__).resolve().parent.parent
ROW_KEYS = ("algo", "n_train", "oracle_calls", "success_rate", "success_ci", "n_success", "n_test", "test_seed",
            "p_vs_toil", "training_time_s", "command", "instance_success")


def run(*args, timeout=300):
    return run_script("budget.py", *args, timeout=timeout)


def load():
    return load_script("budget.py")


@pytest.mark.slow
def test_budget_writes_one_row_per_algorithm_and_budget(tmp_path):
    res = run(f"hydra.run.dir={tmp_path}", "budget_grid=[1,2]", "budget_algos=[toil,toil_no_coverage,nearest,dagger]",
              "budget_dagger_max_n_train=1", "algo.iterations=1", "n_test=3", "n_val=3", "max_steps=25")
    assert res.returncode == 0, res.stderr[-3000:]
    # one progress line per finished row, with count/total and the elapsed time
    progress = [ln for ln in res.stdout.splitlines() if ln.startswith("[") and "/7] " in ln]
    assert len(progress) == 7 and progress[-1].startswith("[7/7]") and all("elapsed" in ln for ln in progress)
    rows = json.loads((tmp_path / "budget.json").read_text())
    assert [(r["algo"], r["n_train"]) for r in rows] == [
        ("toil", 1), ("toil_no_coverage", 1), ("nearest", 1), ("dagger", 1),
        ("toil", 2), ("toil_no_coverage", 2), ("nearest", 2)]  # dagger above budget_dagger_max_n_train left out
    by = {(r["algo"], r["n_train"]): r for r in rows}
    for r in rows:
        for key in ROW_KEYS:
            assert key in r, (r["algo"], key)
        assert r["n_test"] == len(r["instance_success"]) == 3 and r["test_seed"] == 1
        assert r["n_success"] == sum(r["instance_success"]) and r["success_rate"] == r["n_success"] / 3
        assert r["success_ci"] == pytest.approx(list(wilson_interval(r["n_success"], 3)))
        assert r["command"].startswith("python scripts/budget.py") and "budget_grid=[1,2]" in r["command"]
        assert (tmp_path / r["algo"] / f"n_train_{r['n_train']}" / "rollouts.npz").is_file()
        ref = by["toil", r["n_train"]]
        if r["algo"] == "toil":
            assert r["p_vs_toil"] is None
        else:  # McNemar against the toil row of the same budget, on the same instances
            assert r["p_vs_toil"] == pytest.approx(mcnemar_exact(r["instance_success"], ref["instance_success"]))
    for k in (1, 2):
        assert OmegaConf.load(tmp_path / "toil_no_coverage" / f"n_train_{k}" / "config.yaml").algo.max_passes == 0
        assert OmegaConf.load(tmp_path / "toil" / f"n_train_{k}" / "config.yaml").n_train == k
        assert by["toil_no_coverage", k]["oracle_calls"] == k and by["toil_no_coverage", k]["coverage_oracle_calls"] == 0
        assert by["nearest", k]["oracle_calls"] == k
        assert by["toil", k]["oracle_calls"] == k + by["toil", k]["coverage_oracle_calls"]
        # the same initial questions as toil's: answered from its saved calls, their time charged
        assert by["toil_no_coverage", k]["oracle_calls_reused"] == k
    assert by["toil", 2]["oracle_calls_reused"] >= 1  # the first training task is the same at n_train=1 and 2
    dagger = by["dagger", 1]
    assert dagger["dagger_iterations"] == 1 and dagger["oracle_calls"] > 1  # algo.iterations reached DAgger; labels counted
    md = (tmp_path / "budget.md").read_text()
    assert md.startswith("`python scripts/budget.py") and "McNemar p vs TOIL" in md and "toil_no_coverage" in md
    assert "Not run: dagger at n_train > 1" in md
    assert (tmp_path / "budget.png").stat().st_size > 1000


def test_budget_figure_is_log_x_with_one_line_and_interval_per_algorithm(tmp_path):
    budget = load()
    rows = []
    for name, calls in (("toil", [1, 3, 12]), ("nearest", [1, 2, 5])):
        for k, c in zip((1, 2, 5), calls):
            outcome = [1] * k + [0] * (10 - k)
            rows.append({"algo": name, "n_train": k, "oracle_calls": c, "success_rate": k / 10,
                         "success_ci": list(wilson_interval(k, 10)), "domain": "airplane", "setting": "observable",
                         "test_seed": 1000, "n_test": 10, "instance_success": outcome})
    ax = budget.plot_budget(rows, tmp_path / "budget.png", "final")
    assert (tmp_path / "budget.png").stat().st_size > 1000
    assert ax.get_xscale() == "log"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["toil", "nearest"]
    assert "airplane" in ax.get_title() and "final" in ax.get_title() and "test_seed=1000" in ax.get_title()
    assert len(ax.containers) == 2  # one error-bar line per algorithm
    toil = ax.containers[0]
    np.testing.assert_array_equal(toil.lines[0].get_xdata(), [1, 3, 12])  # x: oracle calls
    np.testing.assert_allclose(toil.lines[0].get_ydata(), [0.1, 0.2, 0.5])
    segments = toil.lines[2][0].get_segments()  # the interval bars: from the Wilson lower to upper bound
    np.testing.assert_allclose([s[:, 1] for s in segments], [wilson_interval(k, 10) for k in (1, 2, 5)])


@pytest.mark.parametrize("args, message", [
    (["n_train=5"], "budget_grid"),
    (["budget_algos=[toil,trajopt]"], "trajopt"),
    (["budget_algos=[toil,foo]"], "budget_algos"),
    (["budget_grid=[0,2]"], "budget_grid"),
    (["algo=toil"], "budget_algos"),
])
@pytest.mark.slow
def test_budget_rejects_bad_arguments_before_any_oracle_call(tmp_path, args, message):
    res = run(f"hydra.run.dir={tmp_path}", *args, timeout=120)
    assert res.returncode == 2 and message in res.stderr, res.stderr[-2000:]
    assert not (tmp_path / "toil").exists()
