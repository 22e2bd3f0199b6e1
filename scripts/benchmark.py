#!/usr/bin/env python
"""Run every algorithm on the same training tasks and the same test tasks, side by side.

    python scripts/benchmark.py domain=airplane setting=observable [benchmark_algos=[toil,trajopt]] [overrides]

Writes into its run directory: one sub-directory per algorithm (metrics.json, rollouts.npz,
the usual outputs), `benchmark.json` (one entry per algorithm), `benchmark.md` (the paper's
table columns plus success rate and speed-up, with the exact command on top) and
`success.png`. Algorithms run one after another in this one process, so timings share a
machine and nothing else of ours competes with them. The algorithms share their training
tasks: an oracle question an earlier algorithm already answered (the initial trajectories)
is answered from its saved result, still counted as this algorithm's call, and its solve
time is added to this algorithm's training time (`oracle_calls_reused`).
"""

import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from toil.cli import CONF_DIR, check_group_choices, fail  # noqa: E402

# `algo.KEY=VALUE` arguments, taken out of argv so the top-level compose does not reject them
ALGO_OVERRIDES: list[str] = []
COMMAND_ARGS: list[str] = []

# the paper's numbers (MATLAB + SNOPT, its machine), for the README's side-by-side tables
PAPER = {
    ("airplane", "observable"): {"toil": (2.73, 64.53 * 60, 32), "dagger": (2.10, 375.01 * 60, 186),
                                 "supervised": (1.57, 60.50 * 60, 30), "trajopt": (121.31, 0.0, 0)},
    ("airplane", "partial"): {"toil": (8.40, 273 * 60, 37), "dagger": (7.84, 1720.30 * 60, 233),
                              "supervised": (1.75, 221.50 * 60, 30), "trajopt": (443.12, 0.0, 0)},
    ("manip", "observable"): {"toil": (1.10, 1012 * 60, 44), "dagger": (1.04, 1320 * 60, 60),
                              "supervised": (0.45, 880 * 60, 40), "trajopt": (1302.0, 0.0, 0)},
    ("manip", "partial"): {"toil": (1.16, 1978 * 60, 46), "dagger": (1.04, 2580 * 60, 60),
                           "supervised": (0.45, 1720 * 60, 40), "trajopt": (2628.0, 0.0, 0)},
}


def run_algorithm(algo: str, overrides: list[str], run_dir: Path, reuse_from=()) -> dict:
    from hydra import compose

    from toil.cli import ALGORITHMS, charge_reused_calls, prepare
    from toil.evaluation import rollout_metrics, save_json, save_rollouts

    common = [o for o in overrides if not o.startswith(("benchmark_algos=", "algo="))]
    algo_keys = compose("config", overrides=common + [f"algo={algo}"]).algo
    # `algo.KEY=VALUE` applies to the algorithms that have KEY (e.g. algo.iterations: dagger only)
    own = [o for o in ALGO_OVERRIDES if o.split("=", 1)[0][5:] in algo_keys]
    cfg = compose("config", overrides=common + [f"algo={algo}"] + own)
    sub = run_dir / algo
    sub.mkdir(parents=True, exist_ok=True)
    (sub / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    ctx = prepare(cfg, sub, reuse_from=reuse_from)
    t0 = time.perf_counter()
    rollouts, metrics, _ = ALGORITHMS[algo](ctx)
    wall = time.perf_counter() - t0
    metrics = {"algo": algo, "domain": ctx.domain.name, "setting": cfg.setting.name,
               "learner": metrics.pop("learner", ctx.spec.name), **metrics, **rollout_metrics(rollouts),
               "oracle_build_time_s": getattr(ctx.ledger.oracle, "build_time_s", None)}
    evaluation_wall = wall - metrics["training_time_s"]
    metrics["simulation_time_s"] = max(evaluation_wall / len(rollouts) - metrics["generation_time_s"], 0.0)
    # an answer reused from an earlier algorithm of this benchmark (same training task) is
    # still this algorithm's oracle call: its solve time is charged as if it were solved again
    charge_reused_calls(metrics, ctx.ledger)
    calls = metrics["oracle_calls"] + metrics.get("online_oracle_calls", 0)
    solve_time = ctx.ledger.solve_time_s + ctx.ledger.reused_time_s
    metrics["oracle_time_per_call_s"] = solve_time / calls if calls else None
    save_rollouts(sub / "rollouts.npz", ctx.domain, rollouts, cfg.setting.name)
    save_json(sub / "metrics.json", metrics)
    print(f"  {algo:<11} success {metrics['success_rate']:.2f}  generation "
          f"{1e3 * metrics['generation_time_s']:.3f} ms  training {metrics['training_time_s']:.1f} s  "
          f"oracle calls {metrics['oracle_calls']}", flush=True)
    return metrics


def markdown_table(results: list[dict], command: str) -> str:
    by_algo = {r["algo"]: r for r in results}
    base = by_algo.get("trajopt", {}).get("generation_time_s")
    lines = [f"`{command}`", "",
             "| Algorithm | Trajectory Generation Time | Training Time | Number of Traj Opt Calls | "
             "Success Rate | Speed-up vs TrajOpt | Simulation time / trajectory |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        speed = f"{base / r['generation_time_s']:.0f}x" if base and r["algo"] != "trajopt" else "-"
        calls = r["oracle_calls"] if r["algo"] != "trajopt" else f"0 ({r.get('online_oracle_calls', 0)} online)"
        if r.get("oracle_calls_reused"):
            calls = f"{calls} ({r['oracle_calls_reused']} reused, their time charged)"
        lines.append(f"| {r['algo']}{'/' + r['learner'] if r.get('learner') else ''} | "
                     f"{1e3 * r['generation_time_s']:.3f} ms | {r['training_time_s']:.1f} s | {calls} | "
                     f"{r['success_rate']:.2f} ({r['n_success']}/{r['n_test']}) | {speed} | "
                     f"{1e3 * r['simulation_time_s']:.2f} ms |")
    build = [r["oracle_build_time_s"] for r in results if r.get("oracle_build_time_s")]
    per_call = [r["oracle_time_per_call_s"] for r in results if r.get("oracle_time_per_call_s")]
    lines += ["", f"Oracle: one-off NLP build {1e3 * max(build):.0f} ms (not in any column above); "
                  f"mean time per call {1e3 * sum(per_call) / len(per_call):.1f} ms." if build and per_call else ""]
    paper = PAPER.get((results[0]["domain"], results[0]["setting"]))
    if paper:
        lines += ["", "The paper's numbers (its own machine and MATLAB/SNOPT implementation):", "",
                  "| Algorithm | Trajectory Generation Time | Training Time | Number of Traj Opt Calls |",
                  "|---|---|---|---|"]
        for algo, (gen, train, calls) in paper.items():
            lines.append(f"| {algo} | {gen:.2f} s | {train / 60:.2f} min | {calls} |")
    return "\n".join(lines) + "\n"


def plot_success(results: list[dict], path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = [r["algo"] for r in results]
    rates = [r["success_rate"] for r in results]
    ax.bar(names, rates, color=["#444" if n == "trajopt" else "#1f77b4" if n == "toil" else "#999" for n in names])
    for i, v in enumerate(rates):
        ax.text(i, v + 0.02, f"{v:.2f}", ha="center")
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("success rate")
    ax.set_title(f"{results[0]['domain']} ({results[0]['setting']}), {results[0]['n_test']} test instances")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    from toil.cli import ALGORITHMS
    from toil.evaluation import save_json

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    overrides = list(HydraConfig.get().overrides.task)
    if any(o.startswith("algo=") for o in overrides):
        fail("invalid algo=...: the benchmark runs every algorithm; choose them with benchmark_algos=[...]")
    algos = list(cfg.benchmark_algos)
    unknown = [a for a in algos if a not in ALGORITHMS]
    if unknown:
        fail(f"invalid benchmark_algos={algos}: unknown {unknown}, valid are {', '.join(ALGORITHMS)}")
    command = "python scripts/benchmark.py " + " ".join(shlex.quote(a) for a in COMMAND_ARGS)
    print(f"benchmark -> {run_dir}")
    results = []
    for a in algos:  # later algorithms reuse earlier ones' answers to the same oracle question
        results.append(run_algorithm(a, overrides, run_dir, reuse_from=[run_dir / r["algo"] / "oracle" for r in results]))
    save_json(run_dir / "benchmark.json", results)
    (run_dir / "benchmark.md").write_text(markdown_table(results, command))
    plot_success(results, run_dir / "success.png")
    print(markdown_table(results, command))


if __name__ == "__main__":
    check_group_choices(sys.argv[1:])
    ALGO_OVERRIDES.extend(a for a in sys.argv[1:] if a.startswith("algo."))
    COMMAND_ARGS.extend(a for a in sys.argv[1:] if not a.startswith("hydra.run.dir=${"))
    sys.argv[1:] = [a for a in sys.argv[1:] if not a.startswith("algo.")]
    if not any(a.startswith("hydra.run.dir=") for a in sys.argv[1:]):
        sys.argv.append("hydra.run.dir=benchmarks/${domain._target_}-${setting.name}/${now:%Y-%m-%d_%H-%M-%S}")
    main()
