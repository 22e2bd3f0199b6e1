"""One writer per run directory.

A run holds an exclusive lock (`filelock.FileLock`, an `flock` on Unix) on `RUN_DIR/.run.lock`
for its whole life. The OS releases it when the process ends, however it ends (a crash or
SIGKILL leaves no stale lock), and a lock is not inherited by spawned workers. The file also
says who holds it (pid, command, start time), so a second run into the same directory can name
the holder in its one-line error. When the run ends (its process exits, `release()`), the
file is removed while still locked: filelock's acquire sees a removed inode and takes the new
file, so two runs never hold "the" lock at once. A SIGKILL leaves the file, not the lock.

`claim_run_dir` is what `scripts/train.py` calls before Hydra writes anything into the
directory: a second run must be refused before it overwrites the first run's `.hydra/`.
"""

from __future__ import annotations

import atexit
import json
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from filelock import FileLock, Timeout

from toil.errors import ConfigError

LOCK_NAME = ".run.lock"


@dataclass(frozen=True)
class Holder:
    """Who holds a run directory."""

    pid: int
    command: str
    started: str  # local time, ISO format

    @classmethod
    def me(cls) -> "Holder":
        return cls(os.getpid(), shlex.join([Path(sys.executable).name, *sys.argv]),
                   time.strftime("%Y-%m-%dT%H:%M:%S"))

    def describe(self) -> str:
        return f"pid {self.pid}, started {self.started}: {self.command}"


class RunDirInUse(ConfigError):
    """Another live process holds the run directory."""


_HELD: dict[Path, "RunLock"] = {}  # this process's locks, by directory: claiming twice is a no-op


def _read_holder(path: Path) -> Holder | None:
    try:
        return Holder(**json.loads(path.read_text()))
    except (OSError, ValueError, TypeError):
        return None  # being written this very moment, or from another version: say what we can


def _write_holder(fd: int):
    """filelock's on_acquired: the holder's record, written through the locked descriptor."""
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, json.dumps(asdict(Holder.me())).encode())
    os.fsync(fd)


@dataclass
class RunLock:
    directory: Path
    lock: FileLock

    @property
    def path(self) -> Path:
        return self.directory / LOCK_NAME

    def release(self):
        """Remove the lock file (still locked: see the module's note), then unlock."""
        _HELD.pop(self.directory, None)
        try:
            self.path.unlink()
        except OSError:
            pass  # the directory went away, or is read-only now: the unlock below still frees it
        self.lock.release(force=True)


@atexit.register
def _release_all():
    for lock in list(_HELD.values()):
        lock.release()


def acquire(directory, key: str = "hydra.run.dir") -> RunLock:
    """The run directory's lock, held until `release()` or the process ends; `RunDirInUse`
    (one line naming the holder) if another process holds it. `key` names the setting the
    user gave the directory with, for the message."""
    directory = Path(directory).absolute()
    if directory in _HELD:
        return _HELD[directory]
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOCK_NAME
    lock = FileLock(path, timeout=0, thread_local=False, on_acquired=_write_holder)
    try:
        lock.acquire()
    except Timeout:
        holder = _read_holder(path)
        who = holder.describe() if holder else "a process whose details could not be read"
        raise RunDirInUse(key, str(directory), f"in use by another run ({who}); wait for it to end or "
                                               "choose another directory") from None
    held = _HELD[directory] = RunLock(directory, lock)
    return held


def check_fresh_or_resumed(directory, resume: bool):
    """A new run (not `resume=`) goes only into a directory with no run in it: a finished
    run (metrics.json) or an interrupted one (saved oracle calls) would be mixed with it."""
    directory = Path(directory)
    if resume:
        return
    hint = f"continue it with resume={directory} or choose another directory"
    if (directory / "metrics.json").is_file():
        raise ConfigError("hydra.run.dir", str(directory), f"holds a finished run (metrics.json); {hint}")
    oracle = directory / "oracle"
    if oracle.is_dir() and (any(oracle.glob("[0-9]*.npz")) or (oracle / "failures.jsonl").is_file()):
        raise ConfigError("hydra.run.dir", str(directory), f"holds the saved oracle calls of an unfinished run; {hint}")
    # a comparison script's rows (benchmark, budget, ...): one sub-directory each, at any depth
    row = next(directory.rglob("metrics.json"), None) if directory.is_dir() else None
    if row is not None:
        raise ConfigError("hydra.run.dir", str(directory),
                          f"holds the rows of another run ({row.relative_to(directory)}); {hint}")
    saved = next((p for p in directory.rglob("[0-9]*.npz") if p.parent.name == "oracle"), None) \
        if directory.is_dir() else None
    if saved is not None:
        raise ConfigError("hydra.run.dir", str(directory),
                          f"holds the saved oracle calls of an unfinished run ({saved.relative_to(directory)}); {hint}")


def claim_run_dir(directory, resume: bool) -> RunLock:
    """Lock the run directory, then check nothing else is in it (in that order: two runs
    starting together cannot both pass the check)."""
    lock = acquire(directory)
    try:
        check_fresh_or_resumed(directory, resume)
    except ConfigError:
        lock.release()
        raise
    return lock
