#!/usr/bin/env python
"""An outside check of a run's success verdicts, independent of the toil package.

Re-simulates every rollout in RUN_DIR/rollouts.npz from its first state and its
executed controls and durations with scipy's adaptive integrator (not the project's
RK4), samples the path every `sample_dt` seconds, and judges it with the geometry in
RUN_DIR/.hydra/config.yaml: success = the path enters the goal disk before any point
lies inside an obstacle, and |u| <= u_max. Prints agreement with the stored verdicts
and exits 1 on any disagreement.

    python scripts/check_rollouts.py RUN_DIR [sample_dt=0.005]
"""

import sys
from pathlib import Path

import numpy as np
import yaml
from scipy.integrate import solve_ivp


def judge(run_dir: Path, sample_dt: float = 0.005):
    cfg = yaml.safe_load((run_dir / ".hydra" / "config.yaml").read_text())["domain"]
    goal, goal_r = np.array(cfg["goal"], float), float(cfg["goal_radius"])
    obstacles = np.array(cfg["obstacles"], float).reshape(-1, 3)
    u_max, gain_cfg = float(cfg["u_max"]), float(cfg.get("gain", 1.0))
    data = np.load(run_dir / "rollouts.npz", allow_pickle=False)
    verdicts, knot_errors = [], []
    for i in range(len(data["success"])):
        v = float(data["speed"][i])
        gain = float(data["gain"][i]) if "gain" in data.files else gain_cfg
        x = data["states"][i, 0].astype(float)
        verdict, knots = False, [x]
        for u, dt in zip(data["controls"][i, :, 0], data["durations"][i]):
            if dt <= 0:
                break
            if abs(u) > u_max + 1e-9:
                break

            def f(t, s, u=u):
                return [-v * np.sin(s[2]), v * np.cos(s[2]), s[3], gain * u]

            ts = np.linspace(0.0, dt, max(2, int(np.ceil(dt / sample_dt)) + 1))
            sol = solve_ivp(f, (0.0, dt), x, t_eval=ts, rtol=1e-10, atol=1e-10, method="DOP853")
            xy = sol.y[:2].T
            in_goal = np.sum((xy - goal) ** 2, axis=1) <= goal_r ** 2
            in_obs = (np.any(np.sum((xy[:, None] - obstacles[None, :, :2]) ** 2, axis=2)
                             < obstacles[None, :, 2] ** 2, axis=1) if len(obstacles) else np.zeros(len(xy), bool))
            event = np.flatnonzero(in_goal | in_obs)
            x = sol.y[:, -1]
            knots.append(x)
            if event.size:
                verdict = bool(in_goal[event[0]] and not in_obs[event[0]])
                break
        verdicts.append(verdict)
        n = len(knots)
        knot_errors.append(float(np.max(np.abs(np.array(knots)[:, :2] - data["states"][i, :n, :2]))))
    return np.array(verdicts), data["success"].astype(bool), np.array(knot_errors)


def main(argv):
    if not argv:
        print("usage: check_rollouts.py RUN_DIR [sample_dt=0.005]", file=sys.stderr)
        return 2
    run_dir = Path(argv[0])
    sample_dt = float(argv[1].split("=", 1)[1]) if len(argv) > 1 else 0.005
    mine, stored, err = judge(run_dir, sample_dt)
    agree = mine == stored
    print(f"{run_dir}: {int(agree.sum())}/{len(agree)} verdicts agree "
          f"(outside check: {int(mine.sum())} successes, stored: {int(stored.sum())}); "
          f"max knot position difference {err.max():.2e} m")
    for i in np.flatnonzero(~agree):
        print(f"  instance {i}: outside check says {mine[i]}, stored says {stored[i]}")
    return 0 if agree.all() else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
