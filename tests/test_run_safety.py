"""Stopping, crashing and sharing a run safely (issue 18): Ctrl-C and SIGTERM stop with one line
and lose nothing, one writer per run directory, damaged saved calls are solved again, every
config group is checked before any work.

Signal tests run scripts/train.py as a subprocess with `tests/stall_oracle.py`: each of its
calls first spends TOIL_TEST_STALL_S seconds inside IPOPT, so a signal lands in a solve, as
in a long robust solve; a stall cut short would be returned as "no plan found"."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from toil import interrupt, runlock
from toil.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
TINY = ["n_train=3", "n_val=3", "n_test=3"]
STALL = "oracle._target_=stall_oracle.StallingOracle"
TIMING_KEYS = {"training_time_s", "generation_time_s", "generation_time_median_s", "generation_time_max_s",
               "step_time_s", "oracle_solve_time_s", "oracle_build_time_s", "oracle_calls_replayed",
               "oracle_calls_resolved_damaged"}


def env(stall_s=0.0, stall_from=0, **extra):
    # the stalling oracle is the tests' own module: trusted by the caller, as a user trusts theirs
    out = {**os.environ, "PYTHONPATH": str(ROOT / "tests"), "TOIL_TEST_STALL_S": str(stall_s),
           "TOIL_TRUSTED_MODULES": "stall_oracle",
           "TOIL_TEST_STALL_FROM": str(stall_from), **extra}
    return out


def train(*args, **kw):
    kw.setdefault("env", env())
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600, **kw)


def start(*args, **kw):
    return subprocess.Popen([sys.executable, str(ROOT / "scripts" / "train.py"), *args], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, **kw)


def wait_for(path: Path, proc, timeout=240):
    deadline = time.time() + timeout
    while not path.exists():
        assert proc.poll() is None, f"the run ended before {path.name} appeared: {proc.stderr.read()[-2000:]}"
        assert time.time() < deadline, f"no {path} after {timeout} s"
        time.sleep(0.05)


def metrics(d):
    return json.loads((Path(d) / "metrics.json").read_text())


def without_timings(m):
    return {k: v for k, v in m.items() if k not in TIMING_KEYS}


def same_generator(dir_a, dir_b):
    a, b = np.load(Path(dir_a) / "generator.npz"), np.load(Path(dir_b) / "generator.npz")
    assert set(a.files) == set(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# -- 1. Ctrl-C and SIGTERM ------------------------------------------------------------------------
@pytest.mark.slow
def test_sigint_mid_solve_stops_with_one_line_and_resume_matches_an_uninterrupted_run(tmp_path):
    fresh, run = tmp_path / "fresh", tmp_path / "run"
    assert train(f"hydra.run.dir={fresh}", *TINY, STALL).returncode == 0
    proc = start(f"hydra.run.dir={run}", *TINY, STALL, env=env(stall_s=60, stall_from=1))
    wait_for(run / "oracle" / "0000.npz", proc)
    time.sleep(0.5)  # inside call 1's 60 s IPOPT stall
    sent = time.time()
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=30)[1]
    assert proc.returncode == 130, err
    assert time.time() - sent < 10, "the solve in flight must be abandoned, not waited for"
    assert err.strip().splitlines() == [
        f"interrupted (SIGINT) after 1 oracle calls; continue with: python scripts/train.py resume={run}"]
    assert sorted(p.name for p in (run / "oracle").iterdir()) == ["0000.npz"]  # the cut call: not a failure
    assert not (run / "metrics.json").exists()
    res = train(f"resume={run}")
    assert res.returncode == 0, res.stderr[-3000:]
    assert without_timings(metrics(run)) == without_timings(metrics(fresh))
    assert metrics(run)["oracle_calls_replayed"] == 1
    same_generator(run, fresh)


@pytest.mark.slow
def test_ctrl_c_to_the_process_group_with_worker_processes_ends_them_all(tmp_path):
    run, mark = tmp_path / "run", uuid.uuid4().hex
    # like a terminal's Ctrl-C: the whole process group gets SIGINT, workers included
    proc = start(f"hydra.run.dir={run}", *TINY, STALL, "parallel=processes", "parallel.n_workers=2",
                 env=env(stall_s=60, stall_from=1, TOIL_TEST_MARK=mark), start_new_session=True)
    wait_for(run / "oracle" / "0001.npz", proc)  # each worker's first call is quick, call 2 stalls
    time.sleep(0.5)
    sent = time.time()
    os.killpg(proc.pid, signal.SIGINT)
    err = proc.communicate(timeout=30)[1]
    assert proc.returncode == 130 and time.time() - sent < 10, err
    assert err.strip().splitlines()[-1].startswith("interrupted (SIGINT) after 2 oracle calls")
    assert len(err.strip().splitlines()) == 1, err
    assert not (run / "oracle" / "failures.jsonl").exists()
    time.sleep(0.5)
    left = [p for p in Path("/proc").iterdir() if p.name.isdigit() and _has_mark(p, mark)]
    assert not left, "worker processes outlived the stopped run"


def _has_mark(proc_dir: Path, mark: str) -> bool:
    try:
        return mark.encode() in (proc_dir / "environ").read_bytes()
    except OSError:
        return False


@pytest.mark.slow
def test_sigterm_stops_with_exit_143(tmp_path):
    run = tmp_path / "run"
    proc = start(f"hydra.run.dir={run}", *TINY, STALL, env=env(stall_s=60, stall_from=2))
    wait_for(run / "oracle" / "0001.npz", proc)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=30)[1]
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == [
        f"interrupted (SIGTERM) after 2 oracle calls; continue with: python scripts/train.py resume={run}"]


def test_a_second_signal_stops_at_once():
    script = ("import sys, time; sys.path.insert(0, sys.argv[1])\n"
              "from toil.interrupt import stop_cleanly\n"
              "with stop_cleanly():\n"
              "    print('ready', flush=True)\n"
              "    while True:  # no oracle call here: the first signal waits for one\n"
              "        time.sleep(0.01)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(ROOT)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGINT)
    time.sleep(0.5)
    assert proc.poll() is None, "outside an oracle call the first signal only asks for a stop"
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=10)[1]
    assert proc.returncode == 130 and err.strip() == "SIGINT again: stopping now"


def test_a_signal_after_the_last_oracle_call_lets_the_run_finish_and_says_so():
    script = ("import sys, time; sys.path.insert(0, sys.argv[1])\n"
              "from toil.interrupt import stop_cleanly\n"
              "with stop_cleanly():\n"
              "    print('ready', flush=True)\n"
              "    time.sleep(1.0)  # writing results: no oracle call left to stop at\n"
              "    print('finished', flush=True)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(ROOT)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0 and out.strip() == "finished"
    assert err.strip() == "SIGTERM came after the last oracle call; the run finished"


class _SignallingOracle:
    """Sends this process SIGINT on its `on_call`-th call, then behaves as CasADi does: the
    raise is swallowed and the solve reported failed; `keep_working_s` more of Python work."""

    def __init__(self, real, on_call: int, keep_working_s: float = 0.0):
        self.real, self.on_call, self.keep_working_s, self.n = real, on_call, keep_working_s, 0

    def solve(self, x0, task, rng=None):
        from toil.types import OracleFailure

        self.n += 1
        if self.n != self.on_call:
            return self.real.solve(x0, task)
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)  # the handler runs here and raises
        except KeyboardInterrupt:
            pass  # swallowed, as IPOPT does
        deadline = time.time() + self.keep_working_s  # e.g. the oracle's next retry
        while time.time() < deadline:
            sum(range(1000))
        return OracleFailure("user requested stop")


@pytest.mark.parametrize("keep_working_s", [0.0, 5.0])
def test_a_call_in_flight_at_a_stop_is_never_recorded(tmp_path, airplane, oracle, keep_working_s):
    from toil.oracle_store import CallSpec, OracleLedger, load_saved_calls

    ledger = OracleLedger(_SignallingOracle(oracle, on_call=2, keep_working_s=keep_working_s), tmp_path / "oracle")
    tasks = airplane.sample_tasks(3, np.random.default_rng(0))
    assert interrupt.install()
    try:
        t0 = time.time()
        with pytest.raises(interrupt.Interrupted) as info:
            ledger.solve_many([CallSpec(airplane.x0, t, "initial") for t in tasks])
        assert time.time() - t0 < 3, "the stop is raised again until the call is left"
    finally:
        interrupt.uninstall()
    assert info.value.calls == 1 and info.value.signum == signal.SIGINT
    assert sorted(load_saved_calls(tmp_path / "oracle")) == [0]
    assert not (tmp_path / "oracle" / "failures.jsonl").exists() and ledger.failures == 0


# -- 2. one writer per run directory --------------------------------------------------------------
@pytest.mark.slow
def test_a_second_run_into_a_directory_in_use_is_refused_and_the_first_is_unaffected(tmp_path):
    run = tmp_path / "run"
    first = start(f"hydra.run.dir={run}", *TINY, STALL, "seed=3", env=env(stall_s=1.5))
    wait_for(run / ".hydra" / "overrides.yaml", first)
    second = train(f"hydra.run.dir={run}", *TINY, STALL, "seed=4")
    assert second.returncode == 2
    assert len(second.stderr.strip().splitlines()) == 1, second.stderr
    assert f"in use by another run (pid {first.pid}, started " in second.stderr and "seed=3" in second.stderr
    assert first.wait(timeout=300) == 0, first.stderr.read()[-2000:]
    m = metrics(run)
    assert m["seed"] == 3 and "seed=4" not in (run / ".hydra" / "overrides.yaml").read_text()
    saved = len(list((run / "oracle").glob("*.npz")))
    failed = len((run / "oracle" / "failures.jsonl").read_text().splitlines()) \
        if (run / "oracle" / "failures.jsonl").exists() else 0
    assert m["oracle_calls"] == saved + failed  # no answer of another seed in its ledger


def test_the_lock_goes_with_its_process_however_it_ends(tmp_path):
    script = ("import sys, time; sys.path.insert(0, sys.argv[1])\n"
              "from toil import runlock\n"
              "runlock.acquire(sys.argv[2]); print('held', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(ROOT), str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    with pytest.raises(runlock.RunDirInUse) as info:
        runlock.acquire(tmp_path)
    assert f"pid {proc.pid}" in str(info.value) and "\n" not in str(info.value)
    proc.kill()  # SIGKILL: no cleanup ran, the OS drops the lock
    proc.wait()
    lock = runlock.acquire(tmp_path)
    try:
        assert json.loads((tmp_path / runlock.LOCK_NAME).read_text())["pid"] == os.getpid()
        assert runlock.acquire(tmp_path) is lock  # the holder may claim again
    finally:
        lock.release()


def test_the_lock_file_is_removed_when_its_run_ends_and_a_waiter_never_shares_it(tmp_path):
    """Removed at exit (and on release); a process that opened the old file before the removal
    locks the new one (filelock checks the inode), so one holder at a time."""
    script = ("import sys; sys.path.insert(0, sys.argv[1])\n"
              "from toil import runlock\n"
              "runlock.acquire(sys.argv[2]); print('held', flush=True)\n")
    out = subprocess.run([sys.executable, "-c", script, str(ROOT), str(tmp_path)], capture_output=True, text=True)
    assert out.stdout.strip() == "held" and not (tmp_path / runlock.LOCK_NAME).exists()
    first = runlock.acquire(tmp_path)
    first.release()
    assert not (tmp_path / runlock.LOCK_NAME).exists()
    second = runlock.acquire(tmp_path)
    try:
        assert (tmp_path / runlock.LOCK_NAME).exists()
    finally:
        second.release()


@pytest.mark.slow
def test_a_new_run_into_a_directory_holding_a_run_is_refused_unless_resumed(tmp_path):
    run = tmp_path / "run"
    assert train(f"hydra.run.dir={run}", *TINY).returncode == 0
    before = (run / ".hydra" / "overrides.yaml").read_text()
    res = train(f"hydra.run.dir={run}", *TINY, "seed=7")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "holds a finished run (metrics.json)" in res.stderr and f"resume={run}" in res.stderr
    (run / "metrics.json").unlink()  # as if it had been interrupted
    res = train(f"hydra.run.dir={run}", *TINY, "seed=7")
    assert res.returncode == 2 and "saved oracle calls of an unfinished run" in res.stderr
    assert (run / ".hydra" / "overrides.yaml").read_text() == before  # refused before Hydra wrote
    assert train(f"resume={run}").returncode == 0


# -- 3. saved calls verified on resume ------------------------------------------------------------
@pytest.mark.slow
def test_a_truncated_saved_call_is_solved_again_on_resume(tmp_path):
    run, kept = tmp_path / "run", tmp_path / "kept"
    assert train(f"hydra.run.dir={run}", "n_train=4", "n_val=3", "n_test=3").returncode == 0
    shutil.copytree(run, kept)  # the uninterrupted run's results, to compare with
    damaged = run / "oracle" / "0001.npz"
    damaged.write_bytes(damaged.read_bytes()[:700])
    res = train(f"resume={run}")
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-3000:]
    m = metrics(run)
    assert m["oracle_calls_resolved_damaged"] == 1 and m["oracle_calls_replayed"] == m["oracle_calls"] - 1
    assert without_timings(m) == without_timings(metrics(kept))
    same_generator(run, kept)
    assert (run / "oracle" / "0001.npz.damaged").is_file()
    assert "damaged saved oracle call, solved again" in (run / "train.log").read_text()
    assert "0001.npz: unreadable" in (run / "train.log").read_text()


def _saved(tmp_path, oracle, airplane):
    from toil.oracle_store import CallSpec, OracleLedger

    ledger = OracleLedger(oracle, tmp_path / "oracle")
    tasks = airplane.sample_tasks(2, np.random.default_rng(0))
    ledger.solve_many([CallSpec(airplane.x0, t, "initial") for t in tasks])
    return tmp_path / "oracle"


def test_a_modified_saved_call_fails_its_checksum_and_is_solved_again(tmp_path, oracle, airplane):
    from toil.oracle_store import CallSpec, DamagedCallError, OracleLedger, load_saved_calls, load_trajectory

    directory = _saved(tmp_path, oracle, airplane)
    path = directory / "0000.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["controls"] = arrays["controls"] + 0.1
    np.savez(path, **arrays)  # the old checksum kept
    with pytest.raises(DamagedCallError, match="0000.npz: checksum mismatch"):
        load_trajectory(path)
    damaged = []
    assert sorted(load_saved_calls(directory, damaged)) == [1]
    assert [(d.call, d.path.name) for d in damaged] == [(0, "0000.npz")]
    ledger = OracleLedger(oracle, directory, resume=True)
    tasks = airplane.sample_tasks(2, np.random.default_rng(0))
    ledger.solve_many([CallSpec(airplane.x0, t, "initial") for t in tasks])
    assert (ledger.resolved_damaged, ledger.replayed) == (1, 1)
    load_trajectory(path)  # solved again, saved afresh


def test_a_saved_call_without_a_checksum_still_loads(tmp_path, oracle, airplane):
    from toil.oracle_store import load_saved_calls

    directory = _saved(tmp_path, oracle, airplane)
    path = directory / "0001.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "sha256"}  # as saved before checksums
    np.savez(path, **arrays)
    assert sorted(load_saved_calls(directory)) == [0, 1]


def test_a_garbled_failure_line_is_damage_a_cut_last_line_is_an_unfinished_call(tmp_path):
    from toil.oracle_store import load_saved_calls

    event = {"call": 0, "reason": "initial", "x0": [0.0], "params": [1.0], "ok": False, "failure": "x"}
    (tmp_path / "failures.jsonl").write_text(
        json.dumps(event) + '\n{"call": 1, "rea#@!\n' + json.dumps({**event, "call": 2}) + '\n{"call": 3, "re')
    damaged = []
    assert sorted(load_saved_calls(tmp_path, damaged)) == [0, 2]
    assert [d.call for d in damaged] == [1]


# -- 4. every config group checked before any work ------------------------------------------------
@pytest.mark.parametrize("args, named", [
    (["parallel=processes", "parallel.n_workers=-3"], "invalid parallel.n_workers=-3: expected null or an integer >= 1"),
    (["parallel=processes", "parallel.n_workers=0"], "invalid parallel.n_workers=0: expected null or an integer >= 1"),
    (["parallel=ray", "parallel.address=ray://127.0.0.1:1"], "invalid parallel.address='ray://127.0.0.1:1': "
                                                             "cannot reach 127.0.0.1:1 within 3 s (Connection refused)"),
])
@pytest.mark.slow
def test_a_bad_parallel_group_is_one_line_before_any_work(tmp_path, args, named):
    t0 = time.time()
    res = train(f"hydra.run.dir={tmp_path / 'run'}", *TINY, *args)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [res.stderr.strip()], res.stderr
    assert res.stderr.startswith(f"error: {named}"), res.stderr
    assert not (tmp_path / "run" / "oracle").exists() and time.time() - t0 < 60


def test_a_ray_address_where_something_else_answers_is_refused_at_once():
    """`ray.init` at a port where a non-Ray server listens hangs without a word: the probe asks for
    a gRPC (HTTP/2) reply, which a Ray GCS or Ray Client server gives at once."""
    import socket
    import threading

    from toil.parallel import check_reachable

    http = subprocess.Popen([sys.executable, "-u", "-m", "http.server", "0", "--bind", "127.0.0.1"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        port = int(http.stdout.readline().split("port ")[1].split()[0])  # "Serving HTTP on ... port N ..."
        with pytest.raises(ConfigError, match=f"something answers at 127.0.0.1:{port} but not a Ray cluster"):
            check_reachable(f"127.0.0.1:{port}")
    finally:
        http.terminate()
        http.wait()
    server = socket.create_server(("127.0.0.1", 0))  # answers HTTP/2's preface as a gRPC server does

    def answer():
        conn, _ = server.accept()
        conn.recv(64)
        conn.sendall(bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))  # an empty SETTINGS frame
        conn.close()

    threading.Thread(target=answer, daemon=True).start()
    check_reachable(f"ray://127.0.0.1:{server.getsockname()[1]}")
    server.close()


def _cfg(**groups):
    from omegaconf import OmegaConf

    base = {"seed": 0, "setting": {"name": "observable"}, "algo": {"name": "toil", "max_passes": 1, "coverage": "sequential"},
            "log": {"name": "none"}, "parallel": {"name": "serial"}}
    for key, value in groups.items():  # another option of a group (algo.name): its own keys only
        old = base.get(key, {})
        base[key] = value if "name" in value and value["name"] != old.get("name") else {**old, **value}
    return OmegaConf.create(base)


@pytest.mark.parametrize("groups, key", [
    ({"algo": {"coverage": "sideways"}}, "algo.coverage"),
    ({"algo": {"max_passes": "many"}}, "algo.max_passes"),
    ({"algo": {"name": "dagger", "iterations": "x", "beta0": 1.0, "beta_decay": 0.5, "min_intervals": 2}},
     "algo.iterations"),
    ({"algo": {"name": "dagger", "iterations": 2, "beta0": 2.0, "beta_decay": 0.5, "min_intervals": 2}}, "algo.beta0"),
    ({"algo": {"name": "dagger", "iterations": 2, "beta0": 1.0, "beta_decay": 0.5, "min_intervals": 0}},
     "algo.min_intervals"),
    ({"algo": {"name": "dagger", "iterations": 2, "beta0": 1.0, "beta_decay": 0.5, "min_intervals": 2,
               "tasks_per_iteration": 0}}, "algo.tasks_per_iteration"),
    ({"log": {"name": "rerun", "file": "", "spawn": False, "fps": 25, "oracle_run": None}}, "log.file"),
    ({"log": {"name": "rerun", "file": "a.rrd", "spawn": "yes", "fps": 25, "oracle_run": None}}, "log.spawn"),
    ({"log": {"name": "rerun", "file": "a.rrd", "spawn": False, "fps": 0, "oracle_run": None}}, "log.fps"),
    ({"log": {"name": "rerun", "file": "a.rrd", "spawn": False, "fps": 25, "oracle_run": "/nowhere"}}, "log.oracle_run"),
    ({"parallel": {"name": "processes", "n_workers": 2.5}}, "parallel.n_workers"),
    ({"parallel": {"name": "processes", "n_workers": True}}, "parallel.n_workers"),
    ({"parallel": {"name": "ray", "address": "ray://127.0.0.1:1", "n_workers": None}}, "parallel.address"),
    ({"parallel": {"name": "ray", "address": "nohost", "n_workers": None}}, "parallel.address"),
])
def test_every_group_key_is_checked(groups, key):
    from toil.cli import check_groups

    with pytest.raises(ConfigError) as info:
        check_groups(_cfg(**groups))
    assert info.value.key == key and "\n" not in str(info.value)


@pytest.mark.parametrize("groups", [
    {},
    {"algo": {"coverage": "batched"}},
    {"algo": {"name": "dagger", "iterations": 4, "beta0": 1.0, "beta_decay": 0.5, "min_intervals": 2,
              "tasks_per_iteration": None}},
    {"log": {"name": "rerun", "file": "rollouts.rrd", "spawn": False, "fps": 25, "oracle_run": None}},
    {"parallel": {"name": "processes", "n_workers": None}},
    {"parallel": {"name": "processes", "n_workers": 3}},
    {"parallel": {"name": "ray", "address": None, "n_workers": 2}},
])
def test_the_shipped_values_pass_the_group_checks(groups):
    from toil.cli import check_groups

    check_groups(_cfg(**groups))


@pytest.mark.parametrize("script", ["benchmark.py", "ablation.py", "budget.py", "robustness.py", "scaling.py"])
def test_every_comparison_script_refuses_a_run_directory_in_use(tmp_path, script):
    """The comparison scripts share one launcher (toil.benchmarking.comparison_main): a directory
    another run holds is one line and exit 2, before any work, whichever script."""
    run = tmp_path / "run"
    lock = runlock.acquire(run)
    try:
        res = subprocess.run([sys.executable, str(ROOT / "scripts" / script), f"hydra.run.dir={run}", *TINY],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
    finally:
        lock.release()
    assert res.returncode == 2, res.stderr[-2000:]
    assert len(res.stderr.strip().splitlines()) == 1 and "in use by another run" in res.stderr, res.stderr
    assert not (run / ".hydra").exists() and not list(run.iterdir())[1:]  # only the lock file
