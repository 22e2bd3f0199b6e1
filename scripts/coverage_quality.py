#!/usr/bin/env python
"""Does "uncovered" predict failure? For each detector setting, roll the generator out on
development instances and compare the success of rollouts that stay covered with that of
rollouts that pass through an uncovered state.

    python scripts/coverage_quality.py [quality_n_train=[2,5]] [quality_out=DIR] [overrides]

For every library size in `quality_n_train` (initial controllers of that many training tasks,
no coverage call, so every detector sees the same library) and every detector setting:
  - mmd: the bandwidths `quality_bandwidths` (numbers or 'F*median');
  - knn: `n_neighbors` in `quality_neighbors`;
  - ensemble: every bandwidth of `quality_bandwidths` with every `margin` in `quality_margins`;
it rolls out the `n_test` development instances (`test_seed`; `instances=final` is refused:
nothing is chosen on those) and reports
  - success: the rate with its Wilson 95% interval (a detector's threshold changes selection too);
  - covered rollouts: success of rollouts whose every step is covered; uncovered rollouts: of
    those with at least one uncovered step (each with Wilson intervals);
  - recall: the fraction of failing rollouts with an uncovered step (failures the loop sees);
    false alarms: the fraction of succeeding rollouts with one (calls spent where none was needed);
  - per state: the success of the rollout a covered / an uncovered step belongs to (the rest of
    the rollout from that state succeeds exactly when the rollout does).
Prints the table and writes `coverage_quality.json` and `.md` into `quality_out`
(default benchmarks/coverage_quality/). Oracle answers are saved there and replayed on a rerun.
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import yaml  # noqa: E402

SCRIPT_KEYS = {"quality_n_train": [2, 5], "quality_out": "benchmarks/coverage_quality",
               "quality_bandwidths": [0.1, 0.2, 0.4, 0.8, 1.6, "median"], "quality_neighbors": [1, 2, 4],
               "quality_margins": [1.0, 2.0, 4.0], "quality_detectors": ["mmd", "knn", "ensemble"]}
FINAL_TEST_SEED = 1000


def parse(argv):
    """Script keys (quality_*) and Hydra overrides for the run config."""
    own, overrides = dict(SCRIPT_KEYS), []
    for arg in argv:
        key, _, value = arg.partition("=")
        if key in SCRIPT_KEYS:
            own[key] = value if key == "quality_out" else yaml.safe_load(value)
        else:
            overrides.append(arg)
    return own, overrides


def compose(overrides, detector=None):
    from hydra import compose as hydra_compose, initialize_config_dir
    from toil.cli import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        extra = [f"detector={detector}"] if detector else []
        return hydra_compose("config", overrides=[*overrides, *extra])


def variants(own, median: float):
    """(detector name, parameter name, value, detector config overrides) for every row."""
    rows = []
    for name in own["quality_detectors"]:
        if name == "mmd":
            rows += [("mmd", "bandwidth", b, {"bandwidth": b}) for b in own["quality_bandwidths"]]
        elif name == "knn":
            rows += [("knn", "n_neighbors", k, {"n_neighbors": int(k)}) for k in own["quality_neighbors"]]
        elif name == "ensemble":
            rows += [("ensemble", "bandwidth,margin", f"{b},{m}", {"bandwidth": b, "margin": float(m)})
                     for b in own["quality_bandwidths"] for m in own["quality_margins"]]
        else:
            from toil.cli import fail

            fail(f"invalid quality_detectors entry {name!r}: valid ones are mmd, knn, ensemble")
    return rows


def generator_for(ctx, dcfg, scaler, controllers, feedback):
    from toil.algorithms.toil import bandwidth_candidate, selection_config
    from toil.detectors import detector_from_config
    from toil.generator import SelectionRule, TrajectoryGenerator

    variant = selection_config(dcfg, ctx.domain)
    proto = dcfg.copy()
    if isinstance(proto.get("bandwidth"), str):  # a rule ('F*median'): set below, once the median is known
        proto.bandwidth = "median"
    gen = TrajectoryGenerator(ctx.domain, scaler, None, ctx.spec, feedback, detector=detector_from_config(proto),
                              rule=SelectionRule.from_config(variant))
    for c in controllers:
        gen.add(c)
    if gen.tunes_bandwidth:
        from toil.detectors.mmd import median_heuristic

        median = median_heuristic(np.vstack([c.features for c in controllers]))
        gen = gen.with_bandwidth(bandwidth_candidate(dcfg.bandwidth, median))
    return gen


def quality(runs) -> dict:
    """The covered / uncovered split of a set of rollouts."""
    from toil.stats import wilson_interval

    ok = np.array([r.success for r in runs])
    flagged = np.array([not np.all(r.covered[:r.n_steps]) for r in runs])
    steps_cov = np.concatenate([r.covered[:r.n_steps] for r in runs])
    steps_ok = np.concatenate([np.full(r.n_steps, r.success) for r in runs])

    def rate(mask):
        k, n = int(ok[mask].sum()), int(mask.sum())
        return {"k": k, "n": n, "rate": k / n if n else None, "ci": list(wilson_interval(k, n)) if n else None}

    def step_rate(mask):
        k, n = int(steps_ok[mask].sum()), int(mask.sum())
        return {"k": k, "n": n, "rate": k / n if n else None}

    n_fail, n_ok = int((~ok).sum()), int(ok.sum())
    return {"success": rate(np.ones_like(ok)), "covered_rollouts": rate(~flagged), "uncovered_rollouts": rate(flagged),
            "recall": float(flagged[~ok].mean()) if n_fail else None, "n_fail": n_fail,
            "false_alarm": float(flagged[ok].mean()) if n_ok else None,
            "covered_steps": step_rate(steps_cov), "uncovered_steps": step_rate(~steps_cov),
            "covered_step_fraction": float(steps_cov.mean())}


def diagnostics(gen, runs, max_states: int = 2000) -> dict:
    """How the detector ranks and thresholds the plans at the states the rollouts visited,
    against the plain distance to each plan's nearest knot (in the generator's features):
    - nearest_agreement: how often the least-score plan is the one with the nearest knot;
    - rank_correlation: Spearman correlation, per state, of the K scores with the K distances
      (mean over states): does a higher score mean farther away;
    - scores over thresholds at those states (median, 90th percentile), and the thresholds'
      spread over plans (the calibration);
    - the ensemble's input amplification: each plan's members see its own standardized
      columns, (x - mean_plan) / std_plan; the smallest std_plan, in the generator's units."""
    from scipy.stats import spearmanr

    rows = np.vstack([gen.feature_row(r.states[t], r.condition)[None] for r in runs for t in range(r.n_steps)])
    if len(rows) > max_states:
        from toil.streams import FixedStream, fixed_rng

        rows = rows[fixed_rng(FixedStream.QUALITY_SUBSAMPLE).choice(len(rows), max_states, replace=False)]
    scores = np.asarray(gen.selector.score(rows), float)  # (B, K)
    thr = np.asarray(gen.selector.thresholds, float)
    near = np.stack([((c.features[None] - rows[:, None]) ** 2).sum(-1).min(1) for c in gen.controllers], axis=1)
    rho = [spearmanr(s, d).statistic for s, d in zip(scores, near) if np.ptp(s) > 0 and np.ptp(d) > 0]
    ratio = (scores / np.maximum(thr, 1e-300)[None]).min(axis=1)
    out = {"n_states": int(len(rows)), "nearest_agreement": float(np.mean(scores.argmin(1) == near.argmin(1))),
           "rank_correlation": float(np.nanmean(rho)) if rho else None,
           "least_ratio_median": float(np.median(ratio)), "least_ratio_p90": float(np.quantile(ratio, 0.9)),
           "threshold_min": float(thr.min()), "threshold_median": float(np.median(thr)), "threshold_max": float(thr.max())}
    models = getattr(gen.selector, "models", None)
    if models is not None and hasattr(models[0], "x_scale_"):
        out["plan_std_min"] = [float(np.min(m.x_scale_)) for m in models]
        out["plan_std_below_0.01"] = float(np.mean([np.sum(m.x_scale_ < 0.01) for m in models]))
    return out


def fmt(r):
    return "-" if not r["n"] else f"{r['rate']:.2f} ({r['k']}/{r['n']})"


def table(rows) -> str:
    head = ("| n_train | detector | parameter | success | covered rollouts | uncovered rollouts | recall | "
            "false alarms | covered steps | uncovered steps | covered step fraction |")
    lines = [head, "|" + "---|" * 11]
    for row in rows:
        q = row["quality"]
        s = q["success"]
        lines.append(f"| {row['n_train']} | {row['detector']} | {row['parameter']}={row['value']}"
                     f"{' (h=%.3g)' % row['bandwidth'] if row['detector'] != 'knn' else ''} | "
                     f"{s['rate']:.2f} [{s['ci'][0]:.2f}, {s['ci'][1]:.2f}] ({s['k']}/{s['n']}) | "
                     f"{fmt(q['covered_rollouts'])} | {fmt(q['uncovered_rollouts'])} | "
                     f"{'-' if q['recall'] is None else '%.2f' % q['recall']} | "
                     f"{'-' if q['false_alarm'] is None else '%.2f' % q['false_alarm']} | "
                     f"{fmt(q['covered_steps'])} | {fmt(q['uncovered_steps'])} | {q['covered_step_fraction']:.2f} |")
    return "\n".join(lines)


def main(argv):
    from toil.algorithms.toil import ToilReport, initial_controllers, selection_config
    from toil.cli import prepare
    from toil.cli import fail
    from toil.rollout import generator_policy, rollout
    from toil.settings import feedback_param_indices

    own, overrides = parse(argv)
    out = Path(own["quality_out"])
    rows = []
    for n_train in own["quality_n_train"]:
        base = compose([*overrides, f"n_train={int(n_train)}"])
        if base.test_seed == FINAL_TEST_SEED:
            fail(f"invalid test_seed={base.test_seed}: final instances are for reporting only; "
                 "choose detector settings on development instances (instances=dev)")
        ctx = prepare(base, out / f"{base.domain.get('name', 'domain')}-{base.setting.name}-n{n_train}")
        try:
            feedback = feedback_param_indices(ctx.domain, base.setting.name) if ctx.spec.feedback else ()
            weight = selection_config(base.detector, ctx.domain)["condition_weight"]
            scaler, controllers = initial_controllers(ctx.domain, ctx.ledger, ctx.spec, ctx.train_tasks, feedback,
                                                      ToilReport(), condition_weight=weight)
        finally:
            ctx.ledger.close()
        for name, param, value, extra in variants(own, 0.0):
            dcfg = compose([*overrides, f"n_train={int(n_train)}"], detector=name).detector
            for k, v in extra.items():
                dcfg[k] = v
            gen = generator_for(ctx, dcfg, scaler, controllers, feedback)
            policy = generator_policy(gen)
            runs = [rollout(ctx.domain, policy, t, base.max_steps) for t in ctx.test_tasks]
            row = {"n_train": int(n_train), "detector": name, "parameter": param, "value": value,
                   "bandwidth": gen.bandwidth, "quality": quality(runs), "diagnostics": diagnostics(gen, runs)}
            rows.append(row)
            print(table([row]).splitlines()[-1], flush=True)
            print("   ", json.dumps(row["diagnostics"], default=float)[:400], flush=True)
    meta = {"overrides": overrides, **{k: own[k] for k in SCRIPT_KEYS}, "test_seed": int(base.test_seed),
            "n_test": int(base.n_test), "domain": str(base.domain.get("name", "")), "setting": base.setting.name}
    out.mkdir(parents=True, exist_ok=True)
    (out / "coverage_quality.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=float))
    (out / "coverage_quality.md").write_text(table(rows) + "\n")
    print(table(rows))
    print(f"-> {out / 'coverage_quality.json'}")


if __name__ == "__main__":
    from toil.interrupt import stop_cleanly

    with stop_cleanly(anywhere=True):  # Ctrl-C / SIGTERM: one line, exit 130 / 143
        main(sys.argv[1:])
