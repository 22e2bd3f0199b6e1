#!/usr/bin/env python
"""Wall time of the initial oracle calls per backend, and the paper's sequential coverage loop
against the batched one (oracle calls, passes), printed as tables.

    python scripts/bench_parallel.py [overrides, e.g. domain=airplane n_train=30 parallel.n_workers=2]
    python scripts/bench_parallel.py coverage_overrides='[learner=rf_paper,detector.bandwidth=0.2]'
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from toil.cli import CONF_DIR, build_domain, instantiate_checked, make_tasks  # noqa: E402


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=overrides)


def time_initial_calls(cfg, backend_name: str, n_workers):
    from toil.oracle_store import CallSpec, OracleLedger
    from toil.parallel import OracleFactory, make_backend

    domain = build_domain(cfg)
    t0 = time.perf_counter()
    factory = OracleFactory(OmegaConf.to_container(cfg.domain, resolve=True),
                            OmegaConf.to_container(cfg.oracle, resolve=True), 0, domain,
                            instantiate_checked(cfg.oracle, domain=domain))
    backend = make_backend({"name": backend_name, "n_workers": n_workers}, factory)
    ledger = OracleLedger(factory=factory, backend=backend)
    train_tasks, _, _ = make_tasks(domain, cfg)
    if backend_name != "serial":  # start the workers (and build their NLPs) outside the timing
        ledger.backend.solve_many([])
        warm = ledger.solve_many([CallSpec(domain.x0, train_tasks[0], "warm-up")])
        del warm
    startup = time.perf_counter() - t0
    t1 = time.perf_counter()
    results = ledger.solve_many([CallSpec(domain.x0, t, "initial") for t in train_tasks])
    wall = time.perf_counter() - t1
    ledger.close()
    return {"backend": backend_name, "startup_s": startup, "wall_s": wall, "ok": sum(bool(r) for r in results),
            "trajectories": [r.controls.copy() if r else None for r in results]}


def coverage_comparison(cfg):
    from toil.algorithms.toil import train_toil
    from toil.evaluation import evaluate_generator
    from toil.oracle_store import OracleLedger

    domain = build_domain(cfg)
    spec = instantiate_checked(cfg.learner)
    oracle = instantiate_checked(cfg.oracle, domain=domain)
    train_tasks, val_tasks, test_tasks = make_tasks(domain, cfg)
    rows = []
    for loop in ("sequential", "batched"):
        ledger = OracleLedger(oracle)
        t0 = time.perf_counter()
        fb = domain.observed_param_indices if spec.feedback else ()
        gen, report = train_toil(domain, ledger, spec, cfg.detector, train_tasks, val_tasks, cfg.max_steps,
                                 cfg.algo.max_passes, fb, loop)
        train_s = time.perf_counter() - t0
        success = np.mean([r.success for r in evaluate_generator(gen, test_tasks, cfg.max_steps)])
        rows.append({"loop": loop, "oracle_calls": ledger.calls, "coverage_calls": report.coverage_calls,
                     "passes": report.passes, "given_up": report.given_up_states, "success": success,
                     "train_s": train_s})
    return rows


def main(argv):
    cov = [a for a in argv if a.startswith("coverage_overrides=")]
    argv = [a for a in argv if not a.startswith("coverage_overrides=")]
    cov_overrides = (cov[-1].split("=", 1)[1].strip("[]").split(",") if cov
                     else ["learner=rf_paper", "detector.bandwidth=0.2"])
    cfg = compose_cfg(argv)
    n_workers = OmegaConf.select(cfg, "parallel.n_workers") or None
    backends = ["serial", "processes"]
    try:
        import ray  # noqa: F401
        backends.append("ray")
    except ImportError:
        pass
    print(f"initial oracle calls: {cfg.n_train} on {cfg.domain._target_.split('.')[-1]}, "
          f"{n_workers or 'all'} workers")
    rows = [time_initial_calls(cfg, b, n_workers) for b in backends]
    ref = rows[0]
    print("| backend | worker start-up (s) | wall time of the calls (s) | speed-up vs serial | verified plans | same plans as serial |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        same = all((a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
                   for a, b in zip(r["trajectories"], ref["trajectories"]))
        print(f"| {r['backend']} | {r['startup_s']:.2f} | {r['wall_s']:.2f} | {ref['wall_s'] / r['wall_s']:.2f}x | "
              f"{r['ok']}/{cfg.n_train} | {same} |")
    cov_cfg = compose_cfg(argv + cov_overrides)
    print(f"\ncoverage loop, serial backend, overrides {cov_overrides}:")
    print("| loop | oracle calls | of which coverage | passes | states given up | test success | training (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in coverage_comparison(cov_cfg):
        print(f"| {r['loop']} | {r['oracle_calls']} | {r['coverage_calls']} | {r['passes']} | {r['given_up']} | "
              f"{r['success']:.2f} | {r['train_s']:.1f} |")


if __name__ == "__main__":
    from toil.interrupt import stop_cleanly

    with stop_cleanly(anywhere=True):  # Ctrl-C / SIGTERM: one line, exit 130 / 143
        main(sys.argv[1:])
