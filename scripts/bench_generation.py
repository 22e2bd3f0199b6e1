#!/usr/bin/env python
"""Generation time against the online oracle and the look-up table: the same instances, the
same number of passes on every side, in one run.

    python scripts/bench_generation.py RUN_DIR [--instances N] [--passes P]

RUN_DIR: a `train.py` run directory (or a benchmark's `toil/` sub-directory) holding
`generator.npz`. Any domain and setting. On this machine, now (the generator on one thread,
the oracle as the run shipped it, e.g. the hand's `domain.n_threads=2`, unless --oracle-threads),
over the first N of the run's test instances (default: all of them), P passes each (default 1):
  1. the generator's generation time per trajectory (the sum of its per-step policy calls in a
     closed-loop rollout, as `metrics.json` reports it), on the fast path it uses (compiled
     kernels where they apply) and on the reference path (torch MMD, the regressors' own predict);
  2. the online oracle's time per solve (the robust problem in the partial setting, as
     `algo=trajopt` solves it);
  3. the look-up table's time per trajectory (nearest stored plan by condition, over the
     generator's own plans);
  4. the ratios of means and of medians, each over all N x P measurements. Prints a markdown
     table and writes `bench_generation.json` into RUN_DIR (`python scripts/report.py collect`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402


def load_run(run: Path):
    from toil.cli import saved_run_config

    cfg = saved_run_config(run)
    if cfg is None:
        sys.exit(f"error: {run} has no .hydra/config.yaml or config.yaml (not a run directory)")
    return cfg


def generation_times(generator, tasks, max_steps: int, passes: int) -> tuple[np.ndarray, list]:
    """Per-trajectory policy time of every pass (passes x n) and the last pass's rollouts."""
    from toil.rollout import generator_policy, rollout

    times, rollouts = [], None
    for _ in range(passes):
        policy = generator_policy(generator)
        rollouts = [rollout(generator.domain, policy, task, max_steps) for task in tasks]
        times.append([r.control_time_s for r in rollouts])
    return np.array(times), rollouts


def oracle_times(oracle, domain, tasks, passes: int) -> np.ndarray:
    times = []
    for _ in range(passes):
        row = []
        for task in tasks:
            t0 = time.perf_counter()
            oracle.solve(np.asarray(domain.x0, float), task)
            row.append(time.perf_counter() - t0)
        times.append(row)
    return np.array(times)


def lookup_times(generator, tasks, passes: int) -> np.ndarray:
    from toil.algorithms.nearest import NearestPlanPolicy

    table = NearestPlanPolicy([c.trajectory for c in generator.controllers])
    times = []
    for _ in range(passes):
        row = []
        for task in tasks:
            t0 = time.perf_counter()
            table.plan_for(task.condition)
            row.append(time.perf_counter() - t0)
        times.append(row)
    return np.array(times)


def stats_of(prefix: str, t: np.ndarray) -> dict:
    return {f"{prefix}_mean_s": float(t.mean()), f"{prefix}_median_s": float(np.median(t))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run")
    parser.add_argument("--instances", type=int, default=None, help="the first N test instances (default: all)")
    parser.add_argument("--passes", type=int, default=1, help="passes over them, the same on every side")
    parser.add_argument("--oracle-threads", type=int, default=None,
                        help="the oracle's simulator threads (default: the run's domain.n_threads, as shipped)")
    args = parser.parse_args(argv)
    if (args.instances is not None and args.instances < 1) or args.passes < 1:
        sys.exit(f"error: --instances {args.instances} and --passes {args.passes} must be >= 1")
    run = Path(args.run)
    if not (run / "generator.npz").exists():
        sys.exit(f"error: {run} holds no generator.npz (train with algo=toil and save_generator=true)")
    import torch
    from hydra.utils import instantiate

    from toil.benchmarking import machine_description
    from toil.cli import build_domain, make_tasks
    from toil.generator import TrajectoryGenerator

    torch.set_num_threads(1)
    cfg = load_run(run)
    domain = build_domain(cfg)
    oracle_threads = getattr(domain, "n_threads", None)
    if oracle_threads is not None and args.oracle_threads is not None:
        domain.n_threads = oracle_threads = args.oracle_threads
    test = make_tasks(domain, cfg)[2][:args.instances]
    generator = TrajectoryGenerator.load(run / "generator.npz", domain)
    fast, rollouts = generation_times(generator, test, int(cfg.max_steps), args.passes)
    reference, ref_rollouts = generation_times(generator.with_compiled(False), test, int(cfg.max_steps), args.passes)
    # the compiled kernels sum in another order: equal to rounding, not bit for bit
    difference = max(float(np.max(np.abs(a.controls - b.controls), initial=0.0)) for a, b in zip(rollouts, ref_rollouts))
    same = difference <= 1e-9
    solve = oracle_times(instantiate(cfg.oracle, domain=domain, _convert_="all"), domain, test, args.passes)
    lookup = lookup_times(generator, test, args.passes)
    command = "python scripts/bench_generation.py " + " ".join(sys.argv[1:] if argv is None else argv)
    result = {"run": str(run), "command": command, "domain": domain.name, "setting": cfg.setting.name,
              "test_seed": int(cfg.test_seed), "n_instances": len(test), "passes": args.passes,
              "oracle_threads": oracle_threads,
              **stats_of("generation_fast", fast), **stats_of("generation_reference", reference),
              **stats_of("oracle", solve), **stats_of("lookup", lookup),
              "fast_equals_reference": bool(same), "fast_reference_max_control_difference": difference, "success": int(sum(r.success for r in rollouts)),
              "speedup_mean": float(solve.mean() / fast.mean()),
              "speedup_median": float(np.median(solve) / np.median(fast)), **machine_description()}
    threads = "" if oracle_threads is None else f", the oracle's simulator on {oracle_threads} thread(s)"
    print(f"`{command}` ({domain.name}, {cfg.setting.name}, test_seed {cfg.test_seed}: {len(test)} instances x "
          f"{args.passes} pass(es) on every side; the generator on one thread{threads})\n")
    print("| what | mean | median | speed-up vs the online oracle (mean / median) |")
    print("|---|---|---|---|")
    print(f"| online oracle | {solve.mean():.4f} s | {np.median(solve):.4f} s | 1x |")
    for label, t in (("generator, fast path", fast), ("generator, reference path", reference),
                     ("look-up table", lookup)):
        print(f"| {label} | {1e3 * t.mean():.4f} ms | {1e3 * np.median(t):.4f} ms | "
              f"{solve.mean() / t.mean():.0f}x / {np.median(solve) / np.median(t):.0f}x |")
    print(f"\nfast path gives the same controls as the reference (to 1e-9) on every trajectory: {same} "
          f"(largest difference {difference:.1e}); "
          f"success {result['success']}/{len(test)}")
    (run / "bench_generation.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    from toil.interrupt import stop_cleanly

    with stop_cleanly(anywhere=True):  # Ctrl-C / SIGTERM: one line, exit 130 / 143
        main()
