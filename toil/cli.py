"""What `scripts/train.py` and `scripts/evaluate.py` run, kept importable for tests."""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from toil import streams
from toil.errors import ConfigError, GeneratorFileError, fail  # noqa: F401 (fail: scripts import it from here)
from toil.settings import check_setting, sample_tasks

log = logging.getLogger("toil")
CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def when_disturbed(on, off, *, _root_):
    """`${when_disturbed:ON,OFF}` in a config: ON when domain.disturbance.level > 0, else OFF. The
    one switch that turns on what a domain declares for run-time disturbances (conf/tuned/)."""
    level = OmegaConf.select(_root_, "domain.disturbance.level", default=0.0)
    return on if isinstance(level, (int, float)) and not isinstance(level, bool) and level > 0 else off


OmegaConf.register_new_resolver("when_disturbed", when_disturbed, replace=True)


# -- validation before anything expensive ---------------------------------------------------
def searchpath_dirs(argv: list[str]) -> list[Path]:
    """The folders a `hydra.searchpath=[file://DIR, ...]` override adds (a user's own group options,
    e.g. a task file of domain=mjcf's, docs/mjcf.md)."""
    dirs = []
    for arg in argv:
        if arg.startswith("hydra.searchpath="):
            for item in arg.split("=", 1)[1].strip("[]").split(","):
                item = item.strip().strip("'\"")
                if item.startswith("file://"):
                    dirs.append(Path(item[len("file://"):]))
    return dirs


def check_group_choices(argv: list[str], conf_dir: Path = CONF_DIR):
    """Unknown config group options (`learner=foo`) are named with the valid ones, exit 2."""
    groups = {}
    for root in [conf_dir, *searchpath_dirs(argv)]:
        for p in (root.iterdir() if root.is_dir() else ()):
            if p.is_dir():
                groups[p.name] = sorted(set(groups.get(p.name, [])) | {q.stem for q in p.glob("*.yaml")})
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


def check_overrides(argv: list[str], conf_dir: Path = CONF_DIR) -> str | None:
    """Compose the config once up front, so a typo'd key is one line and exit 2, not a traceback.
    Returns the run directory Hydra will use (None for a multirun or if it cannot be told)."""
    check_group_choices(argv, conf_dir)
    if any(a in ("-m", "--multirun") for a in argv) or any(a.startswith("-") for a in argv):
        return None  # multirun lists and hydra flags: Hydra checks them itself
    from hydra import compose, initialize_config_dir

    overrides = [a for a in argv if not a.startswith(("hydra.", "hydra/"))
                 or a.startswith(("hydra.run.dir=", "hydra.searchpath="))]
    from toil.config_schema import validate_run_config

    with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
        try:
            cfg = compose("config", overrides=overrides, return_hydra_config=True)
        except Exception as exc:  # Hydra's own message, folded onto one line
            cfg = _composed_with_new_keys(compose, overrides)  # a misspelt key: the schema names the nearest
            if cfg is None:
                text = str(exc) + ("\n" + str(exc.__cause__) if exc.__cause__ else "")
                lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith(
                    ("full_key", "object_type", "To append", "reference_type"))]
                fail(f"invalid override: {' '.join(lines)}")
        resume = [a.split("=", 1)[1] for a in argv if a.startswith("resume=") and a != "resume=null"]
        if resume:  # the overrides were replayed from that run's directory: someone else's input
            from toil.run_config import check_targets

            try:
                check_targets(cfg, Path(resume[-1]) / ".hydra" / "overrides.yaml")
            except ConfigError as exc:
                fail(str(exc))
        try:  # every key's type, range and choices, before the run directory and any heavy import
            validate_run_config(cfg)
        except ConfigError as exc:
            fail(str(exc))
        return _resolved_run_dir(cfg)


def _composed_with_new_keys(compose, overrides: list[str]):
    """The config with every `key=value` override of a key the config lacks taken as `+key=value`,
    so that the schema's check can name the key and the nearest valid one; None if that does not
    compose either (the override was wrong in another way)."""
    added = [f"+{o}" if "=" in o and not o.startswith(("+", "~", "hydra.")) and "." in o.split("=", 1)[0]
             else o for o in overrides]
    try:
        return compose("config", overrides=added, return_hydra_config=True)
    except Exception:
        return None


def _resolved_run_dir(cfg) -> str | None:
    try:
        return str(OmegaConf.select(cfg, "hydra.run.dir", throw_on_missing=True))
    except Exception:  # an interpolation only Hydra's own run can resolve: no early lock then
        return None


_PLAIN_PATH = re.compile(r"[A-Za-z0-9_./:+-]+")


def claim_run_dir(argv: list[str], run_dir: str | None) -> list[str]:
    """Lock the run directory before Hydra writes into it (a second run must not overwrite the
    first one's .hydra/), refuse one that holds another run unless `resume=`; argv with
    hydra.run.dir pinned to that directory (a default with a timestamp would be resolved again
    by Hydra, maybe a second later). One line and exit 2 if the directory is taken."""
    from toil import runlock

    if run_dir is None:
        return argv
    from toil.io_faults import exit_on_io_fault

    resume = any(a.startswith("resume=") and a != "resume=null" for a in argv)
    try:
        with exit_on_io_fault():  # a folder that cannot be made or written: one line, exit 1
            runlock.claim_run_dir(run_dir, resume)
    except ConfigError as exc:
        fail(str(exc))
    quoted = run_dir if _PLAIN_PATH.fullmatch(run_dir) else "'" + run_dir.replace("\\", "\\\\").replace("'", "\\'") + "'"
    return [a for a in argv if not a.startswith("hydra.run.dir=")] + [f"hydra.run.dir={quoted}"]


def resume_argv(argv: list[str]) -> list[str]:
    """`resume=DIR` -> the interrupted run's own overrides, its run directory, and resume=DIR."""
    resume = [a for a in argv if a.startswith("resume=")]
    if not resume:
        return argv
    run_dir = Path(resume[-1].split("=", 1)[1])
    if len(argv) != 1:
        fail(f"invalid arguments {[a for a in argv if not a.startswith('resume=')]}: resume={run_dir} "
             "continues that run with its own configuration and takes no other arguments")
    saved = run_dir / ".hydra" / "overrides.yaml"
    if not saved.is_file():
        fail(f"invalid resume={str(run_dir)!r}: no .hydra/overrides.yaml there (not a train.py run directory)")
    from toil.run_config import check_replayed_overrides

    try:
        saved_overrides = OmegaConf.load(saved)
        overrides = [o for o in check_replayed_overrides(saved_overrides, saved)
                     if not o.startswith(("hydra.run.dir=", "resume="))]
    except ConfigError as exc:
        fail(str(exc))
    except Exception as exc:  # not YAML, or not a list: someone else's file, one line
        fail(f"invalid resume={str(run_dir)!r}: {saved} is not a list of overrides ({' '.join(str(exc).split())})")
    return [*map(str, overrides), f"hydra.run.dir={run_dir}", f"resume={run_dir}"]


def saved_run_config(run: Path):
    """The config a run directory was made with: `.hydra/config.yaml` (train.py) or
    `config.yaml` (an algorithm's sub-directory of a benchmark run); None if neither exists."""
    from toil.run_config import load_run_config

    for candidate in (Path(run) / ".hydra" / "config.yaml", Path(run) / "config.yaml"):
        if candidate.exists():
            return load_run_config(candidate)  # another's file: only our targets (toil/run_config.py)
    return None


def reuse_dirs(cfg: DictConfig) -> list[Path]:
    """The oracle folders of the runs named by `reuse_oracle_from` (a run dir, or its oracle/)."""
    runs = OmegaConf.select(cfg, "reuse_oracle_from", default=None) or []
    if isinstance(runs, str):
        runs = [runs]
    return [Path(r) if Path(r).name == "oracle" else Path(r) / "oracle" for r in runs]


def answer_neutral_keys(cfg: DictConfig) -> frozenset:
    """Dotted config keys the configured oracle declares change none of its answers
    (`AnswerNeutralKeys`, toil/domain.py); none where it declares nothing."""
    from toil.domain import AnswerNeutralKeys
    from toil.parallel import oracle_class

    cls = oracle_class(OmegaConf.to_container(cfg.oracle, resolve=True))
    return frozenset(cls.answer_neutral_keys) if isinstance(cls, AnswerNeutralKeys) else frozenset()


def oracle_defaults(oracle_cfg: dict) -> dict:
    """The keyword defaults of the configured oracle class's constructor."""
    import inspect

    from toil.parallel import oracle_class

    params = inspect.signature(oracle_class(oracle_cfg).__init__).parameters.values()
    return {p.name: list(p.default) if isinstance(p.default, tuple) else p.default for p in params
            if p.default is not inspect.Parameter.empty
            and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def check_same_oracle(cfg: DictConfig, run: Path):
    """A saved answer may stand in for a solve only if the same oracle on the same dynamics gave
    it: the other run's `oracle`, `domain` (but keys no answer depends on) and `setting` (a robust
    or a plain solve) configs must match."""
    other = saved_run_config(run)
    if other is None:
        raise ConfigError("reuse_oracle_from", str(run), "has no .hydra/config.yaml or config.yaml to compare with")
    neutral = answer_neutral_keys(cfg)
    for group in ("oracle", "domain", "setting"):
        mine = OmegaConf.to_container(cfg[group], resolve=True)
        theirs = OmegaConf.to_container(other[group], resolve=True)
        if group == "oracle":  # a key one config leaves out stands at the oracle's own default
            defaults = oracle_defaults(mine)
            mine, theirs = {**defaults, **mine}, {**defaults, **theirs}
        for key in sorted(set(mine) | set(theirs)):
            if f"{group}.{key}" in neutral or f"{group}.{key}" == "domain.disturbance":
                continue  # run-time disturbances never reach an oracle (toil/domain.py RunTimeDisturbances)
            if mine.get(key) != theirs.get(key):
                raise ConfigError("reuse_oracle_from", str(run),
                                  f"was solved with {group}.{key}={theirs.get(key)!r}, this run has {mine.get(key)!r}: "
                                  "its answers are not this oracle's")


def charge_reused_calls(metrics: dict, ledger) -> dict:
    """An answer reused from another run is still this run's oracle call: its solve time is
    added to the training time, as if it had been solved again."""
    metrics["oracle_calls_reused"] = ledger.reused
    metrics["reused_oracle_time_s"] = ledger.reused_time_s
    metrics["training_time_s"] = metrics.get("training_time_s", 0.0) + ledger.reused_time_s
    return metrics


def validate_config(cfg: DictConfig):
    """Everything a user can get wrong in `cfg`, before any oracle call: `check_groups`, then what
    a record cannot say: the runs named by `reuse_oracle_from`, the algorithm's and the detector's
    targets, the adaptive budget against `n_train`."""
    check_groups(cfg)
    for run in reuse_dirs(cfg):
        if not run.is_dir():
            raise ConfigError("reuse_oracle_from", str(run.parent), "expected run directories that hold an oracle/ folder")
        check_same_oracle(cfg, run.parent)
    algorithm_entry(cfg)  # its entry point exists
    from toil.detectors import detector_from_config

    detector_from_config(cfg.detector)  # one of the detectors a saved generator may name
    if cfg.algo.name == "toil" and cfg.algo.get("coverage", None) == "adaptive":
        from toil.coverage import AdaptiveOptions

        AdaptiveOptions.from_config(cfg).check_budget(cfg.n_train)


def check_groups(cfg):
    """Each key's type, range and choices (the records of toil/config_schema.py), then a
    recording's oracle run and a Ray address (probed with a short timeout): one line and exit 2
    before any oracle call. Groups a config leaves out are skipped (tests build small configs)."""
    from toil.config_schema import validate_run_config

    validate_run_config(cfg)
    oracle_run = OmegaConf.select(cfg, "log.oracle_run", default=None)
    if OmegaConf.select(cfg, "log.name") == "rerun" and oracle_run is not None \
            and not (Path(str(oracle_run)) / "rollouts.npz").is_file():
        raise ConfigError("log.oracle_run", oracle_run, "expected null or a run directory of algo=trajopt "
                                                        "holding rollouts.npz")
    parallel = OmegaConf.select(cfg, "parallel")
    if parallel is not None:
        from toil.parallel import check_parallel_config

        check_parallel_config(OmegaConf.to_container(parallel, resolve=True))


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


def check_estimator(key: str, prototype, domain):
    """Fit a copy on a few random rows now, so a bad hyper-parameter is a one-line error before
    any oracle call instead of a traceback after the first trajectory."""
    if prototype is None:
        return
    from sklearn.base import clone

    rng = streams.fixed_rng(streams.FixedStream.CONFIG_PROBE)
    n_features = domain.features(domain.x0[None], domain.sample_tasks(1, rng)[0].condition).shape[1]
    X, y = rng.normal(size=(8, n_features)), rng.normal(size=(8, domain.control_dim + 1))
    try:
        clone(prototype).fit(X, y)
    except Exception as exc:  # scikit-learn's own parameter validation names the bad value
        params = prototype.get_params()  # the estimator contract
        raise ConfigError(key, params, " ".join(str(exc).split())) from None


def build_domain(cfg: DictConfig):
    return instantiate_checked(cfg.domain)


def make_tasks(domain, cfg: DictConfig):
    """Training, validation and test tasks for the setting (partial: o plus M posterior samples)."""
    train = sample_tasks(domain, cfg.setting, cfg.n_train, streams.rng(cfg.seed, streams.Stream.TRAIN))
    val = sample_tasks(domain, cfg.setting, cfg.n_val, streams.rng(cfg.seed, streams.Stream.VALIDATION))
    test = sample_tasks(domain, cfg.setting, cfg.n_test, streams.rng(cfg.test_seed, streams.Stream.TEST))
    from toil.rollout import disturb_tasks

    train_level = OmegaConf.select(cfg, "train_disturbance_level", default=0.0) or 0.0
    if train_level > 0:  # training meets run-time disturbances too (at its own level and streams)
        trained = domain.at_disturbance_level(float(train_level))
        train = disturb_tasks(trained, train, cfg.seed, cfg.max_steps, streams.Stream.TRAIN_DISTURBANCE)
        val = disturb_tasks(trained, val, cfg.seed, cfg.max_steps, streams.Stream.VAL_DISTURBANCE)
    return train, val, disturb_tasks(domain, test, cfg.test_seed, cfg.max_steps)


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


# the algorithms: one conf/algo/<name>.yaml each, whose `_target_` is its entry point
# run(ctx) -> (test rollouts, metrics, generator or None)
ALGORITHMS = tuple(sorted(p.stem for p in (CONF_DIR / "algo").glob("*.yaml")))


def algorithm_entry(cfg: DictConfig):
    """The `run(ctx)` that `algo._target_` names (checked before any oracle call)."""
    from hydra.utils import get_method

    target = OmegaConf.select(cfg, "algo._target_", default=None)
    if not isinstance(target, str) or not target:
        raise ConfigError("algo._target_", target, f"expected the dotted path of algo={cfg.algo.name}'s "
                                                   "run(ctx), e.g. toil.algorithms.toil.run")
    try:
        entry = get_method(target)
    except Exception as exc:  # Hydra's message names the module or attribute it could not find
        raise ConfigError("algo._target_", target, " ".join(str(exc).split())) from None
    return entry


def run_algorithm(ctx: RunContext):
    """The configured algorithm on `ctx`: (test rollouts, metrics, generator or None)."""
    return algorithm_entry(ctx.cfg)(ctx)


def prepare(cfg: DictConfig, run_dir: Path, reuse_from=()) -> RunContext:
    """Validate everything a user can get wrong, then build the pieces. No oracle call yet.

    `reuse_from`: oracle directories of earlier runs whose answers to identical questions are
    reused (and their solve time charged) instead of solved again: the benchmark's algorithms."""
    from toil import runlock
    from toil.oracle_store import OracleLedger
    from toil.parallel import OracleFactory, check_oracle_serves, make_backend

    try:
        runlock.acquire(run_dir)  # one writer per run directory (held until this process ends)
        validate_config(cfg)
        domain = build_domain(cfg)
        check_setting(domain, cfg.setting)
        from toil.rollout import check_train_disturbance

        check_train_disturbance(domain, OmegaConf.select(cfg, "train_disturbance_level", default=0.0))
        spec = instantiate_checked(cfg.learner)
        check_estimator("learner.regressor", spec.regressor, domain)
        if OmegaConf.select(cfg, "algo.regressor") is not None:
            check_estimator("algo.regressor", instantiate_checked(cfg.algo.regressor), domain)
        oracle_cfg = OmegaConf.to_container(cfg.oracle, resolve=True)
        check_oracle_serves(str(oracle_cfg.get("_target_")), oracle_cfg, domain, CONF_DIR)  # before it is built
        oracle = instantiate_checked(cfg.oracle, domain=domain)
        faults = OmegaConf.select(cfg, "inject_oracle_failures", default=0)
        factory = OracleFactory(OmegaConf.to_container(cfg.domain, resolve=True),
                                OmegaConf.to_container(cfg.oracle, resolve=True), faults, domain, oracle)
        parallel = OmegaConf.select(cfg, "parallel", default=None) or {"name": "serial"}
        backend = make_backend(parallel, factory)
        train_tasks, val_tasks, test_tasks = make_tasks(domain, cfg)  # a domain may refuse the setting's draws
    except ConfigError as exc:
        fail(str(exc))
    resume = OmegaConf.select(cfg, "resume", default=None) is not None
    ledger = OracleLedger(directory=run_dir / "oracle", resume=resume, factory=factory, backend=backend,
                          reuse_from=[*reuse_dirs(cfg), *reuse_from])
    return RunContext(cfg, domain, spec, ledger, train_tasks, val_tasks, test_tasks, run_dir)


def oracle_build_times(oracle) -> dict:
    """metrics.json's oracle build times (None where the oracle does not report them)."""
    from toil.domain import ReportsBuildTime

    reports = isinstance(oracle, ReportsBuildTime)
    return {"oracle_build_time_s": oracle.build_time_s if reports else None,
            "robust_oracle_build_time_s": oracle.robust_build_time_s if reports else None}


def train_main(cfg: DictConfig, run_dir: Path) -> dict:
    """Train and evaluate into `run_dir`; a full disk or an unwritable folder is one line naming
    the path, exit 1, with what was saved kept and the resume command (toil/io_faults.py)."""
    from toil.interrupt import resume_command
    from toil.io_faults import exit_on_io_fault

    from toil.solver_chatter import captured_solver_chatter

    with exit_on_io_fault(run_dir, resume_command("scripts/train.py", run_dir)), captured_solver_chatter():
        return _train_main(cfg, run_dir)


def _train_main(cfg: DictConfig, run_dir: Path) -> dict:
    from toil import runlock
    from toil.evaluation import rollout_metrics, save_json, save_rollouts
    from toil.oracle_store import ResumeError

    try:  # already claimed by scripts/train.py; here for a multirun's jobs and in-process callers
        runlock.claim_run_dir(run_dir, resume=OmegaConf.select(cfg, "resume", default=None) is not None)
    except ConfigError as exc:
        fail(str(exc))
    resume = OmegaConf.select(cfg, "resume", default=None)
    if resume is not None:  # its overrides were replayed from the run directory (resume_argv)
        from toil.run_config import check_targets

        try:
            check_targets(cfg, Path(str(resume)) / ".hydra" / "overrides.yaml")
        except ConfigError as exc:
            fail(str(exc))
    from toil.progress import emit

    emit(f"{cfg.algo.name}/{cfg.learner.name} ({cfg.setting.name}): checking the config, building the domain "
         f"and its oracle -> {run_dir}")
    ctx = prepare(cfg, run_dir)
    recording = OmegaConf.select(cfg, "log.name") == "rerun"
    if recording:  # fail on a missing rerun-sdk before any oracle call
        from toil.recording import record_run, require_rerun
        require_rerun()
    metrics = {"algo": cfg.algo.name, "domain": ctx.domain.name, "setting": cfg.setting.name,
               "learner": ctx.spec.name, "seed": cfg.seed, "test_seed": cfg.test_seed, "n_train": cfg.n_train,
               **oracle_build_times(ctx.ledger.oracle)}
    try:
        rollouts, algo_metrics, _generator = run_algorithm(ctx)
        ctx.ledger.check_not_broken(final=True)  # a short run whose every oracle call raised
    except (ResumeError, ConfigError) as exc:  # an algorithm's own keys are checked before its first call
        fail(str(exc))
    finally:
        ctx.ledger.close()
    metrics.update(algo_metrics)
    metrics.setdefault("policy_path", cfg.algo.name)  # the algorithm's own policy
    log.info("policy path: %s", metrics["policy_path"])
    charge_reused_calls(metrics, ctx.ledger)
    metrics["oracle_calls_replayed"] = ctx.ledger.replayed
    metrics["oracle_errors"] = ctx.ledger.errors  # calls that raised (apart from oracle_failures: no plan)
    metrics["oracle_calls_resolved_damaged"] = ctx.ledger.resolved_damaged
    metrics["parallel"] = ctx.ledger.backend.name
    metrics.update(rollout_metrics(rollouts))
    save_rollouts(run_dir / "rollouts.npz", ctx.domain, rollouts, cfg.setting.name)
    save_json(run_dir / "metrics.json", metrics)
    if recording:  # after evaluation, from the stored rollouts: nothing on the timed path
        record_run(cfg.log, ctx, rollouts, _generator)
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


def check_writable(directory: Path):
    """`directory` can be made and written (a probe file, removed): else one line, exit 1."""
    import os
    import tempfile

    from toil.io_faults import exit_on_io_fault

    with exit_on_io_fault():
        Path(directory).mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".write-probe-")
        os.close(fd)
        os.unlink(probe)


def evaluate_main(argv: list[str]) -> dict:
    args = parse_key_values(argv, {"run_dir": Path, "n_test": int, "seed": int, "out_dir": Path})
    if "run_dir" not in args:
        fail("missing run_dir=DIR (a directory written by scripts/train.py)")
    run_dir = args["run_dir"]
    cfg_path = run_dir / ".hydra" / "config.yaml"
    if not cfg_path.is_file():
        fail(f"invalid run_dir={str(run_dir)!r}: no .hydra/config.yaml there (not a train.py run directory)")
    from toil.run_config import load_run_config

    try:
        cfg = load_run_config(cfg_path)  # another's file: only our targets are built
    except ConfigError as exc:
        fail(str(exc))
    if cfg.algo.name != "toil":
        fail(f"invalid run_dir={str(run_dir)!r}: algo={cfg.algo.name} saves no generator")
    if args.get("n_test", 1) < 1:
        fail(f"invalid n_test={args['n_test']}: expected an integer >= 1")
    print(f"evaluate: building the domain and loading {run_dir / 'generator.npz'}", flush=True)  # the imports take a while
    from toil.evaluation import evaluate_generator, rollout_metrics, save_json, save_rollouts  # the heavy imports
    from toil.generator import TrajectoryGenerator

    try:
        domain = build_domain(cfg)
        generator = TrajectoryGenerator.load(run_dir / "generator.npz", domain)
    except (ConfigError, GeneratorFileError) as exc:
        fail(str(exc))
    n_test = args.get("n_test", cfg.n_test)
    seed = args.get("seed", cfg.test_seed)
    out_dir = args.get("out_dir", run_dir / f"evaluate-seed{seed}-n{n_test}")
    check_writable(out_dir)  # before the evaluation, not after it
    tasks = sample_tasks(domain, cfg.setting, n_test, streams.rng(seed, streams.Stream.TEST))
    from toil.rollout import disturb_tasks

    tasks = disturb_tasks(domain, tasks, seed, cfg.max_steps)
    rollouts = evaluate_generator(generator, tasks, cfg.max_steps)
    metrics = {"algo": cfg.algo.name, "domain": domain.name, "setting": cfg.setting.name,
               "learner": cfg.learner.name, "test_seed": seed, "n_controllers": len(generator),
               "policy_path": generator.policy_path,
               "training_time_s": float("nan"), "oracle_calls": 0, **rollout_metrics(rollouts)}
    from toil.io_faults import exit_on_io_fault

    with exit_on_io_fault(out_dir):  # nothing to resume: the evaluation is run again
        save_rollouts(out_dir / "rollouts.npz", domain, rollouts, cfg.setting.name)
        save_json(out_dir / "metrics.json", metrics)
    print(f"success {metrics['n_success']}/{n_test} = {metrics['success_rate']:.2f}, generation "
          f"{1e3 * metrics['generation_time_s']:.2f} ms/trajectory -> {out_dir}")
    return metrics
