#!/usr/bin/env python
"""One table from a Hydra multirun sweep: mean and spread per configuration, seeds pooled.

    python scripts/aggregate.py SWEEP_DIR [--out PREFIX]

Every run directory under SWEEP_DIR (one with metrics.json and .hydra/overrides.yaml) is
one row of data; runs whose overrides differ only in `seed` form one configuration. Prints
a markdown table and writes PREFIX.md and PREFIX.csv (default SWEEP_DIR/summary).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

METRICS = (("success_rate", "success", 1.0), ("oracle_calls", "oracle calls", 1.0),
           ("n_controllers", "controllers", 1.0), ("generation_time_s", "generation ms", 1e3),
           ("training_time_s", "training s", 1.0), ("covered_step_fraction", "covered steps", 1.0))
POOLED = ("seed",)  # overrides that are repetitions, not configurations


def find_runs(sweep_dir: Path) -> list[Path]:
    return sorted(p.parent for p in sweep_dir.rglob("metrics.json") if (p.parent / ".hydra" / "overrides.yaml").is_file())


def configuration(run: Path) -> tuple[str, ...]:
    overrides = yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text()) or []
    return tuple(sorted(str(o) for o in overrides if str(o).split("=", 1)[0].lstrip("+~") not in POOLED))


def summarize(runs: list[Path]) -> list[dict]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for run in runs:
        groups[configuration(run)].append(json.loads((run / "metrics.json").read_text()))
    rows = []
    for config, metrics in sorted(groups.items()):
        row = {"configuration": " ".join(config) or "(defaults)", "runs": len(metrics),
               "seeds": " ".join(str(m.get("seed")) for m in metrics)}
        for key, _, scale in METRICS:
            values = np.array([m[key] for m in metrics if isinstance(m.get(key), (int, float))], float) * scale
            row[f"{key}_mean"] = float(values.mean()) if len(values) else float("nan")
            row[f"{key}_std"] = float(values.std()) if len(values) else float("nan")
            row[f"{key}_min"] = float(values.min()) if len(values) else float("nan")
            row[f"{key}_max"] = float(values.max()) if len(values) else float("nan")
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    head = ["configuration", "runs"] + [label for _, label, _ in METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [f"`{row['configuration']}`", str(row["runs"])]
        for key, _, _ in METRICS:
            digits = 2 if key in ("success_rate", "covered_step_fraction", "generation_time_s") else 1
            cells.append(f"{row[f'{key}_mean']:.{digits}f} ± {row[f'{key}_std']:.{digits}f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n(mean ± standard deviation over seeds; generation ms per test trajectory)\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep_dir", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="output prefix (default SWEEP_DIR/summary)")
    args = parser.parse_args(argv)
    if not args.sweep_dir.is_dir():
        print(f"error: invalid SWEEP_DIR={str(args.sweep_dir)!r}: not a directory", file=sys.stderr)
        return 2
    runs = find_runs(args.sweep_dir)
    if not runs:
        print(f"error: invalid SWEEP_DIR={str(args.sweep_dir)!r}: no run directories (metrics.json + "
              ".hydra/overrides.yaml) under it", file=sys.stderr)
        return 2
    rows = summarize(runs)
    prefix = args.out or args.sweep_dir / "summary"
    prefix.parent.mkdir(parents=True, exist_ok=True)
    text = markdown(rows)
    Path(f"{prefix}.md").write_text(text)
    with open(f"{prefix}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(text + f"-> {prefix}.md, {prefix}.csv ({len(runs)} runs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
