#!/usr/bin/env python
"""Success against the oracle calls spent in training: every algorithm at every training budget.

    python scripts/budget.py [budget_grid=[1,2,5,10,20,40]] [budget_algos=[toil,nearest]] [overrides]
    python scripts/budget.py instances=final n_test=500     # reported numbers (docs/protocol.md)

For each n_train in `budget_grid` and each algorithm in `budget_algos` (any of `toil.cli.ALGORITHMS`
but trajopt, which trains on nothing, plus `toil_no_coverage`: TOIL with `algo.max_passes=0`, the
initial trajectories only), trains on the first n_train training tasks and evaluates on the same
test instances. `budget_dagger_max_n_train=K` leaves DAgger out above n_train=K (its labels cost an
oracle call each). Takes the overrides of scripts/train.py and scripts/benchmark.py; `algo.KEY=VALUE`
goes to the algorithms that have KEY (DAgger keeps its own defaults otherwise).

An oracle question an earlier row already answered (the initial trajectories of the shared
training tasks, DAgger's expert-followed first iteration at a smaller budget) is answered from its
saved result: still this row's call, its solve time charged to this row's training time.

Writes into its run directory: one sub-directory per row (`<algo>/n_train_<k>/`: metrics.json,
rollouts.npz, oracle/), `budget.json` (one row per algorithm and budget: `algo` (the row name),
`n_train`, `oracle_calls` (every call of training, DAgger's labels included), `success_rate`,
`success_ci` (Wilson 95%), `n_success`, `n_test`, `test_seed`, `instance_success`, `p_vs_toil`
(exact McNemar against the toil row of the same n_train; None on that row), `training_time_s`,
`command`), `budget.md` (the table) and `budget.png` (success against oracle calls, log x).
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
import numpy as np  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from toil.benchmarking import Variant, comparison_main, recorded_command, refuse_algo_choice, wilson_yerr  # noqa: E402
from toil.cli import CONF_DIR, fail  # noqa: E402

ALGO_OVERRIDES: list[str] = []
COMMAND_ARGS: list[str] = []
DEFAULT_RUN_DIR = "benchmarks/budget-${domain._target_}-${setting.name}/${now:%Y-%m-%d_%H-%M-%S}"
# rows that are not an algorithm of their own
EXTRA_VARIANTS = {"toil_no_coverage": Variant("toil_no_coverage", "toil", ("algo.max_passes=0",))}


def budget_variants(names) -> list[Variant]:
    from toil.cli import ALGORITHMS

    valid = [a for a in ALGORITHMS if a != "trajopt"] + list(EXTRA_VARIANTS)
    names = list(names)
    if "trajopt" in names:
        fail("invalid budget_algos: trajopt makes no training calls (its calls are online); "
             "scripts/benchmark.py compares it")
    unknown = [a for a in names if a not in valid]
    if unknown or not names or len(set(names)) != len(names):
        fail(f"invalid budget_algos={names}: expected distinct names from {', '.join(valid)}")
    return [EXTRA_VARIANTS.get(a) or Variant(a, a) for a in names]


def budget_grid(values) -> list[int]:
    try:
        grid = [int(v) for v in values]
    except (TypeError, ValueError):
        grid = []
    if not grid or any(k < 1 or k != v for k, v in zip(grid, values)) or len(set(grid)) != len(grid):
        fail(f"invalid budget_grid={list(values) if values is not None else None}: expected distinct integers >= 1")
    return sorted(grid)


def plan_rows(grid, variants, dagger_max) -> list[tuple[int, Variant]]:
    """(n_train, variant) in run order: budgets ascending, so a larger budget reuses a smaller one's answers."""
    return [(k, v) for k in grid for v in variants
            if not (v.algo == "dagger" and dagger_max is not None and k > dagger_max)]


def markdown_table(rows: list[dict], command: str, instances: str, skipped: list[str]) -> str:
    from toil.stats import format_p, format_rate

    first = rows[0]
    lines = [f"`{command}`", "",
             f"{first['domain']} ({first['setting']}), {instances} instances: {first['n_test']} test instances "
             f"(test_seed={first['test_seed']}), the same for every row; training on the first n_train training "
             "tasks (seed {}). Oracle calls: every call of training (TOIL's coverage calls, DAgger's labels). "
             "Success with its Wilson 95% interval; McNemar: exact two-sided test against TOIL at the same "
             "n_train on the paired instances.".format(first.get("seed", 0)), "",
             "| n_train | algorithm | oracle calls | success [Wilson 95%] | McNemar p vs TOIL | training | "
             "generation / trajectory (mean) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['n_train']} | {r['algo']} | {r['oracle_calls']} | "
                     f"{format_rate(r['n_success'], r['n_test'])} "
                     f"| {format_p(r.get('p_vs_toil'))} | {r['training_time_s']:.1f} s | "
                     f"{1e3 * r['generation_time_s']:.3f} ms |")
    names = list(dict.fromkeys(r["algo"] for r in rows))
    grid = sorted({r["n_train"] for r in rows})
    by = {(r["algo"], r["n_train"]): r for r in rows}
    lines += ["", "Success rate (oracle calls) by n_train:", "",
              "| algorithm | " + " | ".join(f"n_train={k}" for k in grid) + " |",
              "|---|" + "---|" * len(grid)]
    for name in names:
        cells = [f"{by[name, k]['success_rate']:.2f} ({by[name, k]['oracle_calls']})" if (name, k) in by else "-"
                 for k in grid]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    reused = sum(r.get("oracle_calls_reused", 0) for r in rows)
    if reused:
        lines += ["", f"{reused} oracle answers were reused from an earlier row (the same question), their solve "
                      "time charged to that row's training time."]
    if skipped:
        lines += ["", "Not run: " + "; ".join(skipped) + "."]
    return "\n".join(lines) + "\n"


def plot_budget(rows: list[dict], path: Path, instances: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name in dict.fromkeys(r["algo"] for r in rows):
        mine = sorted((r for r in rows if r["algo"] == name), key=lambda r: (r["oracle_calls"], r["n_train"]))
        x = np.array([max(r["oracle_calls"], 1) for r in mine], float)
        y = np.array([r["success_rate"] for r in mine])
        ci = np.array([r["success_ci"] for r in mine])
        # a variant (toil_no_coverage) dashed, drawn on top of its algorithm's line
        variant = mine[0].get("algorithm", name) != name
        ax.errorbar(x, y, yerr=wilson_yerr(y, ci), marker="o", ms=4, capsize=3,
                    lw=2.5 if name == "toil" else 1.2, ls="--" if variant else "-",
                    zorder=4 if variant else 3 if name == "toil" else 2, label=name)
    ax.set_xscale("log")
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlabel("oracle calls in training (log)")
    ax.set_ylabel("success rate")
    first = rows[0]
    ax.set_title(f"{first['domain']} ({first['setting']}), {instances} instances: test_seed={first['test_seed']}, "
                 f"n_test={first['n_test']}; Wilson 95%", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return ax


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    from toil.benchmarking import add_paired_statistics, compose_variant, progress_line, run_variant
    from toil.evaluation import save_json

    started = time.perf_counter()
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    overrides = list(hydra_cfg.overrides.task)
    refuse_algo_choice(overrides, "the budget runs several algorithms; choose them with budget_algos=[...]")
    if any(o.split("=", 1)[0].lstrip("+~") == "n_train" for o in overrides):
        fail("invalid n_train=...: the budget sets n_train from budget_grid=[...]")
    variants = budget_variants(cfg.budget_algos)
    grid = budget_grid(cfg.budget_grid)
    dagger_max = cfg.get("budget_dagger_max_n_train", None)
    if dagger_max is not None and (isinstance(dagger_max, bool) or not isinstance(dagger_max, int) or dagger_max < 1):
        fail(f"invalid budget_dagger_max_n_train={dagger_max!r}: expected null or an integer >= 1")
    plan = plan_rows(grid, variants, dagger_max)
    skipped = ([f"dagger at n_train > {dagger_max} (budget_dagger_max_n_train)"]
               if len(plan) < len(grid) * len(variants) else [])
    instances = hydra_cfg.runtime.choices.get("instances", "dev")
    command = recorded_command("budget.py", COMMAND_ARGS)
    print(f"budget -> {run_dir}: {len(plan)} rows, n_train in {grid}, {[v.name for v in variants]}", flush=True)
    rows = []
    for k, variant in plan:
        row_cfg = compose_variant(Variant(variant.name, variant.algo, (*variant.overrides, f"n_train={k}")),
                                  overrides, ALGO_OVERRIDES)
        row = run_variant(row_cfg, run_dir / variant.name / f"n_train_{k}", variant.name,
                          reuse_from=[run_dir / r["algo"] / f"n_train_{r['n_train']}" / "oracle" for r in rows])
        row.update(algorithm=row["algo"], algo=variant.name, overrides=list(variant.overrides), seed=row_cfg.seed,
                   instances=instances, command=command)
        rows.append(row)
        print(progress_line(len(rows), len(plan), row, started, f"{variant.name} n_train={k}"), flush=True)
    for k in grid:  # paired tests against the toil row of the same budget
        add_paired_statistics([r for r in rows if r["n_train"] == k], reference="toil")
    for r in rows:
        r.setdefault("p_vs_toil", None)
    save_json(run_dir / "budget.json", rows)
    table = markdown_table(rows, command, instances, skipped)
    (run_dir / "budget.md").write_text(table)
    plot_budget(rows, run_dir / "budget.png", instances)
    print(table)
    print(f"budget done in {time.perf_counter() - started:.0f} s -> {run_dir}", flush=True)


if __name__ == "__main__":
    comparison_main(main, DEFAULT_RUN_DIR, ALGO_OVERRIDES, COMMAND_ARGS)
