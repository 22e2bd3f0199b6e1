"""Every oracle call goes through an `OracleLedger`: counted, timed, and saved at once.

Oracle trajectories are the expensive data, so each one is written to the run
directory (`oracle/NNNN.npz`, temp file + rename) as soon as it is computed, and each
failure is appended to `oracle/failures.jsonl`.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from toil.types import OracleFailure, Trajectory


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
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_trajectory(path: Path, traj: Trajectory, extra: dict | None = None):
    import io

    buf = io.BytesIO()
    meta = json.dumps(_jsonable({"info": traj.info, **(extra or {})}))
    np.savez(buf, states=traj.states, controls=traj.controls, durations=traj.durations,
             params=traj.params, condition=traj.condition, meta=np.array(meta))
    atomic_write_bytes(path, buf.getvalue())


def load_trajectory(path: Path) -> tuple[Trajectory, dict]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        traj = Trajectory(states=z["states"], controls=z["controls"], durations=z["durations"],
                          params=z["params"], condition=z["condition"], info=meta.pop("info", {}))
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


def load_saved_calls(directory: Path) -> dict[int, tuple[Trajectory | OracleFailure, dict]]:
    """Every call an earlier run completed: call index -> (result, its event)."""
    saved = {}
    for path in sorted(Path(directory).glob("[0-9][0-9][0-9][0-9]*.npz")):
        traj, meta = load_trajectory(path)
        saved[int(meta["event"]["call"])] = (traj, meta["event"])
    failures = Path(directory) / "failures.jsonl"
    if failures.exists():
        for line in failures.read_text().splitlines():
            try:
                event = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a kill: that call was not finished
                continue
            saved[int(event["call"])] = (OracleFailure(event.get("failure", "failed"), info=event), event)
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
        self.failures = 0
        self.replayed = 0
        self.solve_time_s = 0.0  # wall time of the calls (a batch's wall time when parallel)
        self.events: list[dict] = []  # one per call: from which state, why, what came back
        self._saved = load_saved_calls(self.directory) if resume and self.directory else {}
        # answers another run already computed for the very same question (a benchmark's
        # algorithms share their training tasks): reused, saved here too, and their solve time
        # is charged to this run (`reused_time_s`), as if solved again
        self._reusable = reusable_answers(reuse_from)
        self.reused = 0
        self.reused_time_s = 0.0

    @property
    def oracle(self):
        return self.factory.get(None)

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
        results = []
        for i, spec in enumerate(specs):  # in request order; each saved the moment it is known
            if first + i in self._saved:
                result, event = self._replay(first + i, spec)
                self.events.append(event)
            elif i in reused:
                result, event = reused[i]
                self.reused += 1
                self.reused_time_s += float(event.get("time_s", 0.0))
                self._record(first + i, spec, result, float(event.get("time_s", 0.0)), reused_from=event.get("source"))
            else:
                t0 = time.perf_counter()
                result = next(computed)
                elapsed = time.perf_counter() - t0
                self.solve_time_s += elapsed
                self._record(first + i, spec, result, elapsed)
            self.calls += 1
            self.failures += not result
            results.append(result)
        return results

    def _record(self, index: int, spec: CallSpec, result, time_s: float, reused_from: str | None = None):
        info_time = (result.info or {}).get("solve_time_s") if hasattr(result, "info") else None
        event = {"call": index, "reason": spec.reason, "x0": np.asarray(spec.x0).tolist(),
                 "params": np.asarray(spec.task.params).tolist(), "ok": bool(result),
                 "time_s": info_time if info_time is not None else time_s, **_jsonable(spec.context)}
        if spec.n_knots is not None:
            event["n_knots"] = spec.n_knots
        if reused_from is not None:
            event["reused_from"] = reused_from
        if not result:
            event["failure"] = result.reason
        self.events.append(event)
        if self.directory is None:
            return
        if result:
            save_trajectory(self.directory / f"{index:04d}.npz", result, {"event": event})
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
            with open(self.directory / "failures.jsonl", "a") as f:
                f.write(json.dumps(event) + "\n")
                f.flush()
                os.fsync(f.fileno())

    def close(self):
        self.backend.close()
