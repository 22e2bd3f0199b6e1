#!/usr/bin/env python
"""How cost grows with the number of uncertain parameters: success (with intervals), oracle calls
and training time against k, for TOIL with its adaptive loop, the look-up table at TOIL's oracle
budget and DAgger (docs/scaling.md).

    python scripts/scaling.py [scaling.params=[speed,gain,wind_x,wind_y,drag]] [scaling.ks=[1,2,3,4,5]]
        [scaling.algos=[toil,nearest,dagger]] [n_train=5] [algo.target_success=0.95] [overrides]
    python scripts/scaling.py instances=final n_test=200     # reported numbers (docs/protocol.md)

Row k makes the first k of `scaling.params` uncertain (`domain.uncertain`, observable setting,
a domain that has it: the airplane), and runs on the same test instances of that k:
- `toil`: `algo.coverage=adaptive` (the command's `algo.*` overrides, e.g. `algo.target_success`,
  apply), trained from n_train tasks until its bound certifies the target or its budget ends;
- `nearest`: the look-up table with as many plans as TOIL's oracle calls at this k (n_train =
  those calls: the budget TOIL spent, spent on stored plans);
- `dagger`: DAgger on the n_train training tasks (its labels are its oracle calls).
Rows of one k reuse each other's answers to identical oracle questions (the shared initial
plans), still counted as the row's calls, their solve time charged to its training time. Each
row's sub-directory `k<k>/<algo>/` holds metrics.json, rollouts.npz and oracle/ (check them with
scripts/check_rollouts.py); `scaling.json` is rewritten after every row, so an interrupt keeps
what finished.

Writes `scaling.json` (one row per k and algorithm: domain, setting, k, uncertain, algo, n_train,
oracle_calls, n_success, n_test, success_rate, success_ci (Wilson 95%), p_vs_toil (exact McNemar
against TOIL at the same k, paired instances; None on TOIL's row), instance_success,
training_time_s, generation times, test_seed, instances, command; TOIL's rows add
certified_success_lcb, certificate_n_tasks and calls_vs_k1 (its oracle calls over TOIL's at the
smallest k)), `scaling.md` (the table, the command on top) and `scaling.png` (success, oracle calls
and training time against k).
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
import numpy as np  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from toil.benchmarking import comparison_main, recorded_command, script_options  # noqa: E402
from toil.cli import CONF_DIR, fail  # noqa: E402
from toil.errors import ConfigError  # noqa: E402
from toil.streams import FixedStream, fixed_rng  # noqa: E402

ALGOS = ("toil", "nearest", "dagger")
DEFAULTS = {"params": ["speed", "gain", "wind_x", "wind_y", "drag"], "ks": None, "algos": list(ALGOS)}
OPTIONS: dict = {}  # scaling.* from the command line, checked before Hydra runs
ALGO_OVERRIDES: list[str] = []
COMMAND_ARGS: list[str] = []
DEFAULT_RUN_DIR = "benchmarks/scaling-${domain._target_}-${setting.name}/${now:%Y-%m-%d_%H-%M-%S}"


def check_options(o: dict) -> dict:
    """The options with `ks` filled in (null: 1..len(params)); ConfigError on a bad value (the
    domain itself judges the parameter names when the first row's config is built)."""
    params = o["params"]
    if (not isinstance(params, list) or not params or not all(isinstance(p, str) for p in params)
            or len(set(params)) != len(params)):
        raise ConfigError("scaling.params", params, "expected a non-empty list of distinct parameter names "
                                                    "(the domain's domain.uncertain names)")
    ks = o["ks"] if o["ks"] is not None else list(range(1, len(params) + 1))
    if (not isinstance(ks, list) or not ks or len(set(ks)) != len(ks)
            or not all(isinstance(k, int) and not isinstance(k, bool) and 1 <= k <= len(params) for k in ks)):
        raise ConfigError("scaling.ks", o["ks"], f"expected null or distinct integers in [1, {len(params)}] "
                                                 "(how many of scaling.params are uncertain)")
    algos = o["algos"]
    if not isinstance(algos, list) or not algos or len(set(algos)) != len(algos) or any(a not in ALGOS for a in algos):
        raise ConfigError("scaling.algos", algos, f"expected distinct names from {', '.join(ALGOS)}")
    if "nearest" in algos and "toil" not in algos:
        raise ConfigError("scaling.algos", algos, "nearest is run at TOIL's oracle budget: include toil")
    return {**o, "ks": sorted(ks), "algos": [a for a in ALGOS if a in algos]}


def uncertain_override(params: list[str], k: int) -> str:
    return "domain.uncertain=[" + ",".join(params[:k]) + "]"


def row_variants(k: int, params: list[str], algos: list[str], toil_calls: int | None):
    """(name, Variant) of one k in run order: TOIL first, since the table takes TOIL's budget."""
    from toil.benchmarking import Variant

    unc = uncertain_override(params, k)
    out = []
    for a in algos:
        if a == "toil":
            out.append(Variant("toil", "toil", (unc, "algo.coverage=adaptive")))
        elif a == "nearest":
            out.append(Variant("nearest", "nearest", (unc, f"n_train={toil_calls}")))
        else:
            out.append(Variant("dagger", "dagger", (unc,)))
    return out


def check_every_k(overrides: list[str], params: list[str], ks: list[int]):
    """Build every k's domain before any oracle call: a bad name, a setting that refuses it or a
    `detector.condition_weight` list of another length than its condition fails now."""
    from toil.benchmarking import Variant, compose_variant
    from toil.cli import build_domain, check_setting, validate_config
    from toil.controllers import FeatureScaler
    from toil.settings import sample_tasks

    for k in ks:
        cfg = compose_variant(Variant("toil", "toil", (uncertain_override(params, k), "algo.coverage=adaptive")),
                              overrides, ALGO_OVERRIDES)
        try:
            validate_config(cfg)
            domain = build_domain(cfg)
            check_setting(domain, cfg.setting)
            weight = OmegaConf.select(cfg, "detector.condition_weight")
            if weight is not None:  # null: the domain's own weights, one per column at every k
                task = sample_tasks(domain, cfg.setting, 1, fixed_rng(FixedStream.CONFIG_PROBE))[0]
                FeatureScaler(weight, len(task.condition))
        except ConfigError as exc:
            fail(str(exc))


def run_rows(cfg: DictConfig, run_dir: Path, options: dict, command: str, instances: str) -> list[dict]:
    from toil.benchmarking import add_paired_statistics, compose_variant, progress_line, run_variant
    from toil.evaluation import save_json

    overrides = list(HydraConfig.get().overrides.task)
    params, ks, algos = options["params"], options["ks"], options["algos"]
    check_every_k(overrides, params, ks)
    started, rows, total = time.perf_counter(), [], len(ks) * len(algos)
    for k in ks:
        mine: list[dict] = []
        for name in algos:  # TOIL first: the table takes the budget TOIL spent at this k
            budget = mine[0]["oracle_calls"] if name == "nearest" else None
            variant = row_variants(k, params, [name], budget)[0]
            row_cfg = compose_variant(variant, overrides, ALGO_OVERRIDES)
            sub = run_dir / f"k{k}" / variant.name
            row = run_variant(row_cfg, sub, variant.name,
                              reuse_from=[run_dir / f"k{k}" / r["name"] / "oracle" for r in mine])
            row.update(k=k, uncertain=params[:k], scaling_params=params, instances=instances, command=command,
                       run_dir=str(sub))
            mine.append(row)
            rows.append(row)
            print(progress_line(len(rows), total, row, started, f"k={k} {variant.name}"), flush=True)
            add_statistics(rows, add_paired_statistics)
            save_json(run_dir / "scaling.json", rows)  # after every row: an interrupt keeps what finished
    return rows


def add_statistics(rows: list[dict], add_paired_statistics):
    """Intervals and McNemar against TOIL per k; TOIL's calls relative to its calls at the smallest k."""
    for k in sorted({r["k"] for r in rows}):
        add_paired_statistics([r for r in rows if r["k"] == k], reference="toil")
    toil_rows = sorted((r for r in rows if r["name"] == "toil"), key=lambda r: r["k"])
    for r in rows:
        r.setdefault("p_vs_toil", None)
        r["success_rate"] = r["n_success"] / r["n_test"]
        if r["name"] == "toil":
            r["calls_vs_k1"] = r["oracle_calls"] / toil_rows[0]["oracle_calls"]


def markdown(rows: list[dict], command: str) -> str:
    from toil.stats import format_p, format_rate

    first = rows[0]
    target = next((r.get("target_success") for r in rows if r["name"] == "toil"), None)
    lines = [f"`{command}`", "",
             f"{first['domain']} ({first['setting']}), {first['instances']} instances: {first['n_test']} test "
             f"instances (test_seed={first['test_seed']}) per k, the same for every row of a k. Row k: the first k "
             f"of {first['scaling_params']} uncertain (`domain.uncertain`). TOIL: adaptive coverage loop"
             + (f" (target {target})" if target is not None else "") + "; the look-up table: as many plans as "
             "TOIL's oracle calls at that k; DAgger: its labels are its calls. Success with its Wilson 95% "
             "interval; McNemar: exact two-sided test against TOIL at the same k on the paired instances.", "",
             "| k | uncertain | algorithm | oracle calls | calls / TOIL's at the smallest k | success [Wilson 95%] | "
             "certified lower bound | McNemar p vs TOIL | training |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['calls_vs_k1']:.1f}x" if "calls_vs_k1" in r else "-"
        lcb = f"{r['certified_success_lcb']:.3f}" if r.get("certified_success_lcb") is not None else "-"
        lines.append(f"| {r['k']} | {', '.join(r['uncertain'])} | {r['name']} | {r['oracle_calls']} | {ratio} | "
                     f"{format_rate(r['n_success'], r['n_test'])} | {lcb} | {format_p(r['p_vs_toil'])} | "
                     f"{r['training_time_s']:.1f} s |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from toil.benchmarking import wilson_yerr

    colors = {"toil": "#1f77b4", "nearest": "#999999", "dagger": "#2ca02c"}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for name in [a for a in ALGOS if any(r["name"] == a for r in rows)]:
        mine = sorted((r for r in rows if r["name"] == name), key=lambda r: r["k"])
        k = np.array([r["k"] for r in mine])
        y = np.array([r["success_rate"] for r in mine])
        # the table's calls equal TOIL's by construction: TOIL wide underneath, the table dashed on top
        style = dict(marker="o", color=colors[name], label=name, lw=3 if name == "toil" else 1.2,
                     ls="--" if name == "nearest" else "-", zorder=2 if name == "toil" else 3)
        axes[0].errorbar(k, y, yerr=wilson_yerr(y, np.array([r["success_ci"] for r in mine])), capsize=3, **style)
        axes[1].plot(k, [max(r["oracle_calls"], 1) for r in mine], **style)
        axes[2].plot(k, [r["training_time_s"] for r in mine], **style)
    for ax, label in zip(axes, ("success rate", "oracle calls in training (log)", "training time (s, log)")):
        ax.set_xlabel("uncertain parameters k")
        ax.set_ylabel(label)
        ax.set_xticks(sorted({r["k"] for r in rows}))
        ax.grid(True, alpha=0.3)
    axes[0].set_ylim(-0.02, 1.05)
    axes[1].set_yscale("log")
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=8)
    first = rows[0]
    fig.suptitle(f"{first['domain']} ({first['setting']}), {first['instances']} instances: test_seed="
                 f"{first['test_seed']}, n_test={first['n_test']}; Wilson 95%", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    for o in hydra_cfg.overrides.task:
        key = o.split("=", 1)[0].lstrip("+~")
        if key == "algo":
            fail("invalid algo=...: the scaling runs several algorithms; choose them with scaling.algos=[...]")
        if key == "domain.uncertain":
            fail(f"invalid {o}: scaling.py sets domain.uncertain from scaling.params and scaling.ks")
        if key == "setting" and cfg.setting.name != "observable":
            fail(f"invalid setting={cfg.setting.name}: domain.uncertain is an observable-setting option; "
                 "valid: setting=observable")
    if "uncertain" not in cfg.domain:
        valid = sorted(f.stem for f in (CONF_DIR / "domain").glob("*.yaml") if "uncertain" in OmegaConf.load(f))
        fail(f"invalid domain={hydra_cfg.runtime.choices.get('domain')}: it has no domain.uncertain option; "
             f"valid: {', '.join(valid)}")
    instances = hydra_cfg.runtime.choices.get("instances", "dev")
    command = recorded_command("scaling.py", COMMAND_ARGS)
    print(f"scaling -> {run_dir}: k in {OPTIONS['ks']} of {OPTIONS['params']}, {OPTIONS['algos']}", flush=True)
    started = time.perf_counter()
    rows = run_rows(cfg, run_dir, OPTIONS, command, instances)
    text = markdown(rows, command)
    (run_dir / "scaling.md").write_text(text)
    plot(rows, run_dir / "scaling.png")
    print(text)
    print(f"scaling done in {time.perf_counter() - started:.0f} s -> {run_dir}", flush=True)


def take_options(argv: list[str]) -> list[str]:
    """The scaling.* arguments into OPTIONS (checked); the others back."""
    options, rest = script_options(argv, "scaling", DEFAULTS)
    OPTIONS.update(check_options(options))
    return rest


if __name__ == "__main__":
    comparison_main(main, DEFAULT_RUN_DIR, ALGO_OVERRIDES, COMMAND_ARGS, take_options)
