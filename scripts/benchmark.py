#!/usr/bin/env python
"""Run every algorithm on the same training tasks and the same test tasks, side by side.

    python scripts/benchmark.py domain=airplane setting=observable [benchmark_algos=[toil,trajopt]] [overrides]

Writes into its run directory: one sub-directory per algorithm (metrics.json, rollouts.npz,
the usual outputs), `benchmark.json` (one row per algorithm: `success_rate`, `success_ci`
(Wilson 95%), `p_vs_toil` (exact McNemar against TOIL on the paired instances), per-instance
`instance_success`, oracle calls, generation time mean and median, the command),
`benchmark.md` (the table, with the exact command on top) and `success.png` (with the
intervals). Reported numbers come from the final instances: add `instances=final` (and the
instance count docs/protocol.md gives for the domain). Algorithms run one after another in this one process, so timings share a
machine and nothing else of ours competes with them. The algorithms share their training
tasks: an oracle question an earlier algorithm already answered (the initial trajectories)
is answered from its saved result, still counted as this algorithm's call, and its solve
time is added to this algorithm's training time (`oracle_calls_reused`). The look-up table and
the supervised regressor, run after TOIL, are given the oracle answers TOIL had
(`algo.answers_from`: TOIL's calls, their solve time charged; the table uses the plans solved
from the start, `oracle_answers_used`).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
import numpy as np  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from toil.benchmarking import comparison_main, recorded_command, refuse_algo_choice  # noqa: E402
from toil.cli import CONF_DIR, fail  # noqa: E402

# `algo.KEY=VALUE` arguments, taken out of argv so the top-level compose does not reject them
DEFAULT_RUN_DIR = "benchmarks/${domain._target_}-${setting.name}/${now:%Y-%m-%d_%H-%M-%S}"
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


GIVEN_TOILS_ANSWERS = ("nearest", "supervised")  # baselines given the oracle answers TOIL had (algo.answers_from)


def run_algorithm(algo: str, overrides: list[str], run_dir: Path, reuse_from=(), toil_ran=False) -> dict:
    from toil.benchmarking import Variant, compose_variant, run_variant

    own = (f"algo.answers_from={run_dir / 'toil'}",) if toil_ran and algo in GIVEN_TOILS_ANSWERS else ()
    cfg = compose_variant(Variant(algo, algo, own), overrides, ALGO_OVERRIDES)
    metrics = run_variant(cfg, run_dir / algo, algo, reuse_from=reuse_from)
    print(f"  {algo:<11} success {metrics['n_success']}/{metrics['n_test']}  generation "
          f"{1e3 * metrics['generation_time_s']:.3f} ms  training {metrics['training_time_s']:.1f} s  "
          f"oracle calls {metrics['oracle_calls']}", flush=True)
    return metrics


def markdown_table(results: list[dict], command: str) -> str:
    from toil.benchmarking import results_table

    first = results[0]
    lines = [f"`{command}`", "",
             f"{first['domain']} ({first['setting']}): {first['n_test']} test instances (test_seed={first['test_seed']}), "
             f"the same for every row; {first['n_train']} training tasks. Success with its Wilson 95% interval; "
             "McNemar: exact two-sided test against TOIL on the paired instances. Generation: one pass over "
             "the test instances for every row (online oracle: its solve; look-up table: its look-up).", "",
             *results_table(results)]
    reused = [f"{r['name']}: {r['oracle_calls_reused']}" for r in results if r.get("oracle_calls_reused")]
    if reused:
        lines += ["", "Oracle answers reused from an earlier row (same question; their solve time charged to "
                      "training): " + ", ".join(reused) + "."]
    build = [r["oracle_build_time_s"] for r in results if r.get("oracle_build_time_s")]
    per_call = [r["oracle_time_per_call_s"] for r in results if r.get("oracle_time_per_call_s")]
    if build and per_call:
        lines += ["", f"Oracle: one-off build {1e3 * max(build):.0f} ms (not in any column above); "
                      f"mean time per call {1e3 * sum(per_call) / len(per_call):.1f} ms."]
    paper = PAPER.get((first["domain"], first["setting"]))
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

    from toil.benchmarking import wilson_yerr

    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = [r["algo"] for r in results]
    rates = np.array([r["success_rate"] for r in results])
    ci = np.array([r["success_ci"] for r in results])
    ax.bar(names, rates, yerr=wilson_yerr(rates, ci), capsize=4,
           color=["#444" if n == "trajopt" else "#1f77b4" if n == "toil" else "#999" for n in names])
    for i, v in enumerate(rates):
        ax.text(i, min(ci[i, 1] + 0.02, 1.04), f"{v:.2f}", ha="center")
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("success rate")
    ax.set_title(f"{results[0]['domain']} ({results[0]['setting']}), {results[0]['n_test']} test instances "
                 f"(test_seed={results[0]['test_seed']}), Wilson 95%", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    from toil.benchmarking import add_paired_statistics
    from toil.cli import ALGORITHMS
    from toil.evaluation import save_json

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    overrides = list(HydraConfig.get().overrides.task)
    refuse_algo_choice(overrides, "the benchmark runs every algorithm; choose them with benchmark_algos=[...]")
    algos = list(cfg.benchmark_algos)
    unknown = [a for a in algos if a not in ALGORITHMS]
    if unknown:
        fail(f"invalid benchmark_algos={algos}: unknown {unknown}, valid are {', '.join(ALGORITHMS)}")
    command = recorded_command("benchmark.py", COMMAND_ARGS)
    print(f"benchmark -> {run_dir}")
    results = []
    for a in algos:  # later algorithms reuse earlier ones' answers to the same oracle question
        results.append(run_algorithm(a, overrides, run_dir, reuse_from=[run_dir / r["algo"] / "oracle" for r in results],
                                     toil_ran=any(r["algo"] == "toil" for r in results)))
    add_paired_statistics(results)
    for r in results:
        r["command"] = command
    save_json(run_dir / "benchmark.json", results)
    (run_dir / "benchmark.md").write_text(markdown_table(results, command))
    plot_success(results, run_dir / "success.png")
    print(markdown_table(results, command))


if __name__ == "__main__":
    comparison_main(main, DEFAULT_RUN_DIR, ALGO_OVERRIDES, COMMAND_ARGS)
