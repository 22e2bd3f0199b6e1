"""Metrics and the run-directory outputs (`metrics.json`, `rollouts.npz`)."""

from __future__ import annotations

import io
import json
from collections import Counter
from pathlib import Path

import numpy as np

from toil.oracle_store import _jsonable, atomic_write_bytes
from toil.progress import Progress
from toil.rollout import generator_policy, rollout
from toil.types import Rollout


def evaluate_generator(generator, tasks, max_steps: int) -> list[Rollout]:
    """Algorithm 3 on every test task (the generator never calls the oracle)."""
    policy = generator_policy(generator)
    return [rollout(generator.domain, policy, task, max_steps)
            for task in Progress(f"evaluation rollouts ({generator.policy_path} path)", total=len(tasks)).iterate(tasks)]


def rollout_metrics(rollouts: list[Rollout]) -> dict:
    times = np.array([r.control_time_s for r in rollouts])
    steps = np.array([r.n_steps for r in rollouts])
    real = np.concatenate([r.covered[:r.n_steps] for r in rollouts]) if rollouts else np.zeros(0)
    return {
        "success_rate": float(np.mean([r.success for r in rollouts])),
        "n_test": len(rollouts),
        "n_success": int(sum(r.success for r in rollouts)),
        "generation_time_s": float(times.mean()),
        "generation_time_median_s": float(np.median(times)),
        "generation_time_max_s": float(times.max()),
        "step_time_s": float(times.sum() / max(steps.sum(), 1)),
        "mean_steps": float(steps.mean()),
        "covered_step_fraction": float(real.mean()) if real.size else 0.0,
        "outcomes": dict(Counter(r.outcome for r in rollouts)),
    }


def save_rollouts(path: Path, domain, rollouts: list[Rollout], setting: str = "observable"):
    """One row per test instance; the keys are a contract outside tools rely on.

    `params` and its named columns are the true dynamics parameters each instance was
    simulated with; in the partial setting `observations (n, do)` is what the policy saw.
    Under run-time disturbances `shocks (n, H, ds)` holds each step's shock row (the domain's
    layout, docs/robustness.md) and `states[:, 0]` each episode's own start.
    """
    arrays = {
        "states": np.stack([r.states for r in rollouts]),
        "controls": np.stack([r.controls for r in rollouts]),
        "durations": np.stack([r.durations for r in rollouts]),
        "success": np.array([r.success for r in rollouts]),
        "selected": np.stack([r.selected for r in rollouts]),
        "covered": np.stack([r.covered for r in rollouts]),
        "n_steps": np.array([r.n_steps for r in rollouts]),
        "outcome": np.array([r.outcome for r in rollouts]),
        "control_time_s": np.array([r.control_time_s for r in rollouts]),
        "params": np.stack([r.params for r in rollouts]),
        "condition": np.stack([r.condition for r in rollouts]),
    }
    if any(r.shocks is not None for r in rollouts):  # run-time disturbances (docs/robustness.md)
        ds = next(r.shocks for r in rollouts if r.shocks is not None).shape[1]
        arrays["shocks"] = np.stack([np.zeros((len(r.controls), ds)) if r.shocks is None else r.shocks
                                     for r in rollouts])
    for i, name in enumerate(domain.param_names):  # one (n,) column per parameter, by name
        arrays[name] = arrays["params"][:, i]
    if setting == "partial":  # the condition is the observation o (never alpha)
        arrays["observations"] = arrays["condition"].reshape(len(rollouts), -1)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def save_json(path: Path, data: dict):
    atomic_write_bytes(Path(path), (json.dumps(_jsonable(data), indent=2) + "\n").encode())
