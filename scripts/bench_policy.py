#!/usr/bin/env python
"""Online speed, side by side in one run: oracles vs generators, per-step latency, batches.

    python scripts/bench_policy.py [--out DIR] [--n-test 50] [--ks 10,50,200] [--batches 1,64,1024]
                                   [--scale-ks 10,50,200,1000,10000] [--rounds 5] [--only-scale]
                                   [--instances dev|final]

On the airplane (observable, default layout and seeds) it prints:
  1. per test trajectory, on the same test instances: the online oracle's solve time for each
     oracle configuration (casadi cold as shipped; casadi_warm, warm-started from the nearest
     of the training solutions) and the generator's generation time for each learner (tvlqr,
     rf, mlp; compiled hot path, and the reference path for comparison), with the ratios;
  2. per-step latency (median, p99) split into selection and regression, K in --ks;
  3. batched throughput (control queries per second of `act_batch`), B in --batches;
  4. the exported ONNX graph (toil/export.py) of the tvlqr and mlp generators in onnxruntime:
     latency per step (B = 1) and per batch, its parity with `act` (skipped without onnxruntime);
  5. selection at scale: the compiled step with brute-force vs indexed selection
     (toil/selection_index.py) for K in --scale-ks, on the states visited by the test rollouts
     of that K's generator; wall-clock median, mean and p99 per step, the p99 over steps of each
     step's fastest pass (the machine is shared: this leaves out most preemptions), CPU time per
     step (thread_time over each pass) and the load average, `--rounds` passes of each
     alternating, and the controls,
     controller, coverage and knot of the two checked equal on every measured step
     (DIR/bench_policy_scale.json; --only-scale runs this section alone; with --instances final
     the states are those of the final test tasks, and `python scripts/report.py collect DIR`
     publishes the file).
     The large libraries are real plans: 10,000 tasks (`Stream.LARGE_LIBRARY` [seed, 7], speeds uniform
     over the domain's range) each solved by the warm-started oracle (`oracle=casadi_warm`,
     the same NLP and verification as the cold one, started from the nearest solution it has
     found); the first K make the K-controller library. Solved once, cached under DIR/cache;
     the built generators too (generator.npz).
Everything runs on one thread (torch.set_num_threads(1); the kernels are single-threaded).
Oracle trajectories are solved once and cached under DIR/cache (delete it to re-solve).
Generators use the training speeds of `seed=0` and the bandwidth `auto` picks there (0.1).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a checkout

import numpy as np  # noqa: E402
import torch  # noqa: E402

from toil.streams import Stream, rng  # noqa: E402

LEARNERS = ("tvlqr", "rf", "mlp")
BANDWIDTH = 0.1


def compose_config(overrides=()):
    from hydra import compose, initialize_config_dir

    from toil.cli import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def cached_trajectories(directory: Path, oracle, domain, tasks) -> list:
    """One oracle trajectory per task from x0, solved once and kept as oracle/NNNN.npz files."""
    from toil.oracle_store import load_trajectory, save_trajectory

    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for i, task in enumerate(tasks):
        path = directory / f"{i:04d}.npz"
        if path.is_file():
            traj, _ = load_trajectory(path)
        else:
            traj = oracle.solve(domain.x0, task)
            if not traj:
                continue
            save_trajectory(path, traj)
        out.append(traj)
    return out


def warm_library(directory: Path, domain, n: int, seed: int, start=()) -> list:
    """n real plans for a large library: tasks `Stream.LARGE_LIBRARY` [seed, 7], each solved by the
    warm-started oracle (`oracle=casadi_warm`, seeded with `start`, remembering each solution
    it finds) and verified like any oracle answer; cached as NNNN.npz under `directory`."""
    tasks = domain.sample_tasks(n, rng(seed, Stream.LARGE_LIBRARY))
    directory.mkdir(parents=True, exist_ok=True)
    if all((directory / f"{i:04d}.npz").is_file() or (directory / f"{i:04d}.failed").is_file() for i in range(n)):
        from toil.oracle_store import load_trajectory

        return [load_trajectory(directory / f"{i:04d}.npz")[0] for i in range(n) if (directory / f"{i:04d}.npz").is_file()]
    from toil.cli import instantiate_checked
    from toil.oracle_store import load_trajectory, save_trajectory

    warm = instantiate_checked(compose_config(["oracle=casadi_warm"]).oracle, domain=domain)
    for t in start:
        warm.remember_trajectory(t)
    out, t0 = [], time.perf_counter()
    for i, task in enumerate(tasks):
        path = directory / f"{i:04d}.npz"
        if path.is_file():
            traj, _ = load_trajectory(path)
            warm.remember_trajectory(traj)
        elif (directory / f"{i:04d}.failed").is_file():
            continue
        else:
            traj = warm.solve(domain.x0, task)
            if not traj:
                (directory / f"{i:04d}.failed").write_text("no plan\n")
                continue
            save_trajectory(path, traj)
        out.append(traj)
        if (i + 1) % 500 == 0:
            print(f"  library: {i + 1}/{n} tasks solved ({time.perf_counter() - t0:.0f} s)", flush=True)
    return out


def library_generator(cache: Path, domain, trajectories, spec):
    """`build_generator`, saved to (and loaded from) `cache` (the TVLQR fits of thousands of
    plans take minutes)."""
    from toil.generator import TrajectoryGenerator

    if cache.is_file():
        gen = TrajectoryGenerator.load(cache, domain)
        if len(gen) == len(trajectories):
            return gen
    gen = build_generator(domain, trajectories, spec)
    cache.parent.mkdir(parents=True, exist_ok=True)
    gen.save(cache)
    return gen


def scale_section(args, cfg, domain, test_tasks) -> list:
    """Brute-force vs indexed selection on the same visited states, alternating passes."""
    from toil.benchmarking import machine_description
    from toil.policy_paths import CompiledPath

    ks = [int(k) for k in args.scale_ks.split(",")]
    library = warm_library(args.out / "cache" / f"warm{max(ks)}_seed{cfg.seed}", domain, max(ks), cfg.seed)
    print(f"\n## Selection at scale: compiled step, brute-force vs indexed selection (µs per step, one thread), "
          f"states visited on the {len(test_tasks)} test rollouts (test_seed={cfg.test_seed}), "
          f"{args.rounds} alternating passes each")
    print("| K | selection | median | mean | p99 | p99 of each step's fastest pass | CPU mean | steps | uncovered "
          "| same controls | load |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for K in ks:
        gen = library_generator(args.out / "cache" / f"gen_tvlqr_warm{K}_seed{cfg.seed}.npz", domain, library[:K],
                                learner_spec("tvlqr"))
        policy = gen.compiled_policy
        paths = {m: CompiledPath(gen.controller_set, gen.rule, policy.with_index(m == "indexed"))
                 for m in ("brute_force", "indexed")}
        X, C = visited_queries(gen, test_tasks, cfg.max_steps, limit=args.steps)
        wall = {m: [] for m in paths}
        cpu = {m: [] for m in paths}
        outputs = {}
        for r in range(args.rounds + 1):  # round 0 warms caches (not counted)
            for m in (list(paths) if r % 2 else list(paths)[::-1]):
                act, clock, t = paths[m].act, time.perf_counter_ns, np.empty(len(X))
                out = []
                c0 = time.thread_time_ns()
                for i, (x, c) in enumerate(zip(X, C)):
                    t0 = clock()
                    u, dt, sel = act(x, c)
                    t[i] = clock() - t0
                    out.append((u, dt, sel))
                c1 = time.thread_time_ns()
                if r:
                    wall[m].append(t / 1e3)
                    cpu[m].append((c1 - c0) / len(X) / 1e3)
                outputs.setdefault(m, out)
        same = all(np.array_equal(a[0], b[0]) and a[1] == b[1] and tuple(a[2][:3]) == tuple(b[2][:3])
                   for a, b in zip(outputs["brute_force"], outputs["indexed"]))
        uncovered = int(sum(not o[2].covered for o in outputs["brute_force"]))
        for m in paths:
            v = np.concatenate(wall[m])
            # each step's fastest pass: what the step costs without the other processes of a
            # shared machine (a preemption seldom hits the same step in every pass)
            fastest = np.min(np.vstack(wall[m]), axis=0)
            row = {"command": args.command, "domain": domain.name, "setting": cfg.setting.name,
                   "test_seed": int(cfg.test_seed), "K": len(gen), "path": f"compiled/{m}",
                   "p50_us": pct(v, 50), "mean_us": float(v.mean()), "p99_us": pct(v, 99),
                   "p50_fastest_pass_us": pct(fastest, 50), "p99_fastest_pass_us": pct(fastest, 99),
                   "cpu_mean_us": float(np.mean(cpu[m])), "cpu_mean_us_per_pass": [float(c) for c in cpu[m]],
                   "p99_us_per_pass": [pct(w, 99) for w in wall[m]], "n_steps": int(len(X)),
                   "passes": args.rounds, "uncovered_steps": uncovered, "same_controls_as_brute_force": bool(same),
                   "default_selection": policy.selection_method,
                   # the machine is shared: the 1-minute load average beside the times
                   "load_average_1min": float(os.getloadavg()[0]), **machine_description()}
            rows.append(row)
            print(f"| {row['K']} | {m} | {row['p50_us']:.1f} | {row['mean_us']:.1f} | {row['p99_us']:.1f} "
                  f"| {row['p99_fastest_pass_us']:.1f} | {row['cpu_mean_us']:.1f} | {len(X)} | {uncovered} | {'yes' if same else 'NO'} "
                  f"| {row['load_average_1min']:.1f} |", flush=True)
        if not same:
            raise SystemExit(f"K = {K}: the indexed selection's controls differ from the brute force's")
    return rows


def build_generator(domain, trajectories, spec):
    from toil.generator import FeatureScaler, TrajectoryGenerator, build_local_controller

    scaler = FeatureScaler().fit(np.vstack([domain.features(t.states, t.condition) for t in trajectories]))
    fb = tuple(domain.observed_param_indices) if spec.feedback else ()
    gen = TrajectoryGenerator(domain, scaler, BANDWIDTH, spec, fb)
    for t in trajectories:
        gen.add(build_local_controller(domain, t, scaler, spec, fb))
    return gen.prepare()


def learner_spec(name: str, **regressor_overrides):
    from toil.cli import instantiate_checked

    cfg = compose_config([f"learner={name}"] + [f"learner.regressor.{k}={v}" for k, v in regressor_overrides.items()])
    return instantiate_checked(cfg.learner)


def time_oracle(oracle, domain, tasks) -> tuple[np.ndarray, int]:
    times, ok = [], 0
    for task in tasks:
        t0 = time.perf_counter()
        ok += bool(oracle.solve(domain.x0, task))
        times.append(time.perf_counter() - t0)
    return np.array(times), ok


def pct(a, q):
    return float(np.percentile(a, q))


def visited_queries(gen, tasks, max_steps, limit=1000):
    from toil.rollout import generator_policy, rollout

    policy = generator_policy(gen)
    X, C = [], []
    for task in tasks:
        r = rollout(gen.domain, policy, task, max_steps)
        X += list(r.states[:r.n_steps])
        C += [np.asarray(task.condition, float)] * r.n_steps
    return np.array(X[:limit]), np.array(C[:limit])


def step_latency(gen, X, C) -> dict:
    """Per call, in µs: selection (features + Alg. 2 + knot), regression (feed-forward +
    feedback + clip), and the whole public `act` (what a rollout times)."""
    policy = gen.compiled_policy
    sel_t, reg_t, act_t = [], [], []
    clock = time.perf_counter_ns
    for _ in range(2):  # the first pass warms caches
        sel_t.clear(), reg_t.clear(), act_t.clear()
        for x, c in zip(X, C):
            t0 = clock()
            k, _, knot = policy.select(x, c)
            t1 = clock()
            policy.control_at(x, c, k, knot)
            t2 = clock()
            gen.act(x, c)
            t3 = clock()
            sel_t.append(t1 - t0), reg_t.append(t2 - t1), act_t.append(t3 - t2)
    out = {}
    for name, values in (("selection", sel_t), ("regression", reg_t), ("step", act_t)):
        v = np.array(values) / 1e3
        out[name] = {"median_us": pct(v, 50), "p99_us": pct(v, 99)}
    return out


def reference_step_latency(gen, X, C, n=200) -> dict:
    ref = gen.with_compiled(False)
    v = []
    for x, c in list(zip(X, C))[:n]:
        t0 = time.perf_counter_ns()
        ref.act(x, c)
        v.append((time.perf_counter_ns() - t0) / 1e3)
    return {"median_us": pct(v, 50), "p99_us": pct(v, 99)}


def throughput(gen, X, C, B, min_time=0.3) -> float:
    reps = int(np.ceil(B / len(X)))
    Xb, Cb = np.tile(X, (reps, 1))[:B], np.tile(C, (reps, 1))[:B]
    gen.act_batch(Xb, Cb)
    n, t0 = 0, time.perf_counter()
    while True:
        gen.act_batch(Xb, Cb)
        n += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time and n >= 3:
            return n * B / elapsed


def onnx_section(generators, test_tasks, max_steps, batches, out_dir: Path) -> list:
    """Per-step and per-batch latency of each exportable generator's ONNX graph (one thread)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        print("\n(onnxruntime not installed: no ONNX rows; pip install -e \".[export]\")")
        return []
    from toil.export import ExportError, export_onnx, onnx_act, onnx_session, parity

    rows = []
    print(f"\n## Exported graph in onnxruntime (one thread; µs per call), {len(next(iter(generators.values())))} "
          "controllers, states visited on the test rollouts")
    print("| learner | step median | step p99 | act step median | " + " | ".join(f"B = {b} per call" for b in batches)
          + " | max abs diff vs act |")
    print("|---|---|---|---|" + "---|" * len(batches) + "---|")
    for name, gen in generators.items():
        try:
            path = export_onnx(gen, out_dir / f"{name}.onnx")
        except ExportError as exc:
            print(f"| {name} | not exported: {exc} |")
            continue
        session = onnx_session(path)
        X, C = visited_queries(gen, test_tasks, max_steps)
        check = parity(gen, session, X, C)
        one, ref = [], []
        for _ in range(2):  # the first pass warms caches
            one.clear(), ref.clear()
            for x, c in zip(X, C):
                xb, cb = x[None], c[None]
                t0 = time.perf_counter_ns()
                onnx_act(session, xb, cb)
                t1 = time.perf_counter_ns()
                gen.act(x, c)
                one.append((t1 - t0) / 1e3), ref.append((time.perf_counter_ns() - t1) / 1e3)
        per_batch = []
        for B in batches:
            reps = int(np.ceil(B / len(X)))
            Xb, Cb = np.tile(X, (reps, 1))[:B], np.tile(C, (reps, 1))[:B]
            onnx_act(session, Xb, Cb)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < 0.3 or n < 3:
                onnx_act(session, Xb, Cb)
                n += 1
            per_batch.append((time.perf_counter() - t0) / n * 1e6)
        diff = max(check["max_abs_control"], check["max_abs_duration"])
        print(f"| {name} | {pct(one, 50):.1f} | {pct(one, 99):.1f} | {pct(ref, 50):.1f} | "
              + " | ".join(f"{t:,.0f}" for t in per_batch) + f" | {diff:.1e} |")
        rows.append({"learner": name, "step_median_us": pct(one, 50), "step_p99_us": pct(one, 99),
                     "act_step_median_us": pct(ref, 50), "parity": check,
                     **{f"B{b}_us_per_call": t for b, t in zip(batches, per_batch)}})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_policy"))
    parser.add_argument("--n-test", type=int, default=50)
    parser.add_argument("--ks", default="10,50,200")
    parser.add_argument("--batches", default="1,64,1024")
    parser.add_argument("--scale-ks", default="10,50,200,1000,10000")
    parser.add_argument("--rounds", type=int, default=5, help="alternating passes per selection method (section 5)")
    parser.add_argument("--steps", type=int, default=1000, help="visited states timed per pass (section 5)")
    parser.add_argument("--only-scale", action="store_true", help="run section 5 alone")
    parser.add_argument("--instances", choices=["dev", "final"], default="dev",
                        help="the test tasks whose visited states are timed (docs/protocol.md); the "
                             "test count stays --n-test")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from toil.cli import build_domain, instantiate_checked, make_tasks
    from toil.rollout import generator_policy, rollout

    args.command = " ".join(["python scripts/bench_policy.py", *(argv if argv is not None else sys.argv[1:])])
    cfg = compose_config([f"instances={args.instances}", f"n_test={args.n_test}"])
    domain = build_domain(cfg)
    cold = instantiate_checked(cfg.oracle, domain=domain)
    train_tasks, _, test_tasks = make_tasks(domain, cfg)
    ks = [int(k) for k in args.ks.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    results = {"machine_note": "2-core CPU, one thread", "n_test": len(test_tasks)}
    t_start = time.perf_counter()
    if args.only_scale:
        scale = scale_section(args, cfg, domain, test_tasks)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_policy_scale.json").write_text(json.dumps(scale, indent=2) + "\n")
        print(f"\n({time.perf_counter() - t_start:.0f} s; numbers in {args.out / 'bench_policy_scale.json'})")
        return 0

    # 1. oracles and generators on the same test instances -------------------------------------
    train = cached_trajectories(args.out / "cache" / f"train_seed{cfg.seed}", cold, domain, train_tasks)
    cold_times, cold_ok = time_oracle(cold, domain, test_tasks)
    warm = instantiate_checked(compose_config(["oracle=casadi_warm", "oracle.remember=false"]).oracle, domain=domain)
    for t in train:  # the same offline data the generators get
        warm.remember_trajectory(t)
    warm_times, warm_ok = time_oracle(warm, domain, test_tasks)
    rows = [("online oracle: casadi (cold, as shipped)", cold_times, cold_ok / len(test_tasks)),
            (f"online oracle: casadi_warm ({warm.n_stored} stored solutions)", warm_times,
             warm_ok / len(test_tasks))]
    generators = {}
    for name in LEARNERS:
        gen = build_generator(domain, train, learner_spec(name))
        generators[name] = gen
        for label, g in ((f"TOIL {name} (compiled)", gen), (f"TOIL {name} (reference path)", gen.with_compiled(False))):
            policy = generator_policy(g)
            runs = [rollout(domain, policy, task, cfg.max_steps) for task in test_tasks]
            rows.append((label, np.array([r.control_time_s for r in runs]), float(np.mean([r.success for r in runs]))))
    cold_med, warm_med = np.median(cold_times), np.median(warm_times)
    print(f"\n## Online generation per trajectory, {len(test_tasks)} test speeds (test_seed={cfg.test_seed}), "
          f"{len(train)} controllers, bandwidth {BANDWIDTH}")
    print("| method | median ms | mean ms | p99 ms | success | x vs casadi (median) | x vs casadi_warm (median) |")
    print("|---|---|---|---|---|---|---|")
    results["generation"] = []
    for label, times, success in rows:
        med = float(np.median(times))
        print(f"| {label} | {1e3 * med:.3f} | {1e3 * times.mean():.3f} | {1e3 * pct(times, 99):.3f} | {success:.2f} "
              f"| {cold_med / med:.0f}x | {warm_med / med:.1f}x |")
        results["generation"].append({"method": label, "median_s": med, "mean_s": float(times.mean()),
                                      "success": success, "speedup_vs_casadi": float(cold_med / med),
                                      "speedup_vs_casadi_warm": float(warm_med / med)})

    # 2. per-step latency vs K -----------------------------------------------------------------------
    many_tasks = domain.sample_tasks(max(ks), rng(cfg.seed, Stream.LARGE_LIBRARY))
    many = cached_trajectories(args.out / "cache" / f"k{max(ks)}_seed{cfg.seed}", cold, domain, many_tasks)
    print(f"\n## Per-step latency (µs, one thread), states visited on the {len(test_tasks)} test rollouts")
    print("| K | learner | selection median | selection p99 | regression median | regression p99 "
          "| step median | step p99 | reference step median |")
    print("|---|---|---|---|---|---|---|---|---|")
    results["latency"] = []
    for K in ks:
        for name in LEARNERS:
            # the architecture, not the fit, sets the latency: MLPs for this table train briefly
            spec = learner_spec(name, max_iter=30) if name == "mlp" else learner_spec(name)
            gen = build_generator(domain, many[:K], spec)
            X, C = visited_queries(gen, test_tasks, cfg.max_steps)
            lat = step_latency(gen, X, C)
            ref = reference_step_latency(gen, X, C)
            print(f"| {len(gen)} | {name} | {lat['selection']['median_us']:.1f} | {lat['selection']['p99_us']:.1f} "
                  f"| {lat['regression']['median_us']:.1f} | {lat['regression']['p99_us']:.1f} "
                  f"| {lat['step']['median_us']:.1f} | {lat['step']['p99_us']:.1f} | {ref['median_us']:.0f} |")
            results["latency"].append({"K": len(gen), "learner": name, **lat, "reference_step": ref})

    # 3. batched throughput ------------------------------------------------------------------------
    print(f"\n## Batched throughput (control queries / s of act_batch, one thread), {len(train)} controllers")
    print("| learner | " + " | ".join(f"B = {b}" for b in batches) + " |")
    print("|---|" + "---|" * len(batches))
    results["throughput"] = []
    for name, gen in generators.items():
        X, C = visited_queries(gen, test_tasks, cfg.max_steps)
        qps = [throughput(gen, X, C, b) for b in batches]
        print(f"| {name} | " + " | ".join(f"{q:,.0f}" for q in qps) + " |")
        results["throughput"].append({"learner": name, **{f"B{b}": q for b, q in zip(batches, qps)}})

    # 4. the exported graph in onnxruntime ------------------------------------------------------
    results["onnx"] = onnx_section(generators, test_tasks, cfg.max_steps, batches, args.out)

    # 5. selection at scale: brute force vs the index ---------------------------------------------
    results["scale"] = scale_section(args, cfg, domain, test_tasks)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_policy_scale.json").write_text(json.dumps(results["scale"], indent=2) + "\n")

    results["bench_time_s"] = time.perf_counter() - t_start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_policy.json").write_text(json.dumps(results, indent=2) + "\n")
    print(f"\n({results['bench_time_s']:.0f} s; numbers in {args.out / 'bench_policy.json'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
