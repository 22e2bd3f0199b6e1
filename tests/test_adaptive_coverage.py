"""The adaptive coverage loop (algo.coverage=adaptive, toil/coverage.py): its stopping rule,
the honesty of its certificate, its random streams, its config keys."""

from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from conftest import run_script
from toil.coverage import AdaptiveOptions, draw_fresh
from toil.streams import Stream
from toil.errors import ConfigError
from toil.stats import clopper_pearson_lower

ROOT = Path(__file__).resolve().parent.parent
OBSERVABLE = OmegaConf.create({"name": "observable"})


def options(**kw):
    base = {"target_success": 0.6, "max_oracle_calls": 20, "seed": 0, "setting": OBSERVABLE, "fresh_per_pass": 4}
    return AdaptiveOptions(**{**base, **kw})


def train(airplane, oracle, tmp_path, opts, n_train=3, bandwidth=0.4, n_val=4):
    from toil.algorithms.toil import train_toil
    from toil.generator import ControllerSpec
    from toil.oracle_store import OracleLedger

    ledger = OracleLedger(oracle, tmp_path / "oracle")
    spec = ControllerSpec(name="tvlqr", regressor=None, feedback=True)
    detector = OmegaConf.create({"_target_": "toil.detectors.GaussianMMD", "name": "mmd", "bandwidth": bandwidth})
    tasks = airplane.sample_tasks(n_train, np.random.default_rng([0, 0]))
    val = airplane.sample_tasks(n_val, np.random.default_rng([0, 1]))
    generator, report = train_toil(airplane, ledger, spec, detector, tasks, val, 40, 5,
                                   tuple(airplane.observed_param_indices), "adaptive", opts)
    return generator, report, ledger


@pytest.mark.slow
def test_reaches_the_target_stops_and_reports_an_honest_bound(airplane, oracle, tmp_path):
    from toil.rollout import generator_policy, rollout

    opts = options(target_success=0.6)
    generator, report, ledger = train(airplane, oracle, tmp_path, opts)
    a = report.adaptive
    assert a["target_reached"] and a["certified_success_lcb"] >= 0.6
    assert a["certified_success_lcb"] == pytest.approx(
        clopper_pearson_lower(a["certificate_n_success"], a["certificate_n_tasks"], a["certificate_level"]))
    k = len(a["certificates"])
    assert a["certificate_level"] == pytest.approx(1 - 0.05 / 2 ** k)
    assert a["certificate_stream"] == [0, Stream.CERTIFY, k]
    assert a["certificate_oracle_calls"] == ledger.calls  # no oracle call after the certificate
    assert ledger.calls <= opts.max_oracle_calls
    # the certificate is the final generator's: its tasks rolled out again give the same successes
    tasks = draw_fresh(airplane, opts, Stream.CERTIFY, k, a["certificate_n_tasks"])
    policy = generator_policy(generator)
    wins = sum(rollout(airplane, policy, t, 40).success for t in tasks)
    assert wins == a["certificate_n_success"]


def test_stops_at_the_budget_and_certifies_the_final_generator(airplane, oracle, tmp_path):
    # a bandwidth this small leaves almost every state uncovered, so a rollout that succeeds
    # through an uncovered state asks for a call: far more than the budget allows
    opts = options(target_success=0.99, max_oracle_calls=4, call_uncovered=True, n_certify=10)
    generator, report, ledger = train(airplane, oracle, tmp_path, opts, n_train=2, bandwidth=0.01)
    a = report.adaptive
    assert ledger.calls == 4 and a["hit_max_oracle_calls"]
    assert a["adaptive_calls_failure"] + a["adaptive_calls_uncovered"] == 2
    assert a["certificate_oracle_calls"] == 4 and len(generator) == 4 - a["adaptive_failed_calls"]
    assert not a["target_reached"]


def test_fresh_streams_are_their_own(airplane):
    """Exploration and certification tasks come from [seed, 5, pass] / [seed, 6, k]: never the
    test stream [test_seed, 2] (not even when seed == test_seed), nor each other."""
    from toil.settings import sample_tasks

    opts = options(seed=1)
    test = sample_tasks(airplane, OBSERVABLE, 50, np.random.default_rng([1, 2]))
    val = sample_tasks(airplane, OBSERVABLE, 50, np.random.default_rng([1, 1]))
    explore = draw_fresh(airplane, opts, Stream.EXPLORE, 0, 50)
    certify = draw_fresh(airplane, opts, Stream.CERTIFY, 1, 50)
    sets = [np.array([t.condition for t in ts]) for ts in (test, val, explore, certify)]
    for i in range(len(sets)):
        for j in range(i + 1, len(sets)):
            assert not np.isin(sets[i], sets[j]).any()
    again = draw_fresh(airplane, options(seed=1), Stream.EXPLORE, 0, 50)
    assert np.array_equal(sets[2], np.array([t.condition for t in again]))  # reproducible from seed alone
    other = draw_fresh(airplane, options(seed=2), Stream.EXPLORE, 0, 50)
    assert not np.isin(sets[2], np.array([t.condition for t in other])).any()


def test_partial_fresh_tasks_carry_posterior_samples(airplane):
    partial = OmegaConf.create({"name": "partial", "n_samples": 3})
    tasks = draw_fresh(airplane, options(setting=partial), Stream.EXPLORE, 0, 5)
    assert all(t.posterior_samples.shape == (3, len(t.params)) for t in tasks)
    assert all(any(np.array_equal(t.params, s) for s in t.posterior_samples) for t in tasks)


def test_auto_certificate_size_is_the_fewest_that_can_reach_the_target():
    opts = options(target_success=0.95)
    for k in (1, 2):
        n, level = opts.certify_size(k), opts.certificate_level(k)
        assert clopper_pearson_lower(n - 1, n, level) >= 0.95 > clopper_pearson_lower(n - 2, n - 1, level)
    assert options(n_certify=7).certify_size(3) == 7


def test_planned_certificate_size_follows_the_estimated_rate():
    from scipy import stats

    from toil.coverage import PLAN_PROBABILITY

    opts = options(target_success=0.9, max_certify=300)
    fewest = opts.fewest_certify(1)
    assert opts.certify_size(1, (17, 20)) == fewest  # Laplace estimate 18/22 is not above the target
    n = opts.certify_size(1, (30, 30))  # estimate 31/32
    assert fewest < n < 300

    def chance(n):  # of reaching the target on n tasks at the estimated rate
        need = next(s for s in range(n + 1) if clopper_pearson_lower(s, n, opts.certificate_level(1)) >= 0.9)
        return stats.binom.sf(need - 1, n, 31 / 32)
    assert chance(n) >= PLAN_PROBABILITY > max(chance(m) for m in range(fewest, n))
    assert opts.certify_size(1, (190, 205)) == 300  # just above the target: as many as allowed


@pytest.mark.parametrize("key, value", [
    ("target_success", 1.0), ("target_success", 0), ("target_success", "high"), ("confidence", 1.5),
    ("max_oracle_calls", 0), ("max_oracle_calls", 2.5), ("fresh_per_pass", -1), ("n_certify", 0), ("max_certify", 0),
    ("call_from", "middle"), ("call_uncovered", "yes"),
])
def test_bad_keys_are_config_errors(key, value):
    cfg = OmegaConf.create({"algo": {"name": "toil", key: value}, "seed": 0, "setting": OBSERVABLE})
    with pytest.raises(ConfigError, match=f"algo.{key}"):
        AdaptiveOptions.from_config(cfg)


def test_budget_below_the_initial_calls_is_refused():
    with pytest.raises(ConfigError, match="algo.max_oracle_calls=4.*n_train \\(5\\)"):
        options(max_oracle_calls=4).check_budget(5)


@pytest.mark.parametrize("override, key", [
    ("algo.call_from=nowhere", "algo.call_from"),
    ("algo.max_oracle_calls=3", "algo.max_oracle_calls"),
    ("algo.coverage=everywhere", "algo.coverage"),
    ("algo.fresh_per_pass=-2", "algo.fresh_per_pass"),
])
def test_validate_config_checks_the_adaptive_keys(override, key):
    from hydra import compose, initialize_config_dir

    from toil.cli import validate_config

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["n_train=5", "algo.coverage=adaptive", override])
    with pytest.raises(ConfigError, match=key):
        validate_config(cfg)


@pytest.mark.parametrize("override, key", [
    ("algo.target_success=1.2", "algo.target_success"),
])
def test_cli_bad_adaptive_keys_exit_2_in_one_line(tmp_path, override, key):
    res = run_script("train.py", f"hydra.run.dir={tmp_path}", "n_train=5", "algo.coverage=adaptive", override,
                     timeout=300)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "oracle").exists()


@pytest.mark.slow
def test_a_generator_a_later_phase_changed_is_certified_again(airplane, oracle, tmp_path):
    """With a start rating after the loop, the reported certificate is a new one, of the final
    generator (its tasks rolled out again with it give its successes), after the loop's own."""
    from toil.algorithms.toil import train_toil
    from toil.generator import ControllerSpec
    from toil.oracle_store import OracleLedger
    from toil.rollout import generator_policy, rollout
    from toil.start_rating import StartRatingOptions

    opts = options(target_success=0.6)
    ledger = OracleLedger(oracle, tmp_path / "oracle")
    spec = ControllerSpec(name="tvlqr", regressor=None, feedback=True)
    detector = OmegaConf.create({"_target_": "toil.detectors.GaussianMMD", "name": "mmd", "bandwidth": 0.4,
                                 "sticky": True})
    tasks = airplane.sample_tasks(3, np.random.default_rng([0, 0]))
    val = airplane.sample_tasks(4, np.random.default_rng([0, 1]))
    rating = StartRatingOptions(tasks=3, seed=0, setting=OBSERVABLE)
    generator, report = train_toil(airplane, ledger, spec, detector, tasks, val, 40, 5,
                                   tuple(airplane.observed_param_indices), "adaptive", opts, start_rating=rating)
    a = report.adaptive
    assert generator.start_rating is not None and a["certificate_after_phases"] == ["start_rating"]
    k = len(a["certificates"])
    assert k >= 2 and a["certificate_stream"] == [0, Stream.CERTIFY, k]  # the loop's, then the final one
    assert a["certificate_level"] == pytest.approx(1 - 0.05 / 2 ** k)
    tasks = draw_fresh(airplane, opts, Stream.CERTIFY, k, a["certificate_n_tasks"])
    policy = generator_policy(generator)
    assert sum(rollout(airplane, policy, t, 40).success for t in tasks) == a["certificate_n_success"]
