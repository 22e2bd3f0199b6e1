"""A full disk, a folder that cannot be written: one line naming the path and the cause, exit 1,
what was saved kept, and a resume that ends where an uninterrupted run ends (toil/io_faults.py).

The full disk is real where the tests run as root (a small tmpfs, mounted here); everywhere
the fault hook `TOIL_INJECT_WRITE_FAULT=ENOSPC:N` raises ENOSPC at the N-th write.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_run_safety import env, metrics, same_generator, train, without_timings

TINY = ["n_train=3", "n_val=2", "n_test=2"]
AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def error_lines(out) -> list[str]:
    return [ln for ln in out.stderr.splitlines() if ln.strip()]


def same_rollouts(a: Path, b: Path):
    x, y = np.load(a / "rollouts.npz"), np.load(b / "rollouts.npz")
    assert set(x.files) == set(y.files)
    for key in x.files:
        if key != "control_time_s":  # a timing
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run = tmp_path_factory.mktemp("plain") / "run"
    out = train(f"hydra.run.dir={run}", *TINY)
    assert out.returncode == 0, out.stderr[-3000:]
    return run


@pytest.fixture
def tmpfs(tmp_path):
    """A small filesystem of its own (root only): (mount point, resize(size))."""
    if not AS_ROOT:
        pytest.skip("mounting a small tmpfs needs root; the fault hook covers the same writes")
    where = tmp_path / "disk"
    where.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(where)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")

    def resize(size: str):
        subprocess.run(["mount", "-o", f"remount,size={size}", str(where)], check=True)

    yield where, resize
    subprocess.run(["umount", "-l", str(where)], check=False)


def test_the_hook_fails_the_nth_write_and_leaves_the_old_file(tmp_path, monkeypatch):
    from toil import io_faults
    from toil.oracle_store import append_line, atomic_write_bytes

    target = tmp_path / "a.bin"
    atomic_write_bytes(target, b"old")
    monkeypatch.setattr(io_faults, "_writes", 0)
    monkeypatch.setenv(io_faults.FAULT_ENV, "ENOSPC:2")
    atomic_write_bytes(target, b"first")  # write 1
    with pytest.raises(OSError) as caught:
        atomic_write_bytes(target, b"second")  # write 2: the fault
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(target)
    assert target.read_bytes() == b"first" and sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]
    lines = tmp_path / "f.jsonl"
    monkeypatch.setattr(io_faults, "_writes", 0)
    monkeypatch.setenv(io_faults.FAULT_ENV, "ENOSPC:2")
    append_line(lines, '{"call": 0}')
    with pytest.raises(OSError, match="No space left"):
        append_line(lines, '{"call": 1}')
    assert lines.read_text() == '{"call": 0}\n'


def test_the_one_line_names_path_cause_what_is_kept_and_how_to_resume():
    from toil.io_faults import fault_line

    line = fault_line(OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/r/oracle/0007.npz"), "/r",
                      "python scripts/train.py resume=/r")
    assert line == ("cannot write /r/oracle/0007.npz: No space left on device (ENOSPC); everything saved before "
                    "it is kept in /r; free space, then continue with: python scripts/train.py resume=/r")


@pytest.mark.slow
def test_a_full_disk_at_an_oracle_save_resumes_to_the_uninterrupted_result(tmp_path, uninterrupted):
    run = tmp_path / "run"
    out = train(f"hydra.run.dir={run}", *TINY, env=env(TOIL_INJECT_WRITE_FAULT="ENOSPC:2"))
    lines = error_lines(out)
    assert out.returncode == 1 and len(lines) == 1, out.stderr[-3000:]
    assert f"cannot write {run}/oracle/0001.npz: No space left on device (ENOSPC)" in lines[0]
    assert f"resume={run}" in lines[0] and "Traceback" not in out.stdout + out.stderr
    assert sorted(p.name for p in (run / "oracle").iterdir()) == ["0000.npz"]  # kept, and no temp file
    assert not (run / "metrics.json").exists()
    out = train(f"resume={run}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert without_timings(metrics(run)) == without_timings(metrics(uninterrupted))
    assert metrics(run)["oracle_calls_replayed"] == 1
    same_generator(run, uninterrupted)
    same_rollouts(run, uninterrupted)


@pytest.mark.slow
def test_a_real_full_disk_under_the_recording_is_never_reported_complete(tmp_path, tmpfs, uninterrupted):
    """A 200 kB tmpfs: the run's results fit, its rerun recording does not."""
    pytest.importorskip("rerun")
    disk, resize = tmpfs
    run = disk / "run"
    out = train(f"hydra.run.dir={run}", *TINY, "log=rerun")
    lines = error_lines(out)
    assert out.returncode == 1 and len(lines) == 1, out.stderr[-3000:]
    assert f"cannot write {run}/rollouts.rrd: No space left on device (ENOSPC)" in lines[0]
    assert f"resume={run}" in lines[0]
    assert not (run / "rollouts.rrd").exists() and not list(run.glob(".rollouts.rrd.*"))
    assert "rerun recording ->" not in (run / "train.log").read_text()
    kept = metrics(run)  # the results were saved before the recording
    assert without_timings(kept) == without_timings(metrics(uninterrupted))
    resize("4m")  # space freed
    out = train(f"resume={run}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert without_timings(metrics(run)) == without_timings(kept)
    same_rollouts(run, uninterrupted)
    verify = Path(sys.executable).parent / "rerun"
    if verify.is_file():
        assert subprocess.run([str(verify), "rrd", "verify", str(run / "rollouts.rrd")],
                              capture_output=True).returncode == 0


def unwritable(tmp_path, tmpfs_or_none):
    """A folder this process cannot write: read-only tmpfs as root (root ignores modes), else mode 0o555."""
    if AS_ROOT:
        disk, _ = tmpfs_or_none
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        return disk
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o555)
    return folder


def test_an_unwritable_run_directory_is_one_line_before_any_work(tmp_path, request):
    fs = request.getfixturevalue("tmpfs") if AS_ROOT else None
    folder = unwritable(tmp_path, fs)
    out = train(f"hydra.run.dir={folder}/run", *TINY)
    lines = error_lines(out)
    assert out.returncode == 1 and len(lines) == 1, out.stderr[-3000:]
    assert lines[0].startswith(f"error: cannot write {folder}/run") and "Traceback" not in out.stderr


@pytest.mark.slow
def test_evaluate_into_an_unwritable_folder_says_so_before_evaluating(tmp_path, request, uninterrupted):
    fs = request.getfixturevalue("tmpfs") if AS_ROOT else None
    folder = unwritable(tmp_path, fs)
    out = subprocess.run([sys.executable, str(Path(__file__).parent.parent / "scripts" / "evaluate.py"),
                          f"run_dir={uninterrupted}", f"out_dir={folder}/eval"], capture_output=True, text=True,
                         timeout=300)
    lines = error_lines(out)
    assert out.returncode == 1 and len(lines) == 1, out.stderr[-3000:]
    assert lines[0].startswith(f"error: cannot write {folder}/eval")
