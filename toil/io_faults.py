"""A full disk, a folder that cannot be written, a file that vanished: one line, exit 1.

Everything a run computes is saved when it is computed (temp file + rename, fsynced failure
lines), so an I/O fault loses nothing already saved; what it must not do is end in a
traceback, or leave a half-written file that looks whole. `exit_on_io_fault()` turns such an
`OSError` into one line naming the path and the cause, what is kept, and how to continue:

    error: cannot write DIR/oracle/0007.npz: No space left on device (ENOSPC); everything saved
    before it is kept in DIR; free space, then continue with: python scripts/train.py resume=DIR

The fault hook (for tests, and for anyone checking a deployment): with
`TOIL_INJECT_WRITE_FAULT=ERRNO:N` (e.g. `ENOSPC:3`) the N-th file write this process makes
through `guarded_write()` (every saved oracle call, failure line, generator, rollouts, metrics,
recording) raises `OSError(ERRNO)` at the write, as a full disk would.
"""

from __future__ import annotations

import errno
import os
import sys
from pathlib import Path

FAULT_ENV = "TOIL_INJECT_WRITE_FAULT"
# the errors a user fixes outside the program (space, permissions, a path that went away)
IO_FAULTS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT,
             errno.ENOTDIR, errno.EISDIR, errno.EIO}
_writes = 0  # guarded writes made by this process, for the fault hook


def _injected_fault():
    spec = os.environ.get(FAULT_ENV, "").strip()
    if not spec:
        return None
    name, _, nth = spec.partition(":")
    code = getattr(errno, name.strip().upper(), None)
    if not isinstance(code, int) or not nth.strip().isdigit() or int(nth) < 1:
        raise ValueError(f"invalid {FAULT_ENV}={spec!r}: expected ERRNO:N, e.g. ENOSPC:3")
    return code, int(nth)


def guarded_write(path) -> None:
    """Called by every file write just before it writes: counts it, and raises the injected
    fault on the N-th (`TOIL_INJECT_WRITE_FAULT`)."""
    global _writes
    _writes += 1
    fault = _injected_fault()
    if fault is not None and _writes == fault[1]:
        raise OSError(fault[0], os.strerror(fault[0]), str(path))


def is_io_fault(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in IO_FAULTS


def describe(exc: OSError) -> str:
    """`cannot write PATH: No space left on device (ENOSPC)`."""
    name = errno.errorcode.get(exc.errno, str(exc.errno))
    cause = f"{exc.strerror or exc} ({name})"
    path = exc.filename
    if path is None:
        return f"I/O error: {cause}"
    verb = "find" if exc.errno in (errno.ENOENT, errno.ENOTDIR) else "write"
    return f"cannot {verb} {path}: {cause}"


def fault_line(exc: OSError, run_dir=None, resume_hint: str | None = None) -> str:
    """The one line printed for an I/O fault (without the `error: ` prefix)."""
    kept = f"; everything saved before it is kept in {run_dir}" if run_dir is not None else ""
    fix = {errno.ENOSPC: "free space", errno.EDQUOT: "free space", errno.EFBIG: "free space",
           errno.EACCES: "make it writable", errno.EPERM: "make it writable",
           errno.EROFS: "choose a writable folder"}.get(exc.errno, "fix that")
    after = f", then continue with: {resume_hint}" if resume_hint else ""
    return f"{describe(exc)}{kept}; {fix}{after}"


class exit_on_io_fault:
    """`with exit_on_io_fault(run_dir, resume_hint): ...`: an I/O fault inside is one line on
    stderr and exit 1 (`IO_FAULTS`); anything else passes through. A class, so it also works
    inside Hydra's task function (where Hydra would print a traceback)."""

    def __init__(self, run_dir=None, resume_hint: str | None = None):
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.resume_hint = resume_hint

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc is not None and is_io_fault(exc):
            print(f"error: {fault_line(exc, self.run_dir, self.resume_hint)}", file=sys.stderr, flush=True)
            raise SystemExit(1) from None
        return False
