"""What `scripts/train.py` and `scripts/evaluate.py` run, kept importable for tests."""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from toil.errors import ConfigError, GeneratorFileError

log = logging.getLogger("toil")
CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
SETTINGS = ("observable",)


def fail(message: str, code: int = 2):
    """A user error: one line on stderr, no traceback, a non-zero exit."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


# -- validation before anything expensive ---------------------------------------------------
def check_group_choices(argv: list[str], conf_dir: Path = CONF_DIR):
    """Unknown config group options (`learner=foo`) are named with the valid ones, exit 2."""
    groups = {p.name: sorted(q.stem for q in p.glob("*.yaml")) for p in conf_dir.iterdir() if p.is_dir()}
    for arg in argv:
        if "=" not in arg or arg.startswith("-"):
            continue
        key, value = arg.split("=", 1)
        key = key.lstrip("+~")
        if key.startswith("hydra") or "." in key or key not in groups or not value:
            continue
        for choice in value.split(","):  # multirun lists
            choice = choice.strip()
            if choice and choice not in groups[key] and choice != "null":
                fail(f"invalid {key}={choice!r}: valid options are {', '.join(groups[key])}")


def _int_at_least(cfg, key: str, lo: int):
    value = OmegaConf.select(cfg, key)
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ConfigError(key, value, f"expected an integer >= {lo}")
    return value


def validate_config(cfg: DictConfig):
    for key, lo in (("n_train", 1), ("n_test", 1), ("n_val", 1), ("max_steps", 1), ("seed", 0),
                    ("test_seed", 0)):
        _int_at_least(cfg, key, lo)
    if cfg.algo.name == "toil":
        _int_at_least(cfg, "algo.max_passes", 0)
    if cfg.setting.name not in SETTINGS:
        raise ConfigError("setting", cfg.setting.name, f"valid settings are {', '.join(SETTINGS)}")
    if cfg.algo.name not in ALGORITHMS:
        raise ConfigError("algo", cfg.algo.name, f"valid algorithms are {', '.join(ALGORITHMS)}")
    bw = cfg.detector.bandwidth
    if bw not in ("auto", "median"):
        try:
            ok = float(bw) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError("detector.bandwidth", bw, "expected 'auto', 'median' or a positive number")


def instantiate_checked(node, **kwargs):
    """hydra.utils.instantiate, with a ConfigError raised inside re-raised as itself."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(node, _convert_="all", **kwargs)
    except InstantiationException as exc:
        cause = exc.__cause__
        while cause is not None and not isinstance(cause, ConfigError):
            cause = cause.__cause__
        if cause is not None:
            raise cause from None
        raise


def build_domain(cfg: DictConfig):
    return instantiate_checked(cfg.domain)


def make_tasks(domain, cfg: DictConfig):
    train = domain.sample_tasks(cfg.n_train, np.random.default_rng([cfg.seed, 0]))
    val = domain.sample_tasks(cfg.n_val, np.random.default_rng([cfg.seed, 1]))
    test = domain.sample_tasks(cfg.n_test, np.random.default_rng([cfg.test_seed, 2]))
    return train, val, test


# -- train ----------------------------------------------------------------------------------------
@dataclass
class RunContext:
    """Everything an algorithm entry point needs; built after validation, before any oracle call."""

    cfg: DictConfig
    domain: object
    spec: object  # ControllerSpec from the learner= group
    ledger: object  # OracleLedger: every oracle call goes through it
    train_tasks: list
    val_tasks: list
    test_tasks: list
    run_dir: Path


def run_toil(ctx: RunContext):
    """Algorithm 1, then Algorithm 3 on the test tasks. Returns (rollouts, metrics, generator)."""
    from toil.algorithms.toil import train_toil
    from toil.evaluation import evaluate_generator

    t0 = time.perf_counter()
    feedback = ctx.domain.observed_param_indices if ctx.spec.feedback else ()
    generator, report = train_toil(ctx.domain, ctx.ledger, ctx.spec, ctx.cfg.detector, ctx.train_tasks,
                                   ctx.val_tasks, ctx.cfg.max_steps, ctx.cfg.algo.max_passes, feedback)
    metrics = {"training_time_s": time.perf_counter() - t0, "oracle_calls": ctx.ledger.calls,
               "oracle_failures": ctx.ledger.failures, "oracle_solve_time_s": ctx.ledger.solve_time_s,
               "n_controllers": len(generator), "bandwidth": report.bandwidth,
               "median_bandwidth": report.median_bandwidth, "bandwidth_validation": report.bandwidth_validation,
               "coverage_passes": report.passes, "coverage_oracle_calls": report.coverage_calls,
               "given_up_states": report.given_up_states, "hit_max_passes": report.hit_max_passes,
               "initial_oracle_failures": report.initial_failures}
    if ctx.cfg.save_generator:
        generator.save(ctx.run_dir / "generator.npz")
    return evaluate_generator(generator, ctx.test_tasks, ctx.cfg.max_steps), metrics, generator


def run_online_trajopt(ctx: RunContext):
    from toil.algorithms.trajopt import run_trajopt

    rollouts = run_trajopt(ctx.domain, ctx.ledger, ctx.test_tasks, ctx.cfg.max_steps)
    metrics = {"learner": None, "training_time_s": 0.0, "oracle_calls": 0,
               "online_oracle_calls": ctx.ledger.calls, "oracle_failures": ctx.ledger.failures,
               "n_controllers": 0}
    return rollouts, metrics, None


# algo name -> entry point(ctx) -> (test rollouts, metrics, generator or None)
ALGORITHMS = {"toil": run_toil, "trajopt": run_online_trajopt}


def prepare(cfg: DictConfig, run_dir: Path) -> RunContext:
    """Validate everything a user can get wrong, then build the pieces. No oracle call yet."""
    from toil.oracle_store import OracleLedger

    try:
        validate_config(cfg)
        domain = build_domain(cfg)
        spec = instantiate_checked(cfg.learner)
        oracle = instantiate_checked(cfg.oracle, domain=domain)
    except ConfigError as exc:
        fail(str(exc))
    train_tasks, val_tasks, test_tasks = make_tasks(domain, cfg)
    return RunContext(cfg, domain, spec, OracleLedger(oracle, run_dir / "oracle"), train_tasks, val_tasks,
                      test_tasks, run_dir)


def train_main(cfg: DictConfig, run_dir: Path) -> dict:
    from toil.evaluation import rollout_metrics, save_json, save_rollouts

    ctx = prepare(cfg, run_dir)
    oracle = ctx.ledger.oracle
    metrics = {"algo": cfg.algo.name, "domain": ctx.domain.name, "setting": cfg.setting.name,
               "learner": ctx.spec.name, "seed": cfg.seed, "test_seed": cfg.test_seed, "n_train": cfg.n_train,
               "oracle_build_time_s": getattr(oracle, "build_time_s", None)}
    rollouts, algo_metrics, _generator = ALGORITHMS[cfg.algo.name](ctx)
    metrics.update(algo_metrics)
    metrics.update(rollout_metrics(rollouts))
    save_rollouts(run_dir / "rollouts.npz", ctx.domain, rollouts)
    save_json(run_dir / "metrics.json", metrics)
    print(summary_line(metrics, run_dir))
    return metrics


def summary_line(m: dict, run_dir: Path) -> str:
    return (f"{m['algo']}/{m['learner'] or '-'} on {m['domain']} ({m['setting']}): "
            f"success {m['n_success']}/{m['n_test']} = {m['success_rate']:.2f}, "
            f"generation {1e3 * m['generation_time_s']:.2f} ms/trajectory, "
            f"training {m['training_time_s']:.1f} s, oracle calls {m['oracle_calls']}, "
            f"controllers {m['n_controllers']} -> {run_dir}")


# -- evaluate -------------------------------------------------------------------------------------
def parse_key_values(argv: list[str], allowed: dict) -> dict:
    out = {}
    for arg in argv:
        if "=" not in arg:
            fail(f"invalid argument {arg!r}: expected key=value with key one of {', '.join(allowed)}")
        key, value = arg.split("=", 1)
        if key not in allowed:
            fail(f"invalid key {key!r}: valid keys are {', '.join(allowed)}")
        try:
            out[key] = allowed[key](value)
        except ValueError:
            fail(f"invalid {key}={value!r}: expected {allowed[key].__name__}")
    return out


def evaluate_main(argv: list[str]) -> dict:
    from toil.evaluation import evaluate_generator, rollout_metrics, save_json, save_rollouts
    from toil.generator import TrajectoryGenerator

    args = parse_key_values(argv, {"run_dir": Path, "n_test": int, "seed": int, "out_dir": Path})
    if "run_dir" not in args:
        fail("missing run_dir=DIR (a directory written by scripts/train.py)")
    run_dir = args["run_dir"]
    cfg_path = run_dir / ".hydra" / "config.yaml"
    if not cfg_path.is_file():
        fail(f"invalid run_dir={str(run_dir)!r}: no .hydra/config.yaml there (not a train.py run directory)")
    cfg = OmegaConf.load(cfg_path)
    if cfg.algo.name != "toil":
        fail(f"invalid run_dir={str(run_dir)!r}: algo={cfg.algo.name} saves no generator")
    if args.get("n_test", 1) < 1:
        fail(f"invalid n_test={args['n_test']}: expected an integer >= 1")
    try:
        domain = build_domain(cfg)
        generator = TrajectoryGenerator.load(run_dir / "generator.npz", domain)
    except (ConfigError, GeneratorFileError) as exc:
        fail(str(exc))
    n_test = args.get("n_test", cfg.n_test)
    seed = args.get("seed", cfg.test_seed)
    tasks = domain.sample_tasks(n_test, np.random.default_rng([seed, 2]))
    rollouts = evaluate_generator(generator, tasks, cfg.max_steps)
    metrics = {"algo": cfg.algo.name, "domain": domain.name, "setting": cfg.setting.name,
               "learner": cfg.learner.name, "test_seed": seed, "n_controllers": len(generator),
               "training_time_s": float("nan"), "oracle_calls": 0, **rollout_metrics(rollouts)}
    out_dir = args.get("out_dir", run_dir / f"evaluate-seed{seed}-n{n_test}")
    save_rollouts(out_dir / "rollouts.npz", domain, rollouts)
    save_json(out_dir / "metrics.json", metrics)
    print(f"success {metrics['n_success']}/{n_test} = {metrics['success_rate']:.2f}, generation "
          f"{1e3 * metrics['generation_time_s']:.2f} ms/trajectory -> {out_dir}")
    return metrics
