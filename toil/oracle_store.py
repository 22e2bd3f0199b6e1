"""Every oracle call goes through an `OracleLedger`: counted, timed, and saved at once.

Oracle trajectories are the expensive data, so each one is written to the run
directory (`oracle/NNNN.npz`, temp file + rename, with a SHA-256 of its arrays) as soon as it
is computed, and each failure is appended to `oracle/failures.jsonl`. On resume a saved call
that cannot be read or fails its checksum is set aside (`NNNN.npz.damaged`) and solved again.
A call cut short by a stop signal (toil/interrupt.py) is never recorded.

"No plan found" (`OracleFailure`) and "the oracle raised" (`OracleError`) are counted apart
(`failures`, `errors`). An error is a broken oracle, not an answer: it is logged in
failures.jsonl with its exception but never replayed on resume nor reused by another run (it
is solved again). The rule that stops a run: when each of the first `FATAL_FIRST_ERRORS`
calls this run computed raised (or, for a run with fewer calls, all of them did:
`check_not_broken(final=True)` at the end), `OracleBroken` is raised, a ConfigError the CLI
prints as one line with exit 2. Everything recorded before stays on disk, so `resume=`
continues once the oracle is fixed. An error later in a run (after a call that did not
raise, e.g. `inject_oracle_failures`) is counted, and the run goes on.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toil import interrupt
from toil.errors import ConfigError
from toil.progress import Progress
from toil.types import OracleError, OracleFailure, Trajectory

FATAL_FIRST_ERRORS = 3  # a run stops when each of its first this-many computed calls raised

from toil.io_faults import guarded_write

log = logging.getLogger(__name__)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def atomic_write_bytes(path: Path, data: bytes):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            guarded_write(path)  # the fault hook (toil/io_faults.py)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise _naming(path) from None
        raise


def append_line(path: Path, line: str):
    """One fsynced line at the end of `path`; a write that fails (a full disk) is cut back off,
    so the file never ends in half a line this run wrote."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        start = os.fstat(fd).st_size
        try:
            guarded_write(path)
            data = (line + "\n").encode()
            while data:
                data = data[os.write(fd, data):]
            os.fsync(fd)
        except OSError:
            try:
                os.ftruncate(fd, start)
            except OSError:
                pass  # a cut last line is read as an unfinished call on resume (solved again)
            raise _naming(path)
    finally:
        os.close(fd)


def _naming(path: Path):
    """The exception being handled, as an OSError naming `path` (a failed write names no file)."""
    import sys

    exc = sys.exc_info()[1]
    if isinstance(exc, OSError) and exc.filename is None:
        named = OSError(exc.errno, exc.strerror, str(path))
        named.__cause__ = exc
        return named
    return exc


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array's name, dtype, shape and bytes (as generator files carry)."""
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


class DamagedCallError(ValueError):
    """A saved oracle call that cannot be trusted: unreadable, truncated or modified."""


def save_trajectory(path: Path, traj: Trajectory, extra: dict | None = None):
    import io

    buf = io.BytesIO()
    meta = json.dumps(_jsonable({"info": traj.info, **(extra or {})}))
    arrays = {"states": traj.states, "controls": traj.controls, "durations": traj.durations,
              "params": traj.params, "condition": traj.condition, "meta": np.array(meta)}
    np.savez(buf, sha256=np.array(arrays_digest(arrays)), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_trajectory(path: Path) -> tuple[Trajectory, dict]:
    """A saved trajectory and its metadata; DamagedCallError (naming the file) if it cannot be
    read or its checksum fails. Files saved before checksums existed load unchecked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # zip, zlib, header or I/O errors: whichever, the file is unusable
        raise DamagedCallError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None
    digest = arrays.pop("sha256", None)
    if digest is not None and str(digest) != arrays_digest(arrays):
        raise DamagedCallError(f"{path}: checksum mismatch, modified after it was saved")
    try:
        meta = json.loads(str(arrays["meta"]))
        traj = Trajectory(states=arrays["states"], controls=arrays["controls"], durations=arrays["durations"],
                          params=arrays["params"], condition=arrays["condition"], info=meta.pop("info", {}))
    except (KeyError, ValueError, TypeError, AttributeError) as exc:
        raise DamagedCallError(f"{path}: inconsistent contents ({type(exc).__name__}: {exc})") from None
    return traj, meta


def question_key(x0, params, n_knots) -> tuple:
    """What an oracle call is asked: start state, true parameters, knot budget (exact floats)."""
    return (np.asarray(x0, float).tobytes(), np.asarray(params, float).tobytes(),
            None if n_knots is None else int(n_knots))


def reusable_answers(directories) -> dict:
    """question key -> (result, event) over the oracle directories of earlier runs."""
    found = {}
    for directory in directories or ():
        for result, event in load_saved_calls(Path(directory)).values():
            event = {**event, "source": str(directory)}
            found.setdefault(question_key(event["x0"], event["params"], event.get("n_knots")), (result, event))
    return found


class ResumeError(RuntimeError):
    """A resumed run asked the oracle something the interrupted run did not."""


class OracleBroken(ConfigError):
    """The oracle raised on each of a run's first calls: it cannot serve this run as configured."""

    def __init__(self, oracle_name: str, errors: list, directory: Path | None, recorded: int):
        first = errors[0]
        kept = f"; the {recorded} calls recorded are kept in {directory}" if directory is not None else ""
        super().__init__("oracle", oracle_name, f"raised on each of its first {len(errors)} calls "
                                                f"({first.exception}: {first.message}){kept}")
        self.errors = errors


@dataclass(frozen=True)
class DamagedRecord:
    """A saved call that could not be used: solved again on resume."""

    path: Path
    call: int | None  # from the file name or the line, when it can be told
    reason: str


def _saved_npz(path: Path) -> tuple[int, tuple[Trajectory, dict]]:
    traj, meta = load_trajectory(path)
    try:
        call = int(meta["event"]["call"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DamagedCallError(f"{path}: no call number in its metadata ({exc})") from None
    if path.stem.isdigit() and call != int(path.stem):
        raise DamagedCallError(f"{path}: holds call {call}, not the call its name says")
    return call, (traj, meta["event"])


def _saved_failure(line: str) -> tuple[int, tuple[OracleFailure, dict]] | None:
    """A saved "no plan found" (call, (failure, event)); None for a recorded error (not an answer)."""
    event = json.loads(line)
    if not isinstance(event, dict) or not isinstance(event.get("call"), int):
        raise ValueError("no call number")
    if event.get("error") is not None:
        return None
    return event["call"], (OracleFailure(event.get("failure", "failed"), info=event), event)


def load_saved_calls(directory: Path, damaged: list | None = None) -> dict[int, tuple[Trajectory | OracleFailure, dict]]:
    """Every call an earlier run completed: call index -> (result, its event). A file or line
    that cannot be used is left out (that call is solved again) and, if `damaged` is a list,
    described there; never an exception."""
    saved, damaged = {}, damaged if damaged is not None else []
    for path in sorted(Path(directory).glob("[0-9][0-9][0-9][0-9]*.npz")):
        try:
            call, entry = _saved_npz(path)
        except DamagedCallError as exc:
            damaged.append(DamagedRecord(path, int(path.stem) if path.stem.isdigit() else None, str(exc)))
            continue
        saved[call] = entry
    failures = Path(directory) / "failures.jsonl"
    if failures.exists():
        lines = failures.read_text(errors="replace").splitlines()
        for k, line in enumerate(lines):
            try:
                found = _saved_failure(line)
            except ValueError as exc:  # JSONDecodeError included
                if k < len(lines) - 1:  # the last line cut short by a kill is an unfinished call
                    number = re.search(r'"call":\s*(\d+)', line)
                    damaged.append(DamagedRecord(failures, int(number.group(1)) if number else None,
                                                 f"{failures}: line {k + 1} unreadable ({exc})"))
                continue
            if found is not None:
                call, entry = found
                saved[call] = entry
    return saved


@dataclass(frozen=True)
class CallSpec:
    """One oracle call a training loop wants: from where, for which task, why."""

    x0: np.ndarray
    task: object
    reason: str
    context: dict = field(default_factory=dict)
    n_knots: int | None = None


class OracleLedger:
    """Counts every full optimization as one call; keeps what it returned on disk.

    Calls are numbered in request order and computed by a backend (serial, processes, Ray;
    toil/parallel.py), so numbering, files and results do not depend on where they ran.

    With `resume=True` the calls already saved in `directory` are answered from disk, in
    order, instead of being solved again. Training is deterministic given the seed, so a
    resumed run asks the same questions in the same order, rebuilds the same controllers and
    carries on where the interrupted run stopped; a question that differs is a ResumeError.
    """

    def __init__(self, oracle=None, directory: Path | None = None, resume: bool = False, factory=None,
                 backend=None, reuse_from=()):
        from toil.parallel import OracleFactory, SerialBackend

        self.factory = factory or OracleFactory(None, None, oracle=oracle)
        self.backend = backend or SerialBackend(self.factory)
        self._local = SerialBackend(self.factory)
        self.directory = Path(directory) if directory is not None else None
        self.calls = 0
        self.failures = 0  # no plan found (OracleFailure)
        self.errors = 0  # the oracle raised (OracleError)
        self.computed = 0  # calls solved in this run (not replayed, not reused)
        self._first_errors: list[OracleError] = []  # the errors among the first computed calls
        self.replayed = 0
        self.solve_time_s = 0.0  # wall time of the calls (a batch's wall time when parallel)
        self.events: list[dict] = []  # one per call: from which state, why, what came back
        self.damaged: list[DamagedRecord] = []  # saved calls found unusable on resume
        self._saved = load_saved_calls(self.directory, self.damaged) if resume and self.directory else {}
        self._set_aside_damaged()
        self.resolved_damaged = 0  # calls solved again because their saved record was damaged
        # answers another run already computed for the very same question (a benchmark's
        # algorithms share their training tasks): reused, saved here too, and their solve time
        # is charged to this run (`reused_time_s`), as if solved again
        self._reusable = reusable_answers(reuse_from)
        self.reused = 0
        self.reused_time_s = 0.0

    @property
    def oracle(self):
        return self.factory.get(None)

    def _set_aside_damaged(self):
        """A damaged file is renamed NNNN.npz.damaged (kept to look at, never loaded again), so
        the call solved again writes a fresh NNNN.npz; each is one warning naming the file."""
        for record in self.damaged:
            if record.path.suffix == ".npz":
                os.replace(record.path, record.path.with_name(record.path.name + ".damaged"))
            log.warning("damaged saved oracle call, solved again: %s", record.reason)
        self._damaged_calls = {r.call for r in self.damaged if r.call is not None}

    def _replay(self, index: int, spec: CallSpec):
        result, event = self._saved.pop(index)
        if not (np.allclose(event["x0"], np.asarray(spec.x0), rtol=0, atol=1e-9)
                and np.allclose(event["params"], np.asarray(spec.task.params), rtol=0, atol=1e-12)):
            raise ResumeError(f"resume diverged at oracle call {index}: the saved call was from "
                              f"x0={event['x0']} params={event['params']}, this run asks x0="
                              f"{np.asarray(spec.x0).tolist()} params={np.asarray(spec.task.params).tolist()}; "
                              "the code or config changed since the interrupted run, start a new run")
        self.replayed += 1
        return result, {**event, "replayed": True}

    def _reuse(self, spec: CallSpec):
        """A saved answer to exactly this question, or None."""
        found = self._reusable.get(question_key(spec.x0, spec.task.params, spec.n_knots))
        if found is None:
            return None
        result, event = found
        same_condition = result is not None and (not isinstance(result, Trajectory) or np.array_equal(
            np.asarray(result.condition, float), np.asarray(spec.task.condition, float)))
        return (result, event) if same_condition else None

    def solve(self, x0, task, reason: str, n_knots: int | None = None, local: bool = False,
              **context) -> Trajectory | OracleFailure:
        """One oracle call (with an oracle built for `n_knots` knots if given). `local=True`
        solves in this process whatever the backend (online trajopt times its solves)."""
        return self.solve_many([CallSpec(x0, task, reason, context, n_knots)], local=local)[0]

    def solve_many(self, specs: list[CallSpec], local: bool = False) -> list[Trajectory | OracleFailure]:
        """Several independent calls, solved concurrently by the backend, recorded in order."""
        from toil.parallel import OracleRequest

        first = self.calls
        # an online solve (`local`: timed as generation) is never answered from another run
        reused = {} if local else {i: r for i in range(len(specs)) if first + i not in self._saved
                                   for r in [self._reuse(specs[i])] if r is not None}
        todo = [i for i in range(len(specs)) if first + i not in self._saved and i not in reused]
        backend = self._local if local else self.backend
        computed = backend.solve_iter([OracleRequest(first + i, np.asarray(specs[i].x0, float), specs[i].task,
                                                     specs[i].n_knots) for i in todo])
        try:
            # one call is not a phase; a batch (the initial calls) shows its count, rate and ETA
            with Progress(f"oracle calls ({specs[0].reason if specs else '-'})", total=len(specs), min_total=2) as bar:
                results = []
                for i, spec in enumerate(specs):  # in request order; each saved the moment it is known
                    results.append(self._next_result(first + i, spec, reused.get(i), computed))
                    bar.advance()
                return results
        except interrupt.Interrupted as exc:  # a stop signal: what is recorded stays, nothing else is
            exc.calls, exc.directory = self.calls, self.directory
            raise

    def _next_result(self, index: int, spec: CallSpec, reused, computed):
        if index in self._saved:
            result, event = self._replay(index, spec)
            self.events.append(event)
        elif reused is not None:
            result, event = reused
            self.reused += 1
            self.reused_time_s += float(event.get("time_s", 0.0))
            self._record(index, spec, result, float(event.get("time_s", 0.0)), reused_from=event.get("source"))
        else:
            t0 = time.perf_counter()
            # a stop while this call is in flight abandons it; one that the oracle survived
            # (IPOPT ends its solve and reports a failure) is caught by the check after it:
            # either way an interrupted call is never recorded, as a failure or otherwise
            result = interrupt.abandonable(next, computed)
            interrupt.check()
            elapsed = time.perf_counter() - t0
            self.solve_time_s += elapsed
            self.resolved_damaged += index in self._damaged_calls
            self._record(index, spec, result, elapsed)
            self._count_computed(result)
        self.calls += 1
        if isinstance(result, OracleError):
            self.errors += 1
        else:
            self.failures += not result
        return result

    def _count_computed(self, result):
        self.computed += 1
        if isinstance(result, OracleError):
            log.warning("oracle call raised: %s", result.reason)
            if len(self._first_errors) == self.computed - 1:  # every computed call so far raised
                self._first_errors.append(result)
        if self.computed == FATAL_FIRST_ERRORS:
            self.check_not_broken()

    def check_not_broken(self, final: bool = False):
        """OracleBroken when every one of the first `FATAL_FIRST_ERRORS` computed calls raised;
        with `final` (the run is over), when every computed call raised, however few."""
        n = len(self._first_errors)
        if n and n == min(self.computed, FATAL_FIRST_ERRORS) and (final or n == FATAL_FIRST_ERRORS):
            raise OracleBroken(self.oracle_name, self._first_errors, self.directory, self.calls + (not final))

    @property
    def oracle_name(self) -> str:
        cfg = self.factory.oracle_cfg
        return str(cfg.get("_target_")) if isinstance(cfg, dict) and cfg.get("_target_") else \
            type(self.factory.get(None)).__name__

    def _record(self, index: int, spec: CallSpec, result, time_s: float, reused_from: str | None = None):
        info = result.info if isinstance(result, (Trajectory, OracleFailure, OracleError)) else None
        info_time = (info or {}).get("solve_time_s")
        event = {"call": index, "reason": spec.reason, "x0": np.asarray(spec.x0).tolist(),
                 "params": np.asarray(spec.task.params).tolist(), "ok": bool(result),
                 "time_s": info_time if info_time is not None else time_s, **_jsonable(spec.context)}
        if spec.n_knots is not None:
            event["n_knots"] = spec.n_knots
        if reused_from is not None:
            event["reused_from"] = reused_from
        if not result:
            event["failure"] = result.reason
        if isinstance(result, OracleError):
            event["error"] = result.exception
        self.events.append(event)
        if self.directory is None:
            return
        if result:
            save_trajectory(self.directory / f"{index:04d}.npz", result, {"event": event})
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
            append_line(self.directory / "failures.jsonl", json.dumps(event))

    def close(self):
        """Shut the backend down; after a stop signal its workers are ended, not waited for.
        Calls that gave no plan are one warning with their counts."""
        if self.failures or self.errors:
            log.warning("oracle: %d of %d calls gave no plan (%d found none, %d raised; each in %s)",
                        self.failures + self.errors, self.calls, self.failures, self.errors,
                        self.directory / "failures.jsonl" if self.directory is not None else "the ledger")
        if interrupt.requested() is not None:
            self.backend.abandon()
        else:
            self.backend.close()
