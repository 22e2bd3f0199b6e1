#!/usr/bin/env python
"""Stable-Baselines3 agents as benchmark rows beside TOIL's published row (docs/interop.md).

    python scripts/rl_benchmark.py instances=final n_test=500 rl.toil=results/benchmark-airplane-observable.json \
        rl.out=results/rl-airplane-observable.json algo.max_cpu_s=1800 [rl.agents=[PPO,SAC]] [overrides]
    python scripts/rl_benchmark.py rl.docs=docs/interop.md     # rewrite the results block from results/rl-*.json

Each agent is one `algo=sb3` row (toil.benchmarking.run_variant, in `rl.run_dir`/<agent>):
trained on the domain's environment, scored by TOIL's rollouts on the config's test instances.
TOIL's row is read from `rl.toil` (a benchmark.py JSON: the published row, not trained again),
and must hold the very instances (same domain, setting, test_seed and n_test); each agent gets its
Wilson 95% interval and an exact McNemar p against it on the paired instances. `rl.out` gets the
rows (TOIL's first) with the command; the markdown table is printed. `rl.assemble=true` writes
`rl.out` from rows already trained and scored in `rl.run_dir` (their metrics.json), training nothing.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import json  # noqa: E402

from toil.errors import ConfigError, fail  # noqa: E402

OPTIONS = {"agents": ["PPO", "SAC"], "toil": None, "out": None, "run_dir": "benchmarks/rl", "docs": None,
           "assemble": False}
DOCS_BEGIN, DOCS_END = "<!-- rl-results: begin (scripts/rl_benchmark.py rl.docs=...) -->", "<!-- rl-results: end -->"


def toil_row(path, domain: str, setting: str, test_seed: int, n_test: int) -> dict:
    """The published TOIL row of a benchmark JSON, checked to hold the same instances."""
    try:
        rows = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError("rl.toil", path, f"expected a benchmark JSON ({type(exc).__name__})") from None
    row = next((r for r in rows if isinstance(r, dict) and r.get("name") == "toil"), None)
    if row is None:
        raise ConfigError("rl.toil", path, "holds no row named toil")
    mine = (domain, setting, test_seed, n_test)
    theirs = (row["domain"], row["setting"], row["test_seed"], row["n_test"])
    if mine != theirs:
        raise ConfigError("rl.toil", path, f"was run on (domain, setting, test_seed, n_test) = {theirs}, these rows on {mine}")
    return dict(row)


def table(rows: list[dict]) -> list[str]:
    from toil.stats import format_p, format_rate

    lines = ["| row | success [Wilson 95%] | McNemar p vs TOIL | oracle calls | environment steps | training wall | "
             "training CPU | budget | generation / trajectory (median) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        steps = f"{r['env_steps']:,}" if r.get("env_steps") is not None else "-"
        cpu = f"{r['training_cpu_s'] / 60:.1f} min" if r.get("training_cpu_s") is not None else "-"
        budget = r.get("sb3_budget")
        stated = ("-" if budget is None else
                  f"{budget['total_timesteps']:,} steps / {budget['max_wall_s'] / 60:.0f} min wall"
                  + (f" / {budget['max_cpu_s'] / 60:.0f} min CPU" if budget.get("max_cpu_s") else "")
                  + f" (stopped by {r['sb3_stopped_by']})")
        lines.append(f"| {r['name']} | {format_rate(r['n_success'], r['n_test'])} | {format_p(r.get('p_vs_toil'))} | "
                     f"{r['oracle_calls']} | {steps} | {r['training_time_s'] / 60:.1f} min | {cpu} | {stated} | "
                     f"{1e3 * r['generation_time_median_s']:.2f} ms |")
    return lines


def results_block(files: list[Path]) -> str:
    lines = [DOCS_BEGIN]
    for f in files:
        doc = json.loads(f.read_text())
        rows = doc["rows"]
        first = rows[0]
        lines += ["", f"**{first['domain']}, {first['setting']}** ({first['n_test']} instances, test_seed="
                      f"{first['test_seed']}; `{f.as_posix()}`): `{doc['command']}`", "", *table(rows)]
    lines += ["", DOCS_END]
    return "\n".join(lines)


def write_docs(path: Path):
    files = sorted(Path("results").glob("rl-*.json"))
    text = path.read_text()
    if DOCS_BEGIN not in text or DOCS_END not in text:
        raise ConfigError("rl.docs", str(path), f"has no {DOCS_BEGIN} ... {DOCS_END} block to rewrite")
    head, rest = text.split(DOCS_BEGIN, 1)
    tail = rest.split(DOCS_END, 1)[1]
    path.write_text(head + results_block(files) + tail)
    print(f"{path}: results block rewritten from {len(files)} file(s)")


def main(argv: list[str]):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from toil.benchmarking import add_paired_statistics, recorded_command, run_variant, script_options
    from toil.cli import CONF_DIR, check_group_choices
    from toil.evaluation import save_json
    from toil.interrupt import stop_cleanly

    try:
        options, rest = script_options(argv, "rl", OPTIONS)
        if options["docs"] is not None:
            write_docs(Path(options["docs"]))
            return
        for key in ("toil", "out"):
            if not options[key]:
                raise ConfigError(f"rl.{key}", options[key], "expected a path (the TOIL benchmark JSON; the rows' JSON)")
        agents = options["agents"]
        if not isinstance(agents, list) or not agents:
            raise ConfigError("rl.agents", agents, "expected a non-empty list of SB3 agents, e.g. [PPO,SAC]")
        if any(a.startswith(("algo=", "hydra")) for a in rest):
            raise ConfigError("algo", "...", "this script runs algo=sb3 rows itself (set algo.KEY=VALUE instead)")
        check_group_choices(rest)
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            configs = [compose("config", overrides=[*rest, "algo=sb3", f"algo.agent={a}"]) for a in agents]
        from toil.algorithms.sb3 import check_config

        for cfg in configs:
            check_config(cfg)
        first = configs[0]
        from toil.cli import build_domain

        reference = toil_row(options["toil"], build_domain(first).name, first.setting.name, first.test_seed, first.n_test)
    except ConfigError as exc:
        fail(str(exc))
    run_dir = Path(options["run_dir"])
    rows = []
    with stop_cleanly():
        for k, (agent, cfg) in enumerate(zip(agents, configs)):
            print(f"[{k + 1}/{len(agents)}] sb3 {agent}: {OmegaConf.select(cfg, 'algo.total_timesteps')} steps, "
                  f"{OmegaConf.select(cfg, 'algo.max_wall_s')} s wall, {OmegaConf.select(cfg, 'algo.max_cpu_s')} s CPU "
                  f"at most -> {run_dir / agent.lower()}", flush=True)
            sub = run_dir / agent.lower()
            if options["assemble"]:  # the rows an earlier call trained and scored (their metrics.json)
                rows.append(json.loads((sub / "metrics.json").read_text()))
                continue
            rows.append(run_variant(cfg, sub, f"sb3_{agent.lower()}"))
    rows = add_paired_statistics([reference, *rows])
    command = recorded_command("rl_benchmark.py", argv)
    save_json(Path(options["out"]), {"command": command, "toil_source": options["toil"], "rows": rows})
    print("\n".join(table(rows)))
    print(f"-> {options['out']}")


if __name__ == "__main__":
    main(sys.argv[1:])
