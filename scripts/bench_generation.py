#!/usr/bin/env python
"""Generation time against the online oracle, on the same test instances, in one run.

    python scripts/bench_generation.py RUN_DIR [--n-oracle 10] [--repeats 3]

RUN_DIR: a `train.py` run directory (or a benchmark's `toil/` sub-directory) holding
`generator.npz`. Any domain and setting. On this machine, now (the generator on one thread,
the oracle as the run shipped it, e.g. the hand's `domain.n_threads=2`, unless --oracle-threads):
  1. the generator's generation time per test trajectory (the sum of its per-step policy calls
     in a closed-loop rollout, as `metrics.json` reports it), on the fast path it uses (compiled
     kernels where they apply) and on the reference path (torch MMD, the regressors' own
     predict), best of --repeats passes over the run's test instances (and the first pass
     alone, which is what one evaluation measures);
  2. the online oracle's time per solve on the first --n-oracle of those instances (the robust
     problem in the partial setting, as `algo=trajopt` solves it);
  3. the ratio. Prints a markdown table and writes `bench_generation.json` into RUN_DIR.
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


def generation_times(generator, tasks, max_steps: int, repeats: int) -> tuple[np.ndarray, list, np.ndarray]:
    """Per-trajectory policy time: the best of `repeats` passes (each instance's minimum), the
    rollouts, and the first pass's times (what a single evaluation, as `metrics.json`, sees)."""
    from toil.rollout import generator_policy, rollout

    best, rollouts, first = None, None, None
    for _ in range(repeats):
        policy = generator_policy(generator)
        rollouts = [rollout(generator.domain, policy, task, max_steps) for task in tasks]
        t = np.array([r.control_time_s for r in rollouts])
        first = t if first is None else first
        best = t if best is None else np.minimum(best, t)
    return best, rollouts, first


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run")
    parser.add_argument("--n-oracle", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--oracle-threads", type=int, default=None,
                        help="the oracle's simulator threads (default: the run's domain.n_threads, as shipped)")
    args = parser.parse_args(argv)
    if args.n_oracle < 1 or args.repeats < 1:
        sys.exit(f"error: --n-oracle {args.n_oracle} and --repeats {args.repeats} must be >= 1")
    run = Path(args.run)
    if not (run / "generator.npz").exists():
        sys.exit(f"error: {run} holds no generator.npz (train with algo=toil and save_generator=true)")
    import torch
    from hydra.utils import instantiate

    from toil.cli import build_domain, make_tasks
    from toil.generator import TrajectoryGenerator

    torch.set_num_threads(1)
    cfg = load_run(run)
    domain = build_domain(cfg)
    oracle_threads = getattr(domain, "n_threads", None)
    if oracle_threads is not None and args.oracle_threads is not None:
        domain.n_threads = oracle_threads = args.oracle_threads
    test = make_tasks(domain, cfg)[2]
    generator = TrajectoryGenerator.load(run / "generator.npz", domain)
    fast, rollouts, fast_first = generation_times(generator, test, int(cfg.max_steps), args.repeats)
    reference, ref_rollouts, _ = generation_times(generator.with_compiled(False), test, int(cfg.max_steps), args.repeats)
    same = all(np.array_equal(a.controls, b.controls) for a, b in zip(rollouts, ref_rollouts))
    oracle = instantiate(cfg.oracle, domain=domain)
    solve = []
    for task in test[:args.n_oracle]:
        t0 = time.perf_counter()
        oracle.solve(np.asarray(domain.x0, float), task)
        solve.append(time.perf_counter() - t0)
    solve = np.array(solve)
    result = {"run": str(run), "domain": domain.name, "setting": cfg.setting.name, "n_test": len(test),
              "oracle_threads": oracle_threads,
              "generation_fast_mean_s": float(fast.mean()), "generation_fast_median_s": float(np.median(fast)),
              "generation_fast_first_pass_mean_s": float(fast_first.mean()),
              "generation_reference_mean_s": float(reference.mean()),
              "generation_reference_median_s": float(np.median(reference)),
              "fast_equals_reference": bool(same), "success": int(sum(r.success for r in rollouts)),
              "oracle_n": len(solve), "oracle_mean_s": float(solve.mean()), "oracle_median_s": float(np.median(solve)),
              "speedup_mean": float(solve.mean() / fast.mean()), "speedup_median": float(np.median(solve) / np.median(fast))}
    threads = "" if oracle_threads is None else f", the oracle's simulator on {oracle_threads} thread(s)"
    print(f"`python scripts/bench_generation.py {' '.join(sys.argv[1:])}` ({domain.name}, {cfg.setting.name}; "
          f"the generator on one thread{threads})\n")
    print("| what | mean | median | speed-up vs the online oracle (mean / median) |")
    print("|---|---|---|---|")
    print(f"| online oracle, {len(solve)} solves | {solve.mean():.3f} s | {np.median(solve):.3f} s | 1x |")
    print(f"| generator, fast path, {len(test)} trajectories | {1e3 * fast.mean():.3f} ms | "
          f"{1e3 * np.median(fast):.3f} ms | {result['speedup_mean']:.0f}x / {result['speedup_median']:.0f}x |")
    print(f"| generator, fast path, first pass only | {1e3 * fast_first.mean():.3f} ms | "
          f"{1e3 * np.median(fast_first):.3f} ms | {solve.mean() / fast_first.mean():.0f}x / "
          f"{np.median(solve) / np.median(fast_first):.0f}x |")
    print(f"| generator, reference path | {1e3 * reference.mean():.3f} ms | {1e3 * np.median(reference):.3f} ms | "
          f"{solve.mean() / reference.mean():.0f}x / {np.median(solve) / np.median(reference):.0f}x |")
    print(f"\nfast path gives the same controls as the reference on every trajectory: {same}; "
          f"success {result['success']}/{len(test)}")
    (run / "bench_generation.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
