"""Nothing lost, nothing unsafe: resume after SIGKILL, injected oracle faults, determinism,
tampered model files, and property tests for the config validators."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from domains.airplane.domain import AirplaneDomain
from toil.errors import ConfigError
from toil.generator import TrajectoryGenerator

ROOT = Path(__file__).resolve().parent.parent
TIMING_KEYS = {"training_time_s", "generation_time_s", "generation_time_median_s", "generation_time_max_s",
               "step_time_s", "oracle_solve_time_s", "oracle_build_time_s", "oracle_calls_replayed"}


def train(*args, **kw):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600, **kw)


def load_metrics(d):
    return json.loads((Path(d) / "metrics.json").read_text())


def same_controls(dir_a, dir_b, domain):
    a = TrajectoryGenerator.load(Path(dir_a) / "generator.npz", domain)
    b = TrajectoryGenerator.load(Path(dir_b) / "generator.npz", domain)
    assert len(a) == len(b)
    rng = np.random.default_rng(0)
    for _ in range(30):
        c = a.controllers[rng.integers(len(a))]
        state = c.trajectory.states[rng.integers(c.trajectory.n_knots)] + rng.normal(0, 0.5, 4)
        cond = c.trajectory.condition + rng.normal(0, 1.0, 1)
        ua, dta, sa = a.act(state, cond)
        ub, dtb, sb = b.act(state, cond)
        np.testing.assert_array_equal(ua, ub)
        assert dta == dtb and sa.index == sb.index


@pytest.mark.slow
def test_sigkill_then_resume_redoes_no_saved_oracle_call(tmp_path, airplane):
    args = ["n_train=14", "n_val=4", "n_test=4"]
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "train.py"), f"hydra.run.dir={killed}", *args],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((killed / "oracle").glob("*.npz"))) < 4 and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    saved = len(list((killed / "oracle").glob("*.npz")))
    assert 4 <= saved < 14, "the run must be killed part-way through its oracle calls"
    assert not (killed / "metrics.json").exists()
    res = train(f"resume={killed}")
    assert res.returncode == 0, res.stderr[-3000:]
    fresh = tmp_path / "fresh"
    assert train(f"hydra.run.dir={fresh}", *args).returncode == 0
    a, b = load_metrics(killed), load_metrics(fresh)
    assert a["oracle_calls"] == b["oracle_calls"] and a["oracle_calls_replayed"] >= saved
    assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {k: v for k, v in b.items() if k not in TIMING_KEYS}
    same_controls(killed, fresh, airplane)


@pytest.mark.slow
def test_resume_that_asks_different_questions_is_refused(tmp_path):
    run_dir = tmp_path / "run"
    assert train(f"hydra.run.dir={run_dir}", "n_train=3", "n_val=2", "n_test=2").returncode == 0
    overrides = run_dir / ".hydra" / "overrides.yaml"
    overrides.write_text(overrides.read_text().replace("n_train=3", "n_train=3\n- seed=5"))
    res = train(f"resume={run_dir}")
    assert res.returncode == 2 and "resume diverged at oracle call 0" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_resume_takes_no_other_arguments(tmp_path):
    res = train(f"resume={tmp_path}", "seed=3")
    assert res.returncode == 2 and "takes no other arguments" in res.stderr


@pytest.mark.slow
def test_injected_oracle_faults_are_counted_and_training_completes(tmp_path):
    # every 3rd call raises: the first call answered, so the errors are counted and the run goes on
    res = train(f"hydra.run.dir={tmp_path}", "n_train=7", "n_val=3", "n_test=3", "inject_oracle_failures=3")
    assert res.returncode == 0, res.stderr[-3000:]
    m = load_metrics(tmp_path)
    failures = [json.loads(x) for x in (tmp_path / "oracle" / "failures.jsonl").read_text().splitlines()]
    injected = [f for f in failures if "injected fault" in f["failure"]]
    assert len(injected) == m["oracle_calls"] // 3 and all(f["error"] == "RuntimeError" for f in injected)
    # an exception is an error, counted apart from "no plan found"
    assert m["oracle_errors"] == len(injected) and m["oracle_failures"] == len(failures) - len(injected)
    assert m["initial_oracle_failures"] == 2  # calls 3 and 6 of the 7 initial ones
    assert m["n_controllers"] == m["oracle_calls"] - m["oracle_failures"] - m["oracle_errors"]  # none becomes a controller


@pytest.mark.parametrize("algo", ["trajopt", "toil"])
@pytest.mark.slow
def test_an_oracle_that_raises_on_its_first_calls_stops_the_run_with_one_line_and_exit_2(tmp_path, algo):
    from toil.oracle_store import FATAL_FIRST_ERRORS

    res = train(f"hydra.run.dir={tmp_path}", f"algo={algo}", "n_train=5", "n_val=2", "n_test=5",
                "inject_oracle_failures=1")
    assert res.returncode == 2, res.stderr[-3000:]
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in res.stderr
    assert f"raised on each of its first {FATAL_FIRST_ERRORS} calls (RuntimeError: injected fault on call 0)" \
        in errors[0] and str(tmp_path / "oracle") in errors[0]
    assert not (tmp_path / "metrics.json").exists()
    # what was computed is on disk: the errors, each with its exception (solved again on resume)
    saved = [json.loads(x) for x in (tmp_path / "oracle" / "failures.jsonl").read_text().splitlines()]
    assert [e["call"] for e in saved] == list(range(FATAL_FIRST_ERRORS))
    assert all(e["error"] == "RuntimeError" for e in saved)


@pytest.mark.slow
def test_a_short_run_whose_every_call_raised_stops_too(tmp_path):
    res = train(f"hydra.run.dir={tmp_path}", "algo=trajopt", "n_test=1", "inject_oracle_failures=1")
    assert res.returncode == 2 and "raised on each of its first 1 calls" in res.stderr, res.stderr[-3000:]


def test_errors_are_solved_again_on_resume_and_never_reused(tmp_path, airplane, oracle):
    from toil.domain import Task
    from toil.oracle_store import OracleBroken, OracleLedger, load_saved_calls
    from toil.parallel import OracleFactory

    class Flaky:  # the real oracle, broken until it is fixed
        broken = True

        def solve(self, x0, task, rng=None):
            if self.broken:
                raise KeyError("u_max")
            return oracle.solve(x0, task)

    flaky = Flaky()
    tasks = [Task(np.array([v, 1.0]), np.array([v])) for v in (12.0, 14.0, 16.0)]
    ledger = OracleLedger(directory=tmp_path, factory=OracleFactory(None, None, oracle=flaky))
    with pytest.raises(OracleBroken, match=r"KeyError: 'u_max'"):
        for t in tasks:
            ledger.solve(airplane.x0, t, "initial")
    assert ledger.computed == 3 and load_saved_calls(tmp_path) == {}  # errors are not answers
    flaky.broken = False
    resumed = OracleLedger(directory=tmp_path, resume=True, factory=OracleFactory(None, None, oracle=flaky))
    results = [resumed.solve(airplane.x0, t, "initial") for t in tasks]
    assert all(results) and resumed.replayed == 0 and resumed.errors == 0


def test_an_error_after_an_answer_is_counted_not_fatal(tmp_path, airplane, oracle):
    from toil.domain import Task
    from toil.oracle_store import OracleLedger
    from toil.parallel import OracleFactory

    class SecondOnward:
        calls = 0

        def solve(self, x0, task, rng=None):
            self.calls += 1
            if self.calls > 1:
                raise FloatingPointError("nan in the NLP")
            return oracle.solve(x0, task)

    ledger = OracleLedger(factory=OracleFactory(None, None, oracle=SecondOnward()))
    results = [ledger.solve(airplane.x0, Task(np.array([v, 1.0]), np.array([v])), "initial")
               for v in (12.0, 13.0, 14.0, 15.0)]
    assert results[0] and not any(results[1:])
    assert ledger.errors == 3 and ledger.failures == 0 and "FloatingPointError" in results[1].reason
    ledger.check_not_broken(final=True)  # not every call raised


def test_per_call_time_limit_is_a_counted_failure(airplane):
    from domains.airplane.oracle import AirplaneOracle
    from toil.domain import Task

    oracle = AirplaneOracle(airplane, max_cpu_time=1e-4, n_retries=0)
    result = oracle.solve(airplane.x0, Task(np.array([10.0, 1.0]), np.array([10.0])))
    assert not result and "CpuTime" in result.reason


@pytest.mark.slow
def test_same_seed_gives_the_same_metrics_and_rollouts(tmp_path):
    runs = [tmp_path / "a", tmp_path / "b"]
    for d in runs:
        assert train(f"hydra.run.dir={d}", "n_train=4", "n_val=3", "n_test=4", "learner=rf").returncode == 0
    a, b = (load_metrics(d) for d in runs)
    assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {k: v for k, v in b.items() if k not in TIMING_KEYS}
    za, zb = (np.load(d / "rollouts.npz") for d in runs)
    assert set(za.files) == set(zb.files)
    for key in za.files:
        if key != "control_time_s":
            np.testing.assert_array_equal(za[key], zb[key], err_msg=key)


@pytest.mark.slow
def test_evaluate_rejects_a_tampered_generator(tmp_path):
    run_dir = tmp_path / "run"
    assert train(f"hydra.run.dir={run_dir}", "n_train=3", "n_val=2", "n_test=2").returncode == 0
    with np.load(run_dir / "generator.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["c1_controls"] = arrays["c1_controls"] + 0.1
    np.savez(run_dir / "generator.npz", **arrays)
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), f"run_dir={run_dir}"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "checksum mismatch" in res.stderr and "Traceback" not in res.stderr


def num(lo, hi):
    return st.one_of(st.floats(lo, hi), st.sampled_from([float("nan"), float("inf"), -float("inf")]))


coord = num(-200, 200)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(coord, coord, num(-5, 20)), max_size=5),
       st.tuples(num(-10, 40), num(-10, 40)),
       num(-3, 10), st.tuples(coord, coord))
def test_domain_validator_accepts_or_names_the_problem(obstacles, speed_range, goal_radius, goal):
    try:
        d = AirplaneDomain(obstacles=[list(o) for o in obstacles], speed_range=speed_range,
                           goal_radius=goal_radius, goal=goal)
    except ConfigError as exc:
        assert exc.key.startswith("domain.") and "\n" not in str(exc)
        return
    # accepted: the layout is usable
    assert 0 < d.speed_range[0] < d.speed_range[1] and d.goal_radius > 0
    for x, y, r in d.obstacles:
        assert r > 0 and np.hypot(*(d.x0[:2] - (x, y))) > r
        assert np.hypot(*(d.goal - (x, y))) > r + d.goal_radius


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["n_train", "n_test", "n_val", "max_steps", "seed"]),
       st.one_of(st.integers(-5, 5), st.floats(-2, 2), st.text(max_size=3), st.booleans()))
def test_config_validator_rejects_non_integers_and_out_of_range(key, value):
    from omegaconf import OmegaConf

    from toil.cli import validate_config

    base = {"n_train": 2, "n_test": 2, "n_val": 2, "max_steps": 5, "seed": 0, "test_seed": 0,
            "setting": {"name": "observable"}, "algo": {"name": "toil", "_target_": "toil.algorithms.toil.run", "max_passes": 1},
            "detector": {"bandwidth": "auto"}}
    base[key] = value
    cfg = OmegaConf.create(base)
    lo = 0 if key == "seed" else 1
    valid = isinstance(value, int) and not isinstance(value, bool) and value >= lo
    if valid:
        validate_config(cfg)
    else:
        with pytest.raises(ConfigError) as info:
            validate_config(cfg)
        assert info.value.key == key


def test_a_batch_interrupted_part_way_keeps_every_result_already_computed(tmp_path, airplane, oracle):
    from toil.oracle_store import CallSpec, OracleLedger, load_saved_calls

    class InterruptedOracle:  # the third solve is cut short, as by Ctrl-C
        n = 0

        def solve(self, x0, task, rng=None):
            self.n += 1
            if self.n == 3:
                raise KeyboardInterrupt
            return oracle.solve(x0, task)

    ledger = OracleLedger(InterruptedOracle(), tmp_path / "oracle")
    tasks = airplane.sample_tasks(4, np.random.default_rng(0))
    with pytest.raises(KeyboardInterrupt):
        ledger.solve_many([CallSpec(airplane.x0, t, "initial") for t in tasks])
    assert sorted(load_saved_calls(tmp_path / "oracle")) == [0, 1]


@pytest.mark.slow
def test_reuse_oracle_from_answers_identical_questions_and_charges_their_time(tmp_path, airplane):
    """An ablation reuses an earlier run's oracle answers: same calls, same result, time charged."""
    small = ["n_train=4", "n_val=2", "n_test=3", "algo.max_passes=1"]
    first, second = tmp_path / "first", tmp_path / "second"
    assert train(f"hydra.run.dir={first}", *small).returncode == 0
    res = train(f"hydra.run.dir={second}", *small, f"reuse_oracle_from=[{first}]")
    assert res.returncode == 0, res.stderr[-2000:]
    a, b = load_metrics(first), load_metrics(second)
    assert b["oracle_calls"] == a["oracle_calls"] and b["oracle_calls_reused"] == a["oracle_calls"]
    assert a["oracle_calls_reused"] == 0 and b["reused_oracle_time_s"] > 0
    assert b["training_time_s"] >= b["reused_oracle_time_s"]
    assert {k: v for k, v in a.items() if k not in TIMING_KEYS | {"oracle_calls_reused", "reused_oracle_time_s"}} == \
        {k: v for k, v in b.items() if k not in TIMING_KEYS | {"oracle_calls_reused", "reused_oracle_time_s"}}
    same_controls(first, second, airplane)
    assert len(list((second / "oracle").glob("*.npz"))) == len(list((first / "oracle").glob("*.npz")))
    bad = train(f"hydra.run.dir={tmp_path / 'bad'}", *small, f"reuse_oracle_from=[{tmp_path / 'nowhere'}]")
    assert bad.returncode == 2 and "reuse_oracle_from" in bad.stderr
    other = train(f"hydra.run.dir={tmp_path / 'other'}", *small, f"reuse_oracle_from=[{first}]", "oracle.n_knots=12")
    assert other.returncode == 2 and "oracle.n_knots" in other.stderr  # another oracle's answers are refused
