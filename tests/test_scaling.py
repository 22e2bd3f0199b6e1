"""scripts/scaling.py: success, oracle calls and training time against the number of uncertain
parameters, at tiny sizes (k = 1, 2; 3 test instances)."""

import json
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from conftest import load_script, run_script
from toil.benchmarking import script_options
from toil.errors import ConfigError
from toil.stats import mcnemar_exact, wilson_interval

ROOT = Path(__file__).resolve().parent.parent


def run(*args, timeout=300):
    return run_script("scaling.py", *args, timeout=timeout)


def load():
    return load_script("scaling.py")


@pytest.mark.slow
def test_scaling_writes_one_row_per_k_and_algorithm(tmp_path):
    res = run(f"hydra.run.dir={tmp_path}", "scaling.ks=[1,2]", "scaling.algos=[toil,nearest]", "n_train=2",
              "n_test=3", "n_val=2", "algo.max_oracle_calls=3", "algo.fresh_per_pass=2", "algo.max_certify=20",
              "max_steps=30")
    assert res.returncode == 0, res.stderr[-3000:]
    progress = [ln for ln in res.stdout.splitlines() if ln.startswith("[") and "/4] " in ln]
    assert len(progress) == 4 and progress[-1].startswith("[4/4]") and all("elapsed" in ln for ln in progress)
    rows = json.loads((tmp_path / "scaling.json").read_text())
    assert [(r["k"], r["name"]) for r in rows] == [(1, "toil"), (1, "nearest"), (2, "toil"), (2, "nearest")]
    by = {(r["k"], r["name"]): r for r in rows}
    for r in rows:
        assert r["uncertain"] == ["speed", "gain", "wind_x", "wind_y", "drag"][:r["k"]]
        cfg = OmegaConf.load(tmp_path / f"k{r['k']}" / r["name"] / "config.yaml")
        assert list(cfg.domain.uncertain) == r["uncertain"]  # the row really ran with k uncertain parameters
        assert r["n_test"] == len(r["instance_success"]) == 3 and r["n_success"] == sum(r["instance_success"])
        assert r["success_ci"] == pytest.approx(list(wilson_interval(r["n_success"], 3)))
        assert r["command"].startswith("python scripts/scaling.py") and "scaling.ks=[1,2]" in r["command"]
        assert (tmp_path / f"k{r['k']}" / r["name"] / "rollouts.npz").is_file()
        toil = by[r["k"], "toil"]
        if r["name"] == "toil":
            assert cfg.algo.coverage == "adaptive" and r["p_vs_toil"] is None
            assert r["certified_success_lcb"] is not None and r["oracle_calls"] <= 3
        else:  # the table at TOIL's budget, paired against TOIL
            assert cfg.n_train == toil["oracle_calls"] == r["oracle_calls"]
            assert r["p_vs_toil"] == pytest.approx(mcnemar_exact(r["instance_success"], toil["instance_success"]))
            assert r["oracle_calls_reused"] >= 2  # TOIL's initial plans, the same questions
    assert by[1, "toil"]["calls_vs_k1"] == 1.0
    assert by[2, "toil"]["calls_vs_k1"] == pytest.approx(by[2, "toil"]["oracle_calls"] / by[1, "toil"]["oracle_calls"])
    md = (tmp_path / "scaling.md").read_text()
    assert md.startswith("`python scripts/scaling.py") and "| 2 | speed, gain | nearest |" in md
    assert (tmp_path / "scaling.png").stat().st_size > 1000


def test_scaling_figure_has_success_with_intervals_and_log_calls(tmp_path):
    scaling = load()
    rows = []
    for name, calls in (("toil", [5, 9, 20]), ("nearest", [5, 9, 20]), ("dagger", [80, 90, 120])):
        for k, c in zip((1, 2, 3), calls):
            n = 10 - k
            rows.append({"name": name, "k": k, "oracle_calls": c, "success_rate": n / 10, "training_time_s": 1.0 + k,
                         "success_ci": list(wilson_interval(n, 10)), "domain": "airplane", "setting": "observable",
                         "test_seed": 1000, "n_test": 10, "instances": "final"})
    fig_path = tmp_path / "scaling.png"
    scaling.plot(rows, fig_path)
    assert fig_path.stat().st_size > 1000


def test_scaling_options_are_checked():
    scaling = load()
    options, rest = script_options(["scaling.ks=[1,3]", "n_test=3"], "scaling", scaling.DEFAULTS)
    assert rest == ["n_test=3"] and scaling.check_options(options)["ks"] == [1, 3]
    assert scaling.check_options(dict(scaling.DEFAULTS))["ks"] == [1, 2, 3, 4, 5]  # null: every prefix
    with pytest.raises(ConfigError, match="scaling.size"):
        script_options(["scaling.size=3"], "scaling", scaling.DEFAULTS)
    for bad, key in ((["scaling.ks=[0]"], "scaling.ks"), (["scaling.ks=[6]"], "scaling.ks"),
                     (["scaling.ks=[1,1]"], "scaling.ks"), (["scaling.params=[]"], "scaling.params"),
                     (["scaling.params=[speed,speed]"], "scaling.params"), (["scaling.algos=[foo]"], "scaling.algos"),
                     (["scaling.algos=[nearest]"], "scaling.algos")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            scaling.check_options(script_options(bad, "scaling", scaling.DEFAULTS)[0])


@pytest.mark.parametrize("args, message", [
    (["scaling.ks=[9]"], "scaling.ks"),
    (["scaling.params=[speed,mass]", "scaling.ks=[2]"], "mass"),   # the domain judges the names
    (["domain.uncertain=[speed,gain]"], "domain.uncertain"),
    (["algo=toil"], "scaling.algos"),
    (["setting=partial"], "setting=partial"),
    (["domain=manip"], "domain.uncertain"),                        # a domain without the option
    (["detector.condition_weight=[1,0.1]", "scaling.ks=[2,3]"], "(3 here)"),  # fits k = 2 only
])
@pytest.mark.slow
def test_scaling_rejects_bad_arguments_before_any_oracle_call(tmp_path, args, message):
    res = run(f"hydra.run.dir={tmp_path}", *args, timeout=120)
    assert res.returncode == 2 and message in res.stderr, res.stderr[-2000:]
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "k1").exists()


def test_uncertain_prefix_override():
    scaling = load()
    params = ["speed", "gain", "wind_x"]
    assert scaling.uncertain_override(params, 2) == "domain.uncertain=[speed,gain]"
    names = [v.name for v in scaling.row_variants(1, params, ["toil", "nearest", "dagger"], 7)]
    assert names == ["toil", "nearest", "dagger"]
    assert "n_train=7" in scaling.row_variants(1, params, ["nearest"], 7)[0].overrides
    assert np.all([scaling.uncertain_override(params, 1) in v.overrides
                   for v in scaling.row_variants(1, params, ["toil", "nearest", "dagger"], 7)])


@pytest.mark.parametrize("k", [2, 5])
def test_more_airplane_tasks_extend_fewer_at_every_k(k):
    """The table at TOIL's budget (more training tasks) reuses TOIL's initial answers only if the
    first tasks do not depend on how many are drawn."""
    from domains.airplane.domain import AirplaneDomain

    domain = AirplaneDomain(uncertain=["speed", "gain", "wind_x", "wind_y", "drag"][:k])
    few, more = (domain.sample_tasks(n, np.random.default_rng(3)) for n in (2, 7))
    for a, b in zip(few, more):
        np.testing.assert_array_equal(a.params, b.params)
        np.testing.assert_array_equal(a.condition, b.condition)
