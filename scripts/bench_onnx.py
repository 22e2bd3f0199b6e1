#!/usr/bin/env python
"""Per-step speed of an exported generator under onnxruntime, beside the generator's own path.

    python scripts/bench_onnx.py RUN_DIR [RUN_DIR ...] [--out FILE] [--batch 1024] [--repeats 3]

For each run directory (a scripts/train.py run with generator.npz and rollouts.npz) it exports
the generator (toil/export.py), checks parity on every step of the run's test rollouts, and
times, one thread each, on the states those rollouts acted on:
  - `act`: the generator's own per-step call on its policy path (compiled / row_kernels), with
    the per-episode memory where the rule is stateful;
  - onnxruntime, B = 1, at every graph optimization level (disabled, basic = constant folding
    and redundant-node removal, extended = fused nodes, all = with layout changes), each
    step's per-episode state fed back from the last step's outputs;
  - onnxruntime, B = `--batch` rows per call (the same states tiled), at the best level: µs per
    call and per row.
Medians over the steps of `--repeats` passes after a warm one. Writes one JSON (default
benchmarks/bench_onnx.json) with every number, the machine's load and each run's parity.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

LEVELS = ("disable", "basic", "extended", "all")


def session_at(path, level: str):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = {"disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                                     "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                                     "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                                     "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}[level]
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def time_onnx_steps(session, episodes, stateful: bool) -> list[float]:
    """µs per B = 1 call over every step of every episode, the per-episode state fed back."""
    names = [o.name for o in session.get_outputs()]
    out = []
    for states, cond in episodes:
        c = np.ascontiguousarray(np.atleast_1d(cond)[None], dtype=float)
        index, knot = np.full(1, -1, np.int64), np.full(1, -1, np.int64)
        for x in states:
            feed = {"state": np.ascontiguousarray(x[None], dtype=float), "condition": c}
            if stateful:
                feed["memory_index"], feed["memory_knot"] = index, knot
            t0 = time.perf_counter_ns()
            res = session.run(names, feed)
            out.append((time.perf_counter_ns() - t0) / 1e3)
            index, knot = res[2], res[3]
    return out


def time_act_steps(generator, episodes) -> list[float]:
    out = []
    for states, cond in episodes:
        memory = generator.new_memory() if generator.rule.stateful else None
        c = np.atleast_1d(np.asarray(cond, float))
        for x in states:
            t0 = time.perf_counter_ns()
            generator.act(x, c, memory=memory)
            out.append((time.perf_counter_ns() - t0) / 1e3)
    return out


def time_batch(session, episodes, B: int, stateful: bool) -> float:
    """µs per call of B rows (the visited states tiled), at least 0.3 s of calls."""
    X = np.vstack([s for s, _ in episodes])
    C = np.vstack([np.repeat(np.atleast_1d(c)[None], len(s), 0) for s, c in episodes])
    reps = int(np.ceil(B / len(X)))
    feed = {"state": np.ascontiguousarray(np.tile(X, (reps, 1))[:B]),
            "condition": np.ascontiguousarray(np.tile(C, (reps, 1))[:B])}
    if stateful:
        feed["memory_index"] = feed["memory_knot"] = np.full(B, -1, np.int64)
    session.run(None, feed)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < 0.3 or n < 3:
        session.run(None, feed)
        n += 1
    return (time.perf_counter() - t0) / n * 1e6


def bench_run(run_dir: Path, out_dir: Path, batch: int, repeats: int) -> dict:
    from toil.cli import build_domain
    from toil.export import export_onnx, onnx_session, parity, rollout_episodes
    from toil.generator import TrajectoryGenerator

    from toil.run_config import load_run_config

    cfg = load_run_config(run_dir / ".hydra" / "config.yaml")  # only our targets are built
    generator = TrajectoryGenerator.load(run_dir / "generator.npz", build_domain(cfg))
    path = export_onnx(generator, out_dir / f"{run_dir.name}.onnx")
    episodes = rollout_episodes(run_dir / "rollouts.npz")
    stateful = generator.rule.stateful
    check = parity(generator, onnx_session(path), episodes)
    med = lambda v: float(np.median(v))  # noqa: E731
    act = [med(time_act_steps(generator, episodes)) for _ in range(repeats + 1)][1:]
    row = {"run_dir": str(run_dir), "domain": generator.domain.name, "setting": str(cfg.setting.name),
           "learner": generator.spec.name, "detector": generator.selector.kind, "n_controllers": len(generator),
           "stateful": stateful, "policy_path": generator.policy_path, "parity": check,
           "n_steps": int(sum(len(s) for s, _ in episodes)), "act_step_median_us": min(act), "onnx": {}}
    print(f"{run_dir}: {generator.domain.name} {cfg.setting.name}, {len(generator)} controllers, "
          f"{generator.spec.name} / {generator.selector.kind}, path {generator.policy_path}: act {min(act):.1f} µs; "
          f"parity {check}", flush=True)
    for level in LEVELS:
        session = session_at(path, level)
        steps = [med(time_onnx_steps(session, episodes, stateful)) for _ in range(repeats + 1)][1:]
        row["onnx"][level] = {"step_median_us": min(steps)}
        print(f"  onnxruntime {level:>8}: {min(steps):.1f} µs per step", flush=True)
    best = min(LEVELS, key=lambda lv: row["onnx"][lv]["step_median_us"])
    per_call = time_batch(session_at(path, best), episodes, batch, stateful)
    row.update({"best_level": best, "onnx_step_over_act": row["onnx"][best]["step_median_us"] / min(act),
                f"B{batch}_us_per_call": per_call, f"B{batch}_us_per_row": per_call / batch})
    print(f"  best {best}: {row['onnx_step_over_act']:.2f}x act; B = {batch}: {per_call:,.0f} µs per call, "
          f"{per_call / batch:.2f} µs per row", flush=True)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/bench_onnx.json"))
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    for d in args.run_dirs:
        if not (d / "generator.npz").is_file() or not (d / "rollouts.npz").is_file():
            print(f"invalid run dir {str(d)!r}: expected generator.npz and rollouts.npz (a scripts/train.py run)",
                  file=sys.stderr)
            return 2
    if args.batch < 1 or args.repeats < 1:
        print(f"invalid --batch {args.batch} / --repeats {args.repeats}: expected integers >= 1", file=sys.stderr)
        return 2
    try:
        import onnxruntime
    except ImportError as exc:
        print(f"bench_onnx needs onnxruntime ({exc}): pip install -e \".[export]\"", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for d in args.run_dirs:
        rows.append(bench_run(d, args.out.parent, args.batch, args.repeats))
        meta = {"command": "python scripts/bench_onnx.py " + " ".join(sys.argv[1:] if argv is None else argv),
                "onnxruntime": onnxruntime.__version__, "load_average": list(os.getloadavg()),
                "cpu_count": os.cpu_count(), "batch": args.batch, "repeats": args.repeats}
        args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))  # after every run: nothing lost
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    from toil.interrupt import stop_cleanly

    with stop_cleanly(anywhere=True):
        raise SystemExit(main())
