#!/usr/bin/env python
"""What each part of TOIL contributes: TOIL's default config with one part changed per row.

    python scripts/ablation.py [ablation_rows=[toil,no_feedback,no_coverage]] [overrides]
    python scripts/ablation.py instances=final n_test=500    # reported numbers (docs/protocol.md)

Rows, each relative to the default TOIL config of the chosen domain and setting (whatever the
command line composes: `domain=manip experiment=manip` ablates the hand's defaults):
- `toil`: the defaults;
- `no_feedback`: `learner.feedback=false`, no TVLQR correction (with `learner=tvlqr`: the
  selected controller's nominal knot control only, re-selected every step);
- `no_coverage`: `algo.max_passes=0`, the initial trajectories only (no coverage call);
- `paper_selection`: the paper's selection rule (Algorithm 2: not sticky, no knot progress, no
  knot query, least-score fallback, condition weight 1, no identification): differs only on a
  domain with `selection_defaults` (the hand) or a command that sets the selection
  (`experiment=airplane_partial`);
- `no_identify`, `identify_plan`: `detector.identify=none` / `plan` (only where the command sets
  `detector.identify`, e.g. `experiment=airplane_partial`: the transitions identify the hidden
  parameter within the whole library / within the first pick's plan);
- `median_bandwidth`: `detector.bandwidth=median` (the paper's heuristic) instead of validation;
- `learner_tvlqr`, `learner_rf`, `learner_mlp`: `learner=<that>` (the default learner's row is skipped);
- `detector_knn`: `detector=knn`, the k-NN coverage test instead of MMD;
- `detector_ensemble`: `detector=ensemble`, ensemble disagreement instead of MMD (docs/neural.md);
- `nearest`: the look-up table (the initial plan with the nearest condition, open loop), a reference.
A row whose effective config is TOIL's on this domain (a learner that is the default, the paper's
rule where the domain has no selection defaults) is not run and is named in ablation.md.
`algo.KEY=VALUE` goes to the rows whose algorithm has KEY; a row's own overrides win.

Rows reuse earlier rows' answers to identical oracle questions (the shared initial trajectories),
still counted as the row's calls, their solve time charged to its training time.

Writes into its run directory: one sub-directory per row (metrics.json, rollouts.npz, oracle/),
`ablation.json` (benchmark.json's row format plus `name` and `overrides`: `success_ci` (Wilson
95%), `p_vs_toil` (exact McNemar against the toil row on the paired instances; every row but
toil's), `instance_success`, oracle calls, generation times, `command`), `ablation.md` (the table)
and `ablation.png` (success per row with its interval).
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
import numpy as np  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from toil.benchmarking import Variant, comparison_main, recorded_command, refuse_algo_choice, wilson_yerr  # noqa: E402
from toil.cli import CONF_DIR, fail  # noqa: E402

ALGO_OVERRIDES: list[str] = []
COMMAND_ARGS: list[str] = []
DEFAULT_RUN_DIR = "benchmarks/ablation-${domain._target_}-${setting.name}/${now:%Y-%m-%d_%H-%M-%S}"
PAPER_SELECTION = ("detector.sticky=false", "detector.progress=false", "detector.knot_query=false",
                   "detector.fallback=least_score", "detector.condition_weight=1", "detector.identify=none")
ROWS = {v.name: v for v in (
    Variant("toil", "toil"),
    Variant("no_feedback", "toil", ("learner.feedback=false",)),
    Variant("no_coverage", "toil", ("algo.max_passes=0",)),
    Variant("paper_selection", "toil", PAPER_SELECTION),
    Variant("no_identify", "toil", ("detector.identify=none",)),  # runs only where identify is on
    Variant("identify_plan", "toil", ("detector.identify=plan",)),
    Variant("median_bandwidth", "toil", ("detector.bandwidth=median",)),
    Variant("learner_tvlqr", "toil", ("learner=tvlqr",)),
    Variant("learner_rf", "toil", ("learner=rf",)),
    Variant("learner_mlp", "toil", ("learner=mlp",)),
    Variant("detector_knn", "toil", ("detector=knn",)),
    Variant("detector_ensemble", "toil", ("detector=ensemble",)),
    Variant("nearest", "nearest"),
)}


def chosen_rows(names) -> list[Variant]:
    names = list(names)
    unknown = [n for n in names if n not in ROWS]
    if unknown or not names or len(set(names)) != len(names):
        fail(f"invalid ablation_rows={names}: expected distinct names from {', '.join(ROWS)}")
    # the reference row first: the others are tested against it and reuse its answers
    return sorted((ROWS[n] for n in names), key=lambda v: v.name != "toil")


def effective_config(cfg, domain) -> dict:
    """The resolved config with the selection keys as the run will use them (null: the domain's
    choice, else the paper's), so two configs that run the same way compare equal."""
    from toil.algorithms.toil import selection_config

    out = OmegaConf.to_container(cfg, resolve=True)
    if cfg.algo.name == "toil":
        out["detector"].update(selection_config(cfg.detector, domain))
    return out


def skip_reason(variant: Variant, cfg, reference_cfg, domain) -> str | None:
    """Why this row is not run on this domain, or None."""
    if variant.name == "toil" or reference_cfg is None:
        return None
    if effective_config(cfg, domain) == effective_config(reference_cfg, domain):
        if variant.name == "paper_selection":
            return f"paper_selection: the paper's rule is the default on {domain.name} (no selection_defaults)"
        return f"{variant.name}: the same config as toil on {domain.name}"
    return None


def markdown_table(rows: list[dict], command: str, instances: str, skipped: list[str]) -> str:
    from toil.stats import format_p, format_rate

    first = rows[0]
    ref = next((r for r in rows if r["name"] == "toil"), None)
    lines = [f"`{command}`", "",
             f"{first['domain']} ({first['setting']}), {instances} instances: {first['n_test']} test instances "
             f"(test_seed={first['test_seed']}), the same for every row; {first['n_train']} training tasks. "
             "Each row is TOIL's default config"
             + (f" (learner {ref['learner']})" if ref else "")
             + " with the overrides shown. Success with its Wilson 95% interval; McNemar: exact two-sided test "
               "against the toil row on the paired instances.", "",
             "| row | overrides | success [Wilson 95%] | McNemar p vs toil | oracle calls | controllers | "
             "generation / trajectory, mean | median | training |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        shown = (" ".join(f"`{o}`" for o in r["overrides"])
                 or ("(defaults)" if r["algo"] == "toil" else f"algo={r['algo']}"))
        lines.append(f"| {r['name']} | {shown} | {format_rate(r['n_success'], r['n_test'])} | "
                     f"{format_p(r.get('p_vs_toil'))} | {r['oracle_calls']} | {r.get('n_controllers', '-')} | "
                     f"{1e3 * r['generation_time_s']:.3f} ms | {1e3 * r['generation_time_median_s']:.3f} ms | "
                     f"{r['training_time_s']:.1f} s |")
    reused = [f"{r['name']}: {r['oracle_calls_reused']}" for r in rows if r.get("oracle_calls_reused")]
    if reused:
        lines += ["", "Oracle answers reused from an earlier row (same question; their solve time charged to "
                      "training): " + ", ".join(reused) + "."]
    if skipped:
        lines += ["", "Not run: " + "; ".join(skipped) + "."]
    return "\n".join(lines) + "\n"


def plot_ablation(rows: list[dict], path: Path, instances: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["name"] for r in rows]
    rates = np.array([r["success_rate"] for r in rows])
    ci = np.array([r["success_ci"] for r in rows])
    fig, ax = plt.subplots(figsize=(max(6.0, 0.8 * len(rows) + 2), 3.8))
    ax.bar(names, rates, yerr=wilson_yerr(rates, ci), capsize=4,
           color=["#1f77b4" if n == "toil" else "#444" if r["algo"] != "toil" else "#999"
                  for n, r in zip(names, rows)])
    for i, v in enumerate(rates):
        ax.text(i, min(ci[i, 1] + 0.02, 1.04), f"{v:.2f}", ha="center", fontsize=8)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("success rate")
    ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    first = rows[0]
    ax.set_title(f"ablation: {first['domain']} ({first['setting']}), {instances} instances: "
                 f"test_seed={first['test_seed']}, n_test={first['n_test']}; Wilson 95%", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return ax


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    from toil.benchmarking import add_paired_statistics, compose_variant, progress_line, run_variant
    from toil.cli import build_domain
    from toil.errors import ConfigError
    from toil.evaluation import save_json

    started = time.perf_counter()
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    overrides = list(hydra_cfg.overrides.task)
    refuse_algo_choice(overrides, "the ablation varies TOIL; choose its rows with ablation_rows=[...]")
    variants = chosen_rows(cfg.ablation_rows)
    instances = hydra_cfg.runtime.choices.get("instances", "dev")
    command = recorded_command("ablation.py", COMMAND_ARGS)
    # compose every row first: a bad override fails before any oracle call
    configs, skipped = [], []
    reference_cfg = compose_variant(ROWS["toil"], overrides, ALGO_OVERRIDES)
    try:
        domain = build_domain(reference_cfg)
    except ConfigError as exc:
        fail(str(exc))
    for v in variants:
        if v.name == "median_bandwidth" and "bandwidth" not in reference_cfg.detector:
            skipped.append(f"median_bandwidth: the default detector ({reference_cfg.detector.name}) has no bandwidth")
            continue
        row_cfg = compose_variant(v, overrides, ALGO_OVERRIDES)
        reason = skip_reason(v, row_cfg, reference_cfg, domain)
        if reason:
            skipped.append(reason)
            print(f"skipped {reason}", flush=True)
            continue
        configs.append((v, row_cfg))
    print(f"ablation -> {run_dir}: {len(configs)} rows {[v.name for v, _ in configs]}", flush=True)
    rows = []
    for v, row_cfg in configs:
        row = run_variant(row_cfg, run_dir / v.name, v.name, reuse_from=[run_dir / r["name"] / "oracle" for r in rows])
        row.update(overrides=list(v.overrides), instances=instances, command=command)
        rows.append(row)
        print(progress_line(len(rows), len(configs), row, started), flush=True)
    add_paired_statistics(rows, reference="toil")
    save_json(run_dir / "ablation.json", rows)
    table = markdown_table(rows, command, instances, skipped)
    (run_dir / "ablation.md").write_text(table)
    plot_ablation(rows, run_dir / "ablation.png", instances)
    print(table)
    print(f"ablation done in {time.perf_counter() - started:.0f} s -> {run_dir}", flush=True)


if __name__ == "__main__":
    comparison_main(main, DEFAULT_RUN_DIR, ALGO_OVERRIDES, COMMAND_ARGS)
