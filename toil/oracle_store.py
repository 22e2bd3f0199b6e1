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


class OracleLedger:
    """Counts every full optimization as one call; keeps what it returned on disk."""

    def __init__(self, oracle, directory: Path | None = None):
        self.oracle = oracle
        self.directory = Path(directory) if directory is not None else None
        self.calls = 0
        self.failures = 0
        self.solve_time_s = 0.0
        self.events: list[dict] = []  # one per call: from which state, why, what came back

    def solve(self, x0, task, reason: str, oracle=None, **context) -> Trajectory | OracleFailure:
        """One oracle call (by `oracle` if given, e.g. one built for fewer knots)."""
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
        return result
