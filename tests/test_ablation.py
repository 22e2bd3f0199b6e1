"""scripts/ablation.py: TOIL's defaults with one part changed per row, at tiny sizes."""

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from conftest import load_script, run_script
from toil.stats import mcnemar_exact, wilson_interval

ROOT = Path(__file__).resolve().parent.parent


def run(*args, timeout=300):
    return run_script("ablation.py", *args, timeout=timeout)


def load():
    return load_script("ablation.py")


@pytest.mark.slow
def test_ablation_writes_one_row_per_part_and_skips_rows_equal_to_toil(tmp_path):
    res = run(f"hydra.run.dir={tmp_path}", "ablation_rows=[no_feedback,toil,no_coverage,paper_selection,learner_tvlqr,nearest]",
              "n_train=3", "n_test=3", "n_val=3", "max_steps=25")
    assert res.returncode == 0, res.stderr[-3000:]
    progress = [ln for ln in res.stdout.splitlines() if ln.startswith("[") and "/4] " in ln]
    assert len(progress) == 4 and progress[-1].startswith("[4/4]") and all("elapsed" in ln for ln in progress)
    rows = json.loads((tmp_path / "ablation.json").read_text())
    # toil first (the reference); on the airplane the paper's rule and tvlqr are the defaults: not run
    assert [r["name"] for r in rows] == ["toil", "no_feedback", "no_coverage", "nearest"]
    by = {r["name"]: r for r in rows}
    assert by["no_feedback"]["overrides"] == ["learner.feedback=false"] and by["toil"]["overrides"] == []
    assert [r["algo"] for r in rows] == ["toil", "toil", "toil", "nearest"]
    for r in rows:
        for key in ("name", "algo", "overrides", "success_rate", "success_ci", "n_success", "n_test", "test_seed",
                    "oracle_calls", "generation_time_s", "generation_time_median_s", "training_time_s",
                    "instance_success", "command"):
            assert key in r, (r["name"], key)
        assert r["n_test"] == len(r["instance_success"]) == 3 and r["test_seed"] == 1
        assert r["success_ci"] == pytest.approx(list(wilson_interval(r["n_success"], 3)))
        assert ("p_vs_toil" in r) == (r["name"] != "toil")
        if r["name"] != "toil":
            assert r["p_vs_toil"] == pytest.approx(mcnemar_exact(r["instance_success"], by["toil"]["instance_success"]))
        assert r["command"].startswith("python scripts/ablation.py")
    # each row really ran its variant
    cfg = OmegaConf.load(tmp_path / "no_feedback" / "config.yaml")
    assert cfg.learner.feedback is False and cfg.learner.name == "tvlqr"
    assert OmegaConf.load(tmp_path / "no_coverage" / "config.yaml").algo.max_passes == 0
    assert by["no_coverage"]["oracle_calls"] == 3 and by["no_coverage"]["coverage_oracle_calls"] == 0
    assert by["no_coverage"]["hit_max_passes"] is False  # the loop switched off was not cut short
    assert by["no_coverage"]["oracle_calls_reused"] == 3 and by["nearest"]["oracle_calls_reused"] == 3
    md = (tmp_path / "ablation.md").read_text()
    assert md.startswith("`python scripts/ablation.py") and "McNemar p vs toil" in md
    assert "`learner.feedback=false`" in md and "Not run:" in md and "paper_selection" in md and "learner_tvlqr" in md
    assert (tmp_path / "ablation.png").stat().st_size > 1000


def test_ablation_figure_has_one_bar_and_interval_per_row(tmp_path):
    ablation = load()
    rows = [{"name": n, "algo": a, "success_rate": k / 10, "success_ci": list(wilson_interval(k, 10)),
             "domain": "airplane", "setting": "observable", "test_seed": 1000, "n_test": 10}
            for n, a, k in (("toil", "toil", 9), ("no_feedback", "toil", 2), ("nearest", "nearest", 4))]
    ax = ablation.plot_ablation(rows, tmp_path / "ablation.png", "final")
    assert (tmp_path / "ablation.png").stat().st_size > 1000
    from matplotlib.container import BarContainer, ErrorbarContainer

    bars = next(c for c in ax.containers if isinstance(c, BarContainer))
    np.testing.assert_allclose([b.get_height() for b in bars], [0.9, 0.2, 0.4])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["toil", "no_feedback", "nearest"]
    errors = next(c for c in ax.containers if isinstance(c, ErrorbarContainer))
    segments = errors.lines[2][0].get_segments()  # the Wilson intervals
    np.testing.assert_allclose([s[:, 1] for s in segments], [wilson_interval(k, 10) for k in (9, 2, 4)])
    assert "final" in ax.get_title() and "test_seed=1000" in ax.get_title()


@pytest.mark.slow
def test_paper_selection_differs_from_toil_only_where_the_domain_has_selection_defaults():
    from hydra import initialize_config_dir

    from toil.benchmarking import compose_variant
    from toil.cli import CONF_DIR, build_domain

    ablation = load()
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        for common, skipped in ((["domain=airplane"], True), (["experiment=manip"], False),
                                (["setting=partial"], False)):
            toil_cfg = compose_variant(ablation.ROWS["toil"], common, [])
            domain = build_domain(toil_cfg)
            paper = compose_variant(ablation.ROWS["paper_selection"], common, [])
            assert (ablation.skip_reason(ablation.ROWS["paper_selection"], paper, toil_cfg, domain) is not None) == skipped
            assert ablation.effective_config(paper, domain)["detector"]["identify"] == "none"  # all of the paper's rule
            default_learner = ablation.ROWS[f"learner_{toil_cfg.learner.name}"]  # the default learner: the same config
            same = compose_variant(default_learner, common, [])
            assert ablation.skip_reason(default_learner, same, toil_cfg, domain) is not None
            feedback = compose_variant(ablation.ROWS["no_feedback"], common, [])
            assert ablation.skip_reason(ablation.ROWS["no_feedback"], feedback, toil_cfg, domain) is None


@pytest.mark.slow
def test_identify_rows_run_only_where_the_command_identifies():
    from hydra import initialize_config_dir

    from toil.benchmarking import compose_variant
    from toil.cli import CONF_DIR, build_domain

    ablation = load()
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        for common, identifies in ((["setting=partial", "detector.identify=none"], False), (["setting=partial"], True)):
            toil_cfg = compose_variant(ablation.ROWS["toil"], common, [])
            domain = build_domain(toil_cfg)
            none = compose_variant(ablation.ROWS["no_identify"], common, [])
            assert (ablation.skip_reason(ablation.ROWS["no_identify"], none, toil_cfg, domain) is None) == identifies
            plan = compose_variant(ablation.ROWS["identify_plan"], common, [])
            assert ablation.skip_reason(ablation.ROWS["identify_plan"], plan, toil_cfg, domain) is None
            assert ablation.effective_config(plan, domain)["detector"]["identify"] == "plan"


@pytest.mark.parametrize("args, message", [
    (["ablation_rows=[toil,foo]"], "ablation_rows"),
    (["algo=nearest"], "ablation_rows"),
])
@pytest.mark.slow
def test_ablation_rejects_bad_arguments_before_any_oracle_call(tmp_path, args, message):
    res = run(f"hydra.run.dir={tmp_path}", *args, timeout=120)
    assert res.returncode == 2 and message in res.stderr, res.stderr[-2000:]
    assert not (tmp_path / "toil").exists()
