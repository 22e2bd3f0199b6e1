#!/usr/bin/env python
"""The reported results, generated: `docs/results.md` and the README's headline block, from the
JSON files under `results/` that the measuring scripts wrote.

    python scripts/report.py collect RUN_DIR [RUN_DIR ...]   # publish a run's JSON into results/
    python scripts/report.py                                  # write docs/results.md and the README block
    python scripts/report.py --check                          # exit 1 if either does not match results/

`collect` copies a run directory's `benchmark.json`, `budget.json`, `ablation.json`,
`bench_generation.json`, `bench_policy_scale.json`, `robustness.json` or `scaling.json` byte for byte to
`results/<kind>-<domain>-<setting>.json`, and refuses results measured on any instances but the
final ones of `FINAL_TEST_SEED` (docs/protocol.md). Each publication is one line appended to
`results/ledger.jsonl` (the row, test_seed, the hash of the configuration its TOIL row ran, TOIL's
and the table's result, the date, the command): docs/results.md shows beside each row how many
times its final instances were published and whether the configuration changed in between.
`python scripts/report.py ledger-history` writes the ledger's lines for the publications before it
existed, from the git history of `results/*.json` (their configuration: the command's hash).
A benchmark whose test episodes met run-time disturbances (`domain.disturbance.level` > 0) is
published as kind `disturbed`. A benchmark whose command asks for the adaptive coverage loop (`algo.coverage=adaptive`, where the
domain's default is the paper's loop) is published as kind `adaptive`, beside the default benchmark.
Nothing in docs/results.md or the README block is typed by hand; edit the generator, not the output.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from toil.benchmarking import results_table  # noqa: E402
from toil.stats import format_p, format_rate  # noqa: E402

RESULTS = ROOT / "results"
DOCS = ROOT / "docs" / "results.md"
README = ROOT / "README.md"
BEGIN, END = "<!-- results:begin (scripts/report.py writes this block) -->", "<!-- results:end -->"
KINDS = ("benchmark", "budget", "ablation", "bench_generation", "bench_policy_scale", "robustness", "scaling")
FINAL_TEST_SEED = 2000  # conf/instances/final.yaml
EARLIER_FINAL_SEEDS = (1000,)  # final sets of earlier publications (results/ledger.jsonl), never reused
LEDGER = "ledger.jsonl"  # under results/
# keys that change no answer and no verdict of a run: left out of its configuration hash
UNHASHED_KEYS = ("n_test", "test_seed", "resume", "reuse_oracle_from", "save_generator", "benchmark_algos",
                 "budget_grid", "budget_algos", "budget_dagger_max_n_train", "ablation_rows", "hydra")
SETTINGS_ORDER = [("airplane", "observable"), ("airplane", "partial"), ("manip", "observable"), ("manip", "partial"),
                  ("quadrotor", "observable"), ("quadrotor", "partial")]
TITLES = {"airplane": "airplane", "manip": "hand (manip)", "quadrotor": "planar quadrotor"}


class ReportError(Exception):
    pass


# -- collect ------------------------------------------------------------------------------------------
def rows_of(data) -> list[dict]:
    return data if isinstance(data, list) else [data]


def collect(run_dirs: list[Path], results: Path = RESULTS) -> list[Path]:
    written = []
    for run in run_dirs:
        found = [k for k in KINDS if (run / f"{k}.json").is_file()]
        if not found:
            raise ReportError(f"{run} holds none of {', '.join(k + '.json' for k in KINDS)}")
        for kind in found:
            src = run / f"{kind}.json"
            rows = rows_of(json.loads(src.read_text()))
            seeds = {r.get("test_seed") for r in rows}
            if seeds != {FINAL_TEST_SEED}:
                raise ReportError(f"{src}: measured on test_seed {sorted(map(str, seeds))}, not the final instances "
                                  f"(test_seed={FINAL_TEST_SEED}, instances=final): development results are not reported")
            domain, setting = rows[0]["domain"], rows[0]["setting"]
            published = published_kind(kind, rows)
            results.mkdir(parents=True, exist_ok=True)
            dst = results / f"{published}-{domain}-{setting}.json"
            shutil.copyfile(src, dst)
            for png in {"budget": ["budget.png"], "ablation": ["ablation.png"], "benchmark": ["success.png"],
                        "robustness": ["robustness.png"], "scaling": ["scaling.png"]}.get(kind, []):
                if (run / png).is_file():
                    shutil.copyfile(run / png, results / f"{published}-{domain}-{setting}.png")
            append_ledger(results, published, domain, setting, rows, run, src)
            written.append(dst)
    return written


def config_hash(run: Path, rows: list[dict]) -> str:
    """SHA-256 (first 16 hex digits) of the configuration the publication's TOIL row ran, as its
    run wrote it (RUN_DIR/toil/config.yaml, or RUN_DIR/config.yaml for a TOIL run's own
    directory), without UNHASHED_KEYS; where there is none, of the
    command (prefixed `command:`)."""
    from omegaconf import OmegaConf

    import toil.cli  # noqa: F401 (registers the resolvers a saved config may hold: when_disturbed)

    config = next((c for c in (run / "toil" / "config.yaml", run / "config.yaml") if c.is_file()), None)
    if config is not None:
        cfg = OmegaConf.to_container(OmegaConf.load(config), resolve=True)
        for key in UNHASHED_KEYS:
            cfg.pop(key, None)
        return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]
    return "command:" + hashlib.sha256(str(rows[0].get("command", "")).encode()).hexdigest()[:16]


def ledger_result(kind: str, rows: list[dict]) -> dict:
    """What a publication showed: TOIL's and the table's counts (per level, n_train or k where the
    row has one)."""
    out = {}
    for r in rows:
        name = r.get("name", r.get("method", r.get("algo")))
        if name not in ("toil", "nearest") or "n_success" not in r:
            continue
        at = next((f"{k}={r[k]:g}" for k in ("level", "n_train", "k")
                   if k in r and kind not in ("benchmark", "adaptive", "disturbed")), None)
        out[name if at is None else f"{name}@{at}"] = f"{r['n_success']}/{r['n_test']}"
    return out


def append_ledger(results: Path, published: str, domain: str, setting: str, rows: list[dict], run: Path, src: Path):
    entry = {"row": f"{published}-{domain}-{setting}", "test_seed": rows[0].get("test_seed"),
             "config_hash": config_hash(run, rows), "result": ledger_result(published, rows),
             "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
             "command": rows[0].get("command"), "source": "collect"}
    with open(results / LEDGER, "a") as f:
        f.write(json.dumps(entry) + "\n")


def read_ledger(results: Path) -> list[dict]:
    path = results / LEDGER
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def ledger_history(results: Path = RESULTS) -> list[dict]:
    """One ledger line per committed version of each results/*.json before the ledger existed,
    oldest first: the commit's date, the file's test_seed, TOIL's and the table's counts, the
    hash of its command (the configuration of those runs is not kept)."""
    rel = results.relative_to(ROOT)
    log = subprocess.run(["git", "log", "--reverse", "--format=%H %cI", "--name-only", "--", f"{rel}/*.json"],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout
    entries, commit, date = [], None, None
    for line in log.splitlines():
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) == 2 and len(parts[0]) == 40:
            commit, date = parts
            continue
        name = Path(line).name
        if name == LEDGER or not line.startswith(str(rel)):
            continue
        shown = subprocess.run(["git", "show", f"{commit}:{line}"], cwd=ROOT, capture_output=True, text=True)
        if shown.returncode != 0:
            continue  # deleted in this commit
        rows = rows_of(json.loads(shown.stdout))
        if not rows or "domain" not in rows[0] or "setting" not in rows[0]:
            continue
        published = Path(line).stem
        entries.append({"row": published, "test_seed": rows[0].get("test_seed"),
                        "config_hash": "command:" + hashlib.sha256(str(rows[0].get("command", "")).encode()).hexdigest()[:16],
                        "result": ledger_result(published.split("-")[0], rows), "date": date,
                        "command": rows[0].get("command"), "source": f"git {commit[:7]}"})
    return entries


def looks(results: Path, row: str, test_seed) -> tuple[int, bool]:
    """How many publications the row's final instances (test_seed) had, and whether its
    configuration hash changed between them."""
    mine = [e for e in read_ledger(results) if e["row"] == row and e["test_seed"] == test_seed]
    return len(mine), len({e["config_hash"] for e in mine}) > 1


def looks_line(results: Path, kind: str, domain: str, setting: str, rows) -> list[str]:
    rows = rows_of(rows)
    seed = rows[0].get("test_seed")
    n, changed = looks(results, f"{kind}-{domain}-{setting}", seed)
    if n == 0:
        return []
    old = "" if seed == FINAL_TEST_SEED else (
        f" **From the earlier final set (test_seed={seed}), not yet republished on test_seed={FINAL_TEST_SEED}; "
        "its command may name a configuration that has since left conf/ (docs/history).**")
    return [f"Final instances (test_seed={seed}) published {n} time{'s' if n > 1 else ''}"
            f"{'; the configuration changed between publications' if changed else (', one configuration' if n > 1 else '')}"
            f" (results/{LEDGER}).{old}", ""]


def disturbance_level(rows: list[dict]) -> float:
    """The run-time disturbance level a benchmark's test instances met: its rows' own field, else
    the command's `domain.disturbance.level=` (benchmarks before the field)."""
    level = rows[0].get("disturbance_level")
    if level is None:
        for word in str(rows[0].get("command", "")).split():
            if word.strip("'\"").startswith("domain.disturbance.level="):
                level = float(word.strip("'\"").split("=", 1)[1])
    return float(level or 0.0)


def published_kind(kind: str, rows: list[dict]) -> str:
    """`adaptive` for a benchmark whose TOIL row certified its own result because its command asked
    for the adaptive loop (a domain whose default is that loop publishes its `benchmark`), else the file's kind."""
    if kind != "benchmark":
        return kind
    if disturbance_level(rows) > 0:
        return "disturbed"
    asked = "algo.coverage=adaptive" in str(rows[0].get("command", ""))
    certified = by_name(rows).get("toil", {}).get("certified_success_lcb") is not None
    return "adaptive" if certified and asked else kind


# -- render ---------------------------------------------------------------------------------------------
def load(results: Path, kind: str) -> dict[tuple[str, str], object]:
    out = {}
    for domain, setting in SETTINGS_ORDER:
        path = results / f"{kind}-{domain}-{setting}.json"
        if path.is_file():
            out[(domain, setting)] = json.loads(path.read_text())
    return out


def by_name(rows: list[dict]) -> dict[str, dict]:
    return {r.get("name", r["algo"]): r for r in rows}


def rate(r: dict) -> str:
    return format_rate(r["n_success"], r["n_test"])


def p_text(p: float | None) -> str:
    text = format_p(p)
    return f"McNemar p {text[0]} {text[1:]}" if text.startswith("<") else f"McNemar p = {text}"


def verdict(toil: dict, other: dict, label: str) -> str:
    """How TOIL stands against another row, in words the numbers support."""
    p = other.get("p_vs_toil")
    diff = toil["success_rate"] - other["success_rate"]
    if p is None or p >= 0.05:
        return f"within noise of {label} ({p_text(p)})"
    return f"{'ahead of' if diff > 0 else 'BEHIND'} {label} by {abs(100 * diff):.1f} points ({p_text(p)})"


def headline(domain: str, setting: str, rows: list[dict]) -> str:
    rows = by_name(rows)
    toil = rows.get("toil")
    if toil is None:
        return f"- {TITLES[domain]}, {setting}: no TOIL row"
    parts = [f"**{TITLES[domain]}, {setting}** ({toil['n_test']} final instances): TOIL {rate(toil)}"]
    if "nearest" in rows:
        parts.append(f"look-up table {rate(rows['nearest'])}: TOIL is {verdict(toil, rows['nearest'], 'the table')}")
    if "trajopt" in rows:
        online = rows["trajopt"]
        speed = online["generation_time_median_s"] / toil["generation_time_median_s"]
        parts.append(f"online oracle {rate(online)}; TOIL is {verdict(toil, online, 'the oracle')}, "
                     f"{1e3 * toil['generation_time_median_s']:.2f} ms against {1e3 * online['generation_time_median_s']:.0f} ms "
                     f"per trajectory (median, {speed:.0f}x)")
    else:
        parts.append("no online-oracle row in this benchmark (see its command)")
    return "- " + "; ".join(parts) + "."


def budget_headline(domain: str, setting: str, rows: list[dict]) -> str:
    """TOIL against the look-up table at the smallest and the largest budget of the curve."""
    toil = sorted((r for r in rows if r["name"] == "toil"), key=lambda r: r["n_train"])
    table = {r["n_train"]: r for r in rows if r["name"] == "nearest"}
    if not toil:
        return ""
    parts = []
    for t in dict.fromkeys([toil[0]["n_train"], toil[-1]["n_train"]]):
        mine = next(r for r in toil if r["n_train"] == t)
        text = f"n_train = {t}: TOIL {rate(mine)} with {mine['oracle_calls']} oracle calls"
        if t in table:
            text += (f", look-up table {rate(table[t])} with {table[t]['oracle_calls']}: TOIL is "
                     f"{verdict(mine, table[t], 'the table')}")
        parts.append(text)
    return f"- **Budget, {TITLES[domain]} {setting}**: " + "; ".join(parts) + " (the whole curve: docs/results.md)."


def certificate_holds(toil: dict) -> bool:
    """The final instances agree with the certificate when their success is at least its bound."""
    return toil["success_rate"] >= toil["certified_success_lcb"]


def adaptive_headline(domain: str, setting: str, rows: list[dict]) -> str:
    rows = by_name(rows)
    toil = rows["toil"]
    text = (f"- **Adaptive coverage, {TITLES[domain]} {setting}**: certified lower bound "
            f"{toil['certified_success_lcb']:.3f} (target {toil['target_success']}) with {toil['oracle_calls']} oracle "
            f"calls; on {toil['n_test']} final instances TOIL {rate(toil)}, which "
            f"{'agrees with' if certificate_holds(toil) else 'CONTRADICTS'} the bound")
    if "nearest" in rows:
        text += (f"; look-up table with {rows['nearest']['oracle_calls']} oracle calls {rate(rows['nearest'])}: "
                 f"TOIL is {verdict(toil, rows['nearest'], 'the table')}")
    return text + "."


def scaling_headline(domain: str, setting: str, rows: list[dict]) -> str:
    """TOIL at the largest k: its success, its calls against its own at the smallest k, the table at that budget."""
    toil = sorted((r for r in rows if r["name"] == "toil"), key=lambda r: r["k"])
    if not toil:
        return ""
    low, high = toil[0], toil[-1]
    text = (f"- **Uncertain parameters, {TITLES[domain]} {setting}**: with k = {high['k']} "
            f"({', '.join(high['uncertain'])}) TOIL {rate(high)} with {high['oracle_calls']} oracle calls, "
            f"{high['calls_vs_k1']:.1f}x its {low['oracle_calls']} at k = {low['k']} ({rate(low)})")
    table = next((r for r in rows if r["name"] == "nearest" and r["k"] == high["k"]), None)
    if table is not None:
        text += (f"; look-up table with the same {table['oracle_calls']} calls {rate(table)}: TOIL is "
                 f"{verdict(high, table, 'the table')}")
    return text + " (every k and DAgger: docs/results.md)."


def scaling_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    first = rows[0]
    names = list(dict.fromkeys(r["name"] for r in rows))
    cell = {(r["name"], r["k"]): r for r in rows}
    lines = [f"### {TITLES[domain]}, {setting}: cost against the number of uncertain parameters", "",
             f"`{first.get('command', '?')}`", "",
             f"{first['n_test']} final instances (test_seed={first['test_seed']}) per k; row k makes the first k of "
             f"{', '.join(first['scaling_params'])} uncertain. TOIL: adaptive coverage loop (its certified bound in "
             "brackets); the look-up table holds as many plans as TOIL's oracle calls at that k. Each cell: success "
             "[Wilson 95%] (count), oracle calls, training time, McNemar p against TOIL at the same k.", "",
             "| k | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in sorted({r["k"] for r in rows}):
        cells = []
        for n in names:
            r = cell.get((n, k))
            if r is None:
                cells.append("-")
                continue
            text = f"{rate(r)}, {r['oracle_calls']} calls, {r['training_time_s']:.0f} s"
            if n == "toil" and r.get("certified_success_lcb") is not None:
                text += f" (bound {r['certified_success_lcb']:.3f})"
            elif n != "toil":
                text += f", p {format_p(r.get('p_vs_toil'))}"
            cells.append(text)
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return lines + [""]


def earlier_set(text: str, rows) -> str:
    """A headline from an earlier final set says so at its start."""
    seed = rows_of(rows)[0].get("test_seed")
    if not text or seed == FINAL_TEST_SEED:
        return text
    return text.replace("- ", f"- (earlier final set, test_seed={seed}) ", 1)


def headline_block(results: Path) -> str:
    lines = [BEGIN, "", "Final instances only (docs/protocol.md); success with its Wilson 95% interval, "
             "paired exact McNemar tests. Generated by `python scripts/report.py` from `results/*.json`.", ""]
    for kind, render in (("benchmark", headline), ("disturbed", disturbed_headline), ("adaptive", adaptive_headline),
                         ("robustness", robustness_headline),
                         ("scaling", scaling_headline), ("budget", budget_headline)):
        for key, rows in load(results, kind).items():
            text = earlier_set(render(*key, rows), rows)
            if text:
                lines.append(text)
    if len(lines) == 4:
        lines.append("- (no results published yet: `python scripts/report.py collect RUN_DIR`)")
    return "\n".join(lines + ["", END])


def ledger_summary(results: Path) -> list[str]:
    """How many publications each final set has had, over how many rows (results/ledger.jsonl)."""
    ledger = read_ledger(results)
    if not ledger:
        return []
    parts = []
    for seed in sorted({e["test_seed"] for e in ledger}, key=str):
        mine = [e for e in ledger if e["test_seed"] == seed]
        parts.append(f"test_seed={seed}: {len(mine)} publication{'s' if len(mine) > 1 else ''} over "
                     f"{len({e['row'] for e in mine})} row{'s' if len({e['row'] for e in mine}) > 1 else ''}")
    return [f"Every publication is a line of `results/{LEDGER}`: " + "; ".join(parts) + f". Rows on a test_seed "
            f"other than {FINAL_TEST_SEED} are from an earlier final set that was looked at again and again "
            "(docs/protocol.md) and say so.", ""]


def disturbed_headline(domain: str, setting: str, rows: list[dict]) -> str:
    text = headline(domain, setting, rows).replace("; no online-oracle row in this benchmark (see its command)", "")
    return text.replace(f"- **{TITLES[domain]}, {setting}**",
                        f"- **Disturbed at level {disturbance_level(rows):g}, {TITLES[domain]} {setting}**", 1)


def disturbed_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    lines = benchmark_section(domain, setting, rows)
    lines[0] += f", every test episode disturbed at level {disturbance_level(rows):g} (`domain.disturbance.level`)"
    return lines


def benchmark_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    first = rows[0]
    return [f"### {TITLES[domain]}, {setting}", "", f"`{first.get('command', '?')}`", "",
            f"{first['n_test']} final instances (test_seed={first['test_seed']}), {first['n_train']} training tasks, "
            "every row on the same instances.", "", *results_table(rows), ""]


def adaptive_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    toil = by_name(rows)["toil"]
    first = rows[0]
    return [f"### {TITLES[domain]}, {setting}: adaptive coverage (`algo.coverage=adaptive`)", "",
            f"`{first.get('command', '?')}`", "",
            f"The loop stopped on a one-sided Clopper-Pearson lower bound of {toil['certified_success_lcb']:.3f} at level "
            f"{toil['certificate_level']:.4f} ({toil['certificate_n_success']}/{toil['certificate_n_tasks']} fresh "
            f"certification tasks, stream {toil['certificate_stream']}; overall confidence "
            f"{toil['certificate_confidence']}), target {toil['target_success']}, after exploring "
            f"{toil['explored_fresh_tasks']} fresh tasks; {toil['oracle_calls']} oracle calls in all "
            f"(budget {toil['max_oracle_calls']}). On the {first['n_test']} final instances "
            f"(test_seed={first['test_seed']}) TOIL's success is {rate(toil)}: "
            f"{'at least' if certificate_holds(toil) else 'BELOW'} the certified bound. The other rows use the "
            "same training tasks.", "", *results_table(rows), ""]


ROBUSTNESS_METHODS = {"toil": "TOIL", "nearest": "look-up table",
                      "nearest_registered": "look-up table, in the start's frame", "trajopt": "online trajopt, open loop",
                      "mpc": "online trajopt, replanning"}


def robustness_cell(r: dict | None) -> str:
    if r is None:
        return "-"
    text = rate(r)
    if r["method"] != "toil":
        text += f", p {format_p(r.get('p_vs_toil'))}"
        if r.get("toil_on_same_instances") is not None:
            text += f" (TOIL {r['toil_on_same_instances']}/{r['n_test']} on these)"
    return text


def robustness_headline(domain: str, setting: str, rows: list[dict]) -> str:
    """TOIL at the smallest level where the table has fallen to 0.6 or below."""
    cell = {(r["method"], r["level"]): r for r in rows}
    fallen = sorted(r["level"] for r in rows if r["method"] == "nearest" and r["success_rate"] <= 0.6 and r["level"] > 0)
    if not fallen or ("toil", fallen[0]) not in cell:
        return ""
    level = fallen[0]
    toil, table = cell[("toil", level)], cell[("nearest", level)]
    registered = cell.get(("nearest_registered", level))
    also = "" if registered is None else (
        f"; the table's plan in the start's frame {rate(registered)}: TOIL is "
        f"{verdict(toil, registered, 'it')}")
    return (f"- **Disturbances, {TITLES[domain]} {setting}**: at level {level:g} (the lowest above 0 where the "
            f"table is at most 0.6) TOIL {rate(toil)}, look-up table {rate(table)}: TOIL is "
            f"{verdict(toil, table, 'the table')}{also} (every level and online trajopt: docs/results.md).")


def robustness_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    levels = sorted({r["level"] for r in rows})
    methods = [m for m in ROBUSTNESS_METHODS if any(r["method"] == m for r in rows)]
    cell = {(r["method"], r["level"]): r for r in rows}
    first = rows[0]
    magnitudes = ", ".join(f"{k} {v:g}" for k, v in first.get("disturbance", {}).items())
    replan = next((r.get("replan_every") for r in rows if r["method"] == "mpc"), None)
    lines = [f"### {TITLES[domain]}, {setting}: success against the disturbance level", "",
             f"`{first.get('command', '?')}`", "",
             f"Final instances (test_seed={first['test_seed']}); at level 1: {magnitudes} (docs/robustness.md). "
             "Each test task's disturbance is drawn from its own stream, so every method meets the same "
             "disturbances; rows on fewer instances use the first ones, and their McNemar p pairs them with TOIL "
             f"on those. Replanning: every {replan} steps, its solve time counted." if replan else
             f"Final instances (test_seed={first['test_seed']}); at level 1: {magnitudes} (docs/robustness.md).",
             "", "| level | " + " | ".join(ROBUSTNESS_METHODS[m] for m in methods) + " |",
             "|---|" + "---|" * len(methods)]
    for level in levels:
        lines.append(f"| {level:g} | " + " | ".join(robustness_cell(cell.get((m, level))) for m in methods) + " |")
    return lines + [""]


def budget_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    names = list(dict.fromkeys(r["name"] for r in rows))
    budgets = sorted({r["n_train"] for r in rows})
    cell = {(r["name"], r["n_train"]): r for r in rows}
    lines = [f"### {TITLES[domain]}, {setting}: success against oracle calls", "",
             f"`{rows[0].get('command', '?')}`", "",
             f"{rows[0]['n_test']} final instances (test_seed={rows[0]['test_seed']}). Each cell: success "
             "[Wilson 95%] (count), oracle calls in training, McNemar p against TOIL at the same n_train.", "",
             "| n_train | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for b in budgets:
        cells = []
        for n in names:
            r = cell.get((n, b))
            cells.append("-" if r is None else f"{rate(r)}, {r['oracle_calls']} calls"
                         + ("" if n == "toil" else f", p {format_p(r.get('p_vs_toil'))}"))
        lines.append(f"| {b} | " + " | ".join(cells) + " |")
    return lines + ["", *coverage_observation(cell, budgets), ""]


def coverage_observation(cell: dict, budgets: list[int]) -> list[str]:
    """What the coverage loop added at these budgets, from the rows themselves (active calls
    against the same initial trajectories without them)."""
    pairs = [(cell[("toil", b)], cell[("toil_no_coverage", b)]) for b in budgets
             if ("toil", b) in cell and ("toil_no_coverage", b) in cell]
    if not pairs:
        return []
    extra = sum(t["oracle_calls"] - n["oracle_calls"] for t, n in pairs)
    gaps = [(100 * (t["success_rate"] - n["success_rate"]), n.get("p_vs_toil"), t["n_train"]) for t, n in pairs]
    widest = max(gaps, key=lambda g: abs(g[0]))
    return [f"The coverage loop's own oracle calls, summed over these {len(pairs)} budgets: {extra}. "
            f"TOIL with it against TOIL without it (the same initial trajectories): the widest gap is "
            f"{widest[0]:+.1f} points at n_train = {widest[2]} ({p_text(widest[1])})."]


def ablation_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    lines = [f"### {TITLES[domain]}, {setting}: what each part contributes", "",
             f"`{rows[0].get('command', '?')}`", "",
             f"{rows[0]['n_test']} final instances (test_seed={rows[0]['test_seed']}); each row changes one thing "
             "from TOIL's defaults; McNemar p against the default row.", "",
             "| row | overrides | success [Wilson 95%] | McNemar p vs TOIL | oracle calls | controllers |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['name']} | `{' '.join(r.get('overrides', [])) or '-'}` | {rate(r)} | "
                     f"{format_p(r.get('p_vs_toil'))} | {r['oracle_calls']} | {r.get('n_controllers', '-')} |")
    return lines + [""]


def generation_section(domain: str, setting: str, g: dict) -> list[str]:
    return [f"### {TITLES[domain]}, {setting}: generation time against the online oracle", "",
            f"`{g.get('command', 'python scripts/bench_generation.py')}`", "",
            f"The same {g['n_instances']} instances and {g['passes']} pass(es) on every side (oracle, generator, look-up table); the generator on "
            f"one thread{measured_on(g)}.", "",
            "| what | mean | median | speed-up (mean / median) |", "|---|---|---|---|",
            f"| online oracle | {g['oracle_mean_s'] * 1e3:.1f} ms | {g['oracle_median_s'] * 1e3:.1f} ms | 1x |",
            f"| TOIL, fast path | {g['generation_fast_mean_s'] * 1e3:.3f} ms | {g['generation_fast_median_s'] * 1e3:.3f} ms "
            f"| {g['speedup_mean']:.0f}x / {g['speedup_median']:.0f}x |",
            f"| TOIL, reference path | {g['generation_reference_mean_s'] * 1e3:.3f} ms | "
            f"{g['generation_reference_median_s'] * 1e3:.3f} ms | "
            f"{g['oracle_mean_s'] / g['generation_reference_mean_s']:.0f}x / "
            f"{g['oracle_median_s'] / g['generation_reference_median_s']:.0f}x |",
            f"| look-up table | {g['lookup_mean_s'] * 1e3:.4f} ms | {g['lookup_median_s'] * 1e3:.4f} ms | "
            f"{g['oracle_mean_s'] / g['lookup_mean_s']:.0f}x / {g['oracle_median_s'] / g['lookup_median_s']:.0f}x |",
            "", f"Fast path equals the reference path on every trajectory: {g['fast_equals_reference']}.", ""]


def measured_on(row: dict) -> str:
    """', measured on <CPU>, <n> logical CPUs' where the row says (rows before it did not)."""
    if "cpu_model" not in row:
        return ""
    return f", measured on {row['cpu_model']}, {row['logical_cpus']} logical CPUs"


def selection_scale_section(domain: str, setting: str, rows: list[dict]) -> list[str]:
    """Per-step latency of the compiled step, brute-force against indexed selection, per K."""
    r0 = rows[0]
    lines = [f"### {TITLES[domain]}, {setting}: per-step latency against the library size", "",
             f"`{r0.get('command', 'python scripts/bench_policy.py --only-scale')}`", "",
             f"The compiled step on the {r0['n_steps']} states the test rollouts visited, one thread, "
             f"{r0['passes']} passes of each selection alternating; p99 over every pass, and over each step's "
             "fastest pass (which leaves out most preemptions of the shared machine). µs per step"
             f"{measured_on(r0)}.", "",
             "| K | selection | median | mean | p99 | p99, fastest pass | CPU mean | same controls as brute force | load |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["K"], r["path"])):
        lines.append(f"| {r['K']:,} | {r['path'].split('/')[-1]} | {r['p50_us']:.1f} | {r['mean_us']:.1f} | "
                     f"{r['p99_us']:.1f} | {r['p99_fastest_pass_us']:.1f} | {r['cpu_mean_us']:.1f} | "
                     f"{'yes' if r['same_controls_as_brute_force'] else 'NO'} | {r['load_average_1min']:.1f} |")
    return lines + [""]


def results_markdown(results: Path) -> str:
    lines = ["# Results", "",
             "Generated by `python scripts/report.py` from the JSON files in `results/` (each written by the "
             "script named in its command; `python scripts/report.py collect RUN_DIR` publishes one). Every "
             "number is measured on the final instances of docs/protocol.md, which no choice was tuned on. "
             "Success rates carry their Wilson 95% interval; comparisons an exact two-sided McNemar test on the "
             "paired instances. Timings were measured on the 2-core CPU machine the project is developed on, a "
             "shared VM whose host can change: a timing table names the CPU where its rows record it.",
             "", *ledger_summary(results), "## Headlines", "", *headline_block(results).splitlines()[4:-2], ""]
    sections = (("Benchmarks: every algorithm on the same instances", "benchmark", benchmark_section),
                ("Benchmarks under run-time disturbances", "disturbed", disturbed_section),
                ("Adaptive coverage: the certified bound against the final instances", "adaptive", adaptive_section),
                ("Budget curves", "budget", budget_section),
                ("Ablations", "ablation", ablation_section),
                ("Generation time", "bench_generation", generation_section),
                ("Selection at scale", "bench_policy_scale", selection_scale_section),
                ("Disturbances at run time", "robustness", robustness_section),
                ("More uncertain parameters", "scaling", scaling_section))
    for title, kind, render in sections:
        found = load(results, kind)
        lines += [f"## {title}", ""]
        if not found:
            lines += ["(none published yet)", ""]
        for key, data in found.items():
            section = render(*key, data)
            lines += section[:1] + [""] + looks_line(results, kind, *key, data) + section[2:]
            png = results / f"{kind}-{key[0]}-{key[1]}.png"
            if png.is_file():
                lines += [f"![{kind} {key[0]} {key[1]}](../results/{png.name})", ""]
    return "\n".join(lines).rstrip() + "\n"


def readme_with_block(readme: str, block: str) -> str:
    if BEGIN not in readme or END not in readme:
        raise ReportError(f"README.md has no results block ({BEGIN} ... {END})")
    head, rest = readme.split(BEGIN, 1)
    return head + block + rest.split(END, 1)[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", nargs="?", choices=["collect", "write", "ledger-history"], default="write")
    parser.add_argument("run_dirs", nargs="*", type=Path)
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/results.md or the README block is stale")
    args = parser.parse_args(argv)
    try:
        if args.command == "collect":
            for path in collect(args.run_dirs):
                print(f"published {path.relative_to(ROOT)}")
        if args.command == "ledger-history":
            if read_ledger(RESULTS):
                raise ReportError(f"results/{LEDGER} exists already; its history is written once, before any collect")
            entries = ledger_history()
            (RESULTS / LEDGER).write_text("".join(json.dumps(e) + "\n" for e in entries))
            print(f"wrote {len(entries)} earlier publications into results/{LEDGER}")
        doc = results_markdown(RESULTS)
        readme = readme_with_block(README.read_text(), headline_block(RESULTS))
    except (ReportError, KeyError, json.JSONDecodeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        stale = [p.relative_to(ROOT) for p, text in ((DOCS, doc), (README, readme))
                 if not p.is_file() or p.read_text() != text]
        if stale:
            print(f"stale: {', '.join(map(str, stale))} do not match results/*.json; run python scripts/report.py",
                  file=sys.stderr)
            return 1
        print("docs/results.md and README.md match results/*.json")
        return 0
    DOCS.write_text(doc)
    README.write_text(readme)
    print(f"wrote {DOCS.relative_to(ROOT)} and the README's results block")
    return 0


if __name__ == "__main__":
    sys.exit(main())
