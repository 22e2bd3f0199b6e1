"""The same training whichever backend runs the oracle calls; dead workers are handled."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toil.domain import Task
from toil.parallel import OracleFactory, OracleRequest, ProcessBackend

ROOT = Path(__file__).resolve().parent.parent
VOLATILE = {"training_time_s", "generation_time_s", "generation_time_median_s", "generation_time_max_s",
            "step_time_s", "oracle_solve_time_s", "oracle_build_time_s", "parallel"}


def train(run_dir, *args):
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), f"hydra.run.dir={run_dir}", *args],
                         cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads((Path(run_dir) / "metrics.json").read_text())


@pytest.mark.slow
def test_serial_processes_and_ray_give_the_same_training(tmp_path):
    backends = ["serial", "processes"]
    try:
        import ray  # noqa: F401
        backends.append("ray")
    except ImportError:
        pass
    # a config whose coverage loop makes calls, so the batched calls are exercised too
    args = ["n_train=5", "n_val=3", "n_test=3", "learner=rf_paper", "detector.bandwidth=0.3",
            "algo.coverage=batched", "algo.max_passes=2", "parallel.n_workers=2"]
    runs = {}
    for b in backends:
        extra = [] if b == "serial" else ["parallel.n_workers=2"]
        runs[b] = train(tmp_path / b, f"parallel={b}", *[a for a in args if b != "serial" or "n_workers" not in a],
                        *extra)
    ref = runs["serial"]
    assert ref["coverage_oracle_calls"] > 0
    for b, m in runs.items():
        assert m["parallel"] == b
        assert {k: v for k, v in m.items() if k not in VOLATILE} == {k: v for k, v in ref.items() if k not in VOLATILE}
        for path in sorted((tmp_path / "serial" / "oracle").glob("*.npz")):
            a, c = np.load(path), np.load(tmp_path / b / "oracle" / path.name)
            for key in ("states", "controls", "durations", "params"):
                np.testing.assert_array_equal(a[key], c[key])
        za, zb = np.load(tmp_path / "serial" / "rollouts.npz"), np.load(tmp_path / b / "rollouts.npz")
        np.testing.assert_array_equal(za["states"], zb["states"])


def _factory(tmp_path, always):
    return OracleFactory(None, {"_target_": "dying_oracle.DyingOracle", "marker": str(tmp_path / "marker"),
                                "always": always})


def _requests():
    task = Task(np.array([10.0, 1.0]), np.array([10.0]))
    return [OracleRequest(i, np.array([0.0, float(i), 0.0, 0.0]), task) for i in range(3)]


def test_a_worker_that_dies_is_replaced_and_its_call_retried(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    factory = _factory(tmp_path, always=False)
    backend = ProcessBackend(factory, n_workers=1)
    try:
        results = backend.solve_many(_requests())
    finally:
        backend.close()
    assert [r.reason for r in results] == [f"survived with x0={[0.0, float(i), 0.0, 0.0]}" for i in range(3)]


def test_a_call_that_kills_every_worker_is_a_counted_failure_not_a_hang(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    factory = _factory(tmp_path, always=True)
    backend = ProcessBackend(factory, n_workers=1)
    try:
        results = backend.solve_many(_requests()[:1])
    finally:
        backend.close()
    assert not results[0] and "died twice" in results[0].reason


@pytest.mark.slow
def test_joblib_sweep_runs_four_configurations_concurrently_and_aggregates(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    sweep = tmp_path / "sweep"
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), "-m", "hydra/launcher=joblib",
                          "hydra.launcher.n_jobs=4", f"hydra.sweep.dir={sweep}", "learner=tvlqr,rf", "seed=0,1",
                          "n_train=3", "n_val=2", "n_test=2"], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Joblib.Parallel(n_jobs=4" in res.stdout + res.stderr
    runs = sorted(p.parent.name for p in sweep.glob("*/metrics.json"))
    assert runs == ["0", "1", "2", "3"]
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "aggregate.py"), str(sweep)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "learner=rf" in out.stdout and "learner=tvlqr" in out.stdout
    assert (sweep / "summary.csv").is_file() and (sweep / "summary.md").is_file()
