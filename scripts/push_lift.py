#!/usr/bin/env python
"""How often the hand pushed and how often it lifted (the paper's Figure 4), measured from the
cylinder's height in the rollouts.

    python scripts/push_lift.py RUN_DIR [RUN_DIR ...] [--observable-oracle]

RUN_DIR: a `train.py` run directory, an algorithm's sub-directory of a benchmark run, or a
benchmark run directory (every algorithm in it). A rollout "lifted" when the cylinder's lowest
point rose above `domain.tolerances.lift_height` at any knot (a tipping cylinder's base centre
rises too; that is not a lift); otherwise it pushed (or did not move it). `--observable-oracle` also solves the first run's test instances with alpha known (the
observable oracle, even for a partially observable run) and measures its plans the same way,
on MuJoCo's fine path: in the paper the observable oracle pushes where the robust oracle and
TOIL lift. For successful pushes it also reports the pushing fingertips' median height over
the cylinder's length while the cylinder moves (from the palm height at the knots): pushing
lower is how a push hedges against an unknown COM height. Prints a markdown table and writes
`push_lift.json` beside the first run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402


def run_dirs(paths: list[str]) -> list[Path]:
    out = []
    for p in map(Path, paths):
        if (p / "rollouts.npz").exists():
            out.append(p)
        elif (p / "benchmark.json").exists():
            out += [d for d in sorted(p.iterdir()) if (d / "rollouts.npz").exists()]
        else:
            sys.exit(f"error: {p} holds no rollouts.npz and no benchmark.json "
                     "(expected a train.py run directory or a benchmark run directory)")
    return out


def load_config(run: Path):
    from toil.cli import saved_run_config

    cfg = saved_run_config(run)
    if cfg is None:
        sys.exit(f"error: {run} has no .hydra/config.yaml or config.yaml (not a run directory)")
    return cfg


def lifted_per_rollout(domain, rollouts) -> np.ndarray:
    states, n, params = rollouts["states"], rollouts["n_steps"], rollouts["params"]
    return np.array([domain.lifted(states[i, :int(n[i]) + 1], params[i]) for i in range(len(n))])


def push_height(domain, states, params) -> float:
    """Median height of the pushing fingertips over the cylinder's length while a push moves it
    (planar speed over 1 cm/s, hand below the top), or nan when it was not pushed: a robust push
    hedges by pushing lower (less tipping moment for any COM height)."""
    from domains.manip.model import OBJ_LINVEL, OBJ_POS

    s = np.atleast_2d(states)
    length, drop = float(params[4]), domain.scene(params).push_drop
    moving = np.hypot(s[:, OBJ_LINVEL.start], s[:, OBJ_LINVEL.start + 1]) > 0.01
    tip = s[:, 2] - drop - s[:, OBJ_POS.start + 2]
    pushing = moving & (tip < length)
    return float(np.median(tip[pushing]) / length) if pushing.any() else float("nan")


def summarize(name: str, lifted: np.ndarray, success: np.ndarray, heights=None) -> dict:
    n, ok = len(lifted), success.astype(bool)
    heights = np.full(n, np.nan) if heights is None else np.asarray(heights, float)
    pushed_ok = ok & ~lifted & np.isfinite(heights)
    return {"run": name, "n": n, "success": int(ok.sum()), "lifted": int(lifted.sum()),
            "push_height_over_length_median": float(np.median(heights[pushed_ok])) if pushed_ok.any() else None,
            "lift_fraction": float(lifted.mean()), "pushed_and_succeeded": int((ok & ~lifted).sum()),
            "lifted_and_succeeded": int((ok & lifted).sum()),
            "lift_fraction_of_successes": float((lifted & ok).sum() / max(ok.sum(), 1))}


def observable_oracle(cfg, domain, test_tasks) -> tuple[np.ndarray, np.ndarray, float]:
    """Solve each test instance with its alpha known; (lifted, success, mean solve time)."""
    from hydra.utils import instantiate

    from toil.domain import Task

    oracle = instantiate(cfg.oracle, domain=domain)
    lifted, success, times, heights = [], [], [], []
    for task in test_tasks:
        known = Task(params=np.asarray(task.params, float), condition=np.asarray(task.params, float)[:3])
        t0 = time.perf_counter()
        plan = oracle.solve(domain.x0, known)
        times.append(time.perf_counter() - t0)
        if not plan:
            lifted.append(False)
            success.append(False)
            heights.append(np.nan)
            continue
        status, fine, _ = domain.judge_plan(domain.x0, plan.controls, plan.durations, task.params)
        lifted.append(domain.lifted(fine, task.params))
        success.append(status == "goal")
        heights.append(push_height(domain, fine, task.params))
    return np.array(lifted), np.array(success), np.array(heights), float(np.mean(times))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--observable-oracle", action="store_true")
    args = parser.parse_args(argv)
    from toil.cli import build_domain, make_tasks

    rows, first = [], None
    for run in run_dirs(args.runs):
        cfg = load_config(run)
        domain = build_domain(cfg)
        if not hasattr(domain, "lifted"):
            sys.exit(f"error: domain {domain.name!r} of {run} has no lifted(states) (push/lift is the hand's report)")
        with np.load(run / "rollouts.npz", allow_pickle=False) as z:
            rollouts = {k: z[k] for k in z.files}
        heights = [push_height(domain, rollouts["states"][i, :int(rollouts["n_steps"][i]) + 1], rollouts["params"][i])
                   for i in range(len(rollouts["n_steps"]))]
        rows.append(summarize(str(run), lifted_per_rollout(domain, rollouts), rollouts["success"], heights))
        first = first or (run, cfg, domain, rollouts)
    if args.observable_oracle:
        run, cfg, domain, rollouts = first
        test = make_tasks(domain, cfg)[2]
        if not np.allclose(np.stack([t.params for t in test]), rollouts["params"]):
            sys.exit(f"error: the test instances rebuilt from {run}'s config differ from its rollouts")
        lifted, success, heights, mean_time = observable_oracle(cfg, domain, test)
        row = summarize(f"observable oracle (alpha known) on {run}'s test instances", lifted, success, heights)
        row["mean_solve_time_s"] = mean_time
        rows.append(row)
    print("| run | success | lifted (of all) | lifted among successes | pushed and succeeded | "
          "push height / length (median) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        h = r["push_height_over_length_median"]
        print(f"| {r['run']} | {r['success']}/{r['n']} | {r['lifted']}/{r['n']} ({r['lift_fraction']:.2f}) | "
              f"{r['lifted_and_succeeded']}/{r['success']} ({r['lift_fraction_of_successes']:.2f}) | "
              f"{r['pushed_and_succeeded']} | {'-' if h is None else f'{h:.2f}'} |")
    out = (first[0] / "push_lift.json")
    out.write_text(json.dumps(rows, indent=2) + "\n")
    print(f"-> {out}")


if __name__ == "__main__":
    from toil.interrupt import stop_cleanly

    with stop_cleanly(anywhere=True):  # Ctrl-C / SIGTERM: one line, exit 130 / 143
        main()
