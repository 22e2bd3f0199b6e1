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


class OracleLedger:
    """Counts every full optimization as one call; keeps what it returned on disk.

    With `resume=True` the calls already saved in `directory` are answered from disk, in
    order, instead of being solved again. Training is deterministic given the seed, so a
    resumed run asks the same questions in the same order, rebuilds the same controllers and
    carries on where the interrupted run stopped; a question that differs is a ResumeError.
    """

    def __init__(self, oracle, directory: Path | None = None, resume: bool = False):
        self.oracle = oracle
        self.directory = Path(directory) if directory is not None else None
        self.calls = 0
        self.failures = 0
        self.replayed = 0
        self.solve_time_s = 0.0
        self.events: list[dict] = []  # one per call: from which state, why, what came back
        self._saved = load_saved_calls(self.directory) if resume and self.directory else {}

    def _replay(self, x0, task):
        result, event = self._saved.pop(self.calls)
        if not (np.allclose(event["x0"], np.asarray(x0), rtol=0, atol=1e-9)
                and np.allclose(event["params"], np.asarray(task.params), rtol=0, atol=1e-12)):
            raise ResumeError(f"resume diverged at oracle call {self.calls}: the saved call was from "
                              f"x0={event['x0']} params={event['params']}, this run asks x0="
                              f"{np.asarray(x0).tolist()} params={np.asarray(task.params).tolist()}; "
                              "the code or config changed since the interrupted run, start a new run")
        self.replayed += 1
        return result, {**event, "replayed": True}

    def solve(self, x0, task, reason: str, oracle=None, **context) -> Trajectory | OracleFailure:
        """One oracle call (by `oracle` if given, e.g. one built for fewer knots)."""
        if self.calls in self._saved:
            result, event = self._replay(x0, task)
            self.calls += 1
            self.failures += not result
            self.events.append(event)
            return result
        t0 = time.perf_counter()
        try:
            result = (oracle or self.oracle).solve(x0, task)
        except Exception as exc:  # an oracle that raises is a failed call, not a crash
            result = OracleFailure(reason=f"oracle raised {type(exc).__name__}: {exc}")
        elapsed = time.perf_counter() - t0
        self.calls += 1
        self.solve_time_s += elapsed
        event = {"call": self.calls - 1, "reason": reason, "x0": np.asarray(x0).tolist(),
                 "params": np.asarray(task.params).tolist(), "ok": bool(result),
                 "time_s": elapsed, **_jsonable(context)}
        if not result:
            self.failures += 1
            event["failure"] = result.reason
        self.events.append(event)
        if self.directory is not None:
            if result:
                save_trajectory(self.directory / f"{self.calls - 1:04d}.npz", result, {"event": event})
            else:
                self.directory.mkdir(parents=True, exist_ok=True)
                with open(self.directory / "failures.jsonl", "a") as f:
                    f.write(json.dumps(event) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
        return result


class FaultInjectingOracle:
    """Test harness: every `every`-th call raises, as a crashing solver would."""

    def __init__(self, oracle, every: int):
        self.oracle, self.every, self.n = oracle, int(every), 0
        self.build_time_s = getattr(oracle, "build_time_s", None)

    def solve(self, x0, task, rng=None):
        self.n += 1
        if self.n % self.every == 0:
            raise RuntimeError(f"injected fault on call {self.n}")
        return self.oracle.solve(x0, task)
