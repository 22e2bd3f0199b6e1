"""SIGKILL at random points, then resume: the end is an uninterrupted run's end.

A training run and a benchmark are each killed (SIGKILL: no handler runs, nothing is flushed)
at random moments after they start writing into their run directory, resumed with
`resume=DIR`, killed again, ..., and finally let finish. Their metrics (timings aside) and
rollouts must equal an uninterrupted run's; a benchmark's finished rows are kept, not solved
again. Each test prints how many kills its run survived. The kill moments are drawn from a
seeded generator, scaled by the uninterrupted run's own wall time (so they land inside the run
on a fast or a slow machine).
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
TINY = ["n_train=3", "n_val=2", "n_test=2"]
BENCH = ["benchmark_algos=[toil,supervised]", *TINY]


def command(script: str, *args) -> list[str]:
    return [sys.executable, str(ROOT / "scripts" / script), *args]


def timed(cmd) -> float:
    t0 = time.monotonic()
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return time.monotonic() - t0


def killed_and_resumed(first, resumed, started: Path, wall_s: float, kills: int, seed: int) -> int:
    """Run `first`; SIGKILL it a random moment after `started` appears, then run `resumed`
    and kill that too, `kills` kills in all (a run that ends first is not killed); then let the
    last one finish. Returns the kills survived."""
    rng = random.Random(seed)
    proc, survived = subprocess.Popen(first, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True), 0
    for _ in range(kills):
        deadline = time.monotonic() + 300
        while not started.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        try:
            proc.wait(timeout=rng.uniform(0.15, 0.6) * wall_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            survived += 1
            proc = subprocess.Popen(resumed, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            continue
        assert proc.returncode == 0, proc.stderr.read()[-3000:]
        break
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err[-3000:]
    return survived


def results(row: dict) -> dict:
    """A metrics row without what a resume changes: timings, the replay counts, the command."""
    return {k: v for k, v in row.items()
            if "time" not in k and k not in ("oracle_calls_replayed", "oracle_calls_resolved_damaged", "command")}


def same_rollouts(a: Path, b: Path):
    x, y = np.load(a / "rollouts.npz"), np.load(b / "rollouts.npz")
    assert set(x.files) == set(y.files)
    for key in x.files:
        if key != "control_time_s":
            np.testing.assert_array_equal(x[key], y[key], err_msg=f"{a}: {key}")


@pytest.mark.slow
def test_a_training_run_killed_at_random_points_resumes_to_the_uninterrupted_result(tmp_path):
    plain, killed = tmp_path / "plain", tmp_path / "killed"
    wall = timed(command("train.py", f"hydra.run.dir={plain}", *TINY))
    survived = killed_and_resumed(command("train.py", f"hydra.run.dir={killed}", *TINY),
                                  command("train.py", f"resume={killed}"),
                                  killed / ".hydra" / "overrides.yaml", wall, kills=3, seed=35)
    print(f"training run: survived {survived} SIGKILLs")
    assert survived >= 1
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (plain, killed))
    assert results(a) == results(b)
    same_rollouts(plain, killed)
    assert not (killed / ".run.lock").exists()  # removed when the last run ended


@pytest.mark.slow
def test_a_benchmark_killed_twice_resumes_by_row_to_the_uninterrupted_result(tmp_path):
    plain, killed = tmp_path / "plain", tmp_path / "killed"
    wall = timed(command("benchmark.py", f"hydra.run.dir={plain}", *BENCH))
    survived = killed_and_resumed(command("benchmark.py", f"hydra.run.dir={killed}", *BENCH),
                                  command("benchmark.py", f"resume={killed}"),
                                  killed / "command.json", wall, kills=2, seed=7)
    print(f"benchmark: survived {survived} SIGKILLs")
    assert survived == 2
    a, b = (json.loads((d / "benchmark.json").read_text()) for d in (plain, killed))
    assert [results(r) for r in a] == [results(r) for r in b]
    for row in a:
        same_rollouts(plain / row["algo"], killed / row["algo"])
    # finished: a second run into it is refused, a resume keeps every row and solves nothing
    again = subprocess.run(command("benchmark.py", f"hydra.run.dir={killed}", *BENCH), cwd=ROOT,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "resume=" in again.stderr
    before = {p: p.stat().st_mtime_ns for p in killed.rglob("oracle/*.npz")}
    resumed = subprocess.run(command("benchmark.py", f"resume={killed}"), cwd=ROOT, capture_output=True,
                             text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    log = (killed / "benchmark.log").read_text()
    assert log.count("finished before the resume, kept") >= 2
    assert {p: p.stat().st_mtime_ns for p in killed.rglob("oracle/*.npz")} == before
    assert [results(r) for r in json.loads((killed / "benchmark.json").read_text())] == [results(r) for r in a]
