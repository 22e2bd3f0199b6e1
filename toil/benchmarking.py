"""Several algorithms (or variants of one) on the same tasks, with the statistics that make the
comparison readable: what `scripts/benchmark.py`, `scripts/budget.py`, `scripts/ablation.py`,
`scripts/robustness.py` and `scripts/scaling.py` share.

Every row carries the success rate with its Wilson 95% interval (`success_ci`), the per-instance
outcomes (`instance_success`, so anyone can redo a paired test), and every row but the reference
(TOIL) an exact McNemar p-value against it on the paired instances (`p_vs_toil`). Generation
times are one pass over the same test instances for every algorithm: mean and median per
trajectory.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from toil.errors import ConfigError
from toil.stats import format_p, format_rate, mcnemar_exact, wilson_interval


def machine_description() -> dict:
    """The machine a timing was measured on (`cpu_model`, `logical_cpus`), for the timing rows:
    the project's machine is a shared VM whose host can change between sessions, and timings
    from two hosts do not compare. On Linux the model name carries the CPU's family and model
    numbers, as a VM's model name may be only the vendor's brand."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            fields = dict(line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines() if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        model = f"{fields['model name']} (family {fields['cpu family']}, model {fields['model']})"
    except (OSError, KeyError):
        pass  # not Linux (or no such fields): the platform's own name
    return {"cpu_model": model, "logical_cpus": os.cpu_count() or 0}


@dataclass(frozen=True)
class Variant:
    """One row: an algorithm with its own overrides (`algo.max_passes=0`: TOIL without its loop)."""

    name: str
    algo: str
    overrides: tuple[str, ...] = field(default_factory=tuple)


def split_algo_overrides(overrides: list[str], algo_keys) -> list[str]:
    """`algo.KEY=VALUE` applies to the algorithms that have KEY (e.g. algo.iterations: DAgger only),
    a nested `algo.KEY.SUB=VALUE` (algo.recovery.draws) to those that have KEY.SUB."""
    from omegaconf import OmegaConf

    missing = object()
    return [o for o in overrides if o.startswith("algo.")
            and OmegaConf.select(algo_keys, o.split("=", 1)[0][5:], default=missing) is not missing]


def compose_variant(variant: Variant, common: list[str], algo_overrides: list[str]):
    """The config of one row; needs Hydra initialized (inside `hydra.main` or `initialize_config_dir`)."""
    from hydra import compose

    base = [o for o in common if not o.startswith(("benchmark_algos=", "algo=", "algo."))]
    algo_keys = compose("config", overrides=base + [f"algo={variant.algo}"]).algo
    own = split_algo_overrides(algo_overrides, algo_keys)
    return compose("config", overrides=base + [f"algo={variant.algo}"] + own + list(variant.overrides))


def run_variant(cfg, sub: Path, name: str, reuse_from=()) -> dict:
    """Train and evaluate one config in `sub`; its metrics row (not yet with paired statistics)."""
    from toil.cli import charge_reused_calls, fail, oracle_build_times, prepare, run_algorithm
    from toil.evaluation import rollout_metrics, save_json, save_rollouts
    from toil.oracle_store import ResumeError
    from toil.progress import emit

    from toil.oracle_store import atomic_write_bytes

    try:
        kept = finished_row(cfg, sub, name)
    except ConfigError as exc:
        fail(str(exc))
    if kept is not None:
        emit(f"{name}: finished before the resume, kept from {sub / 'metrics.json'} (not solved again)")
        return kept
    atomic_write_bytes(sub / "config.yaml", OmegaConf.to_yaml(cfg).encode())
    ctx = prepare(cfg, sub, reuse_from=reuse_from)
    emit(f"{name}: started ({cfg.algo.name}, n_train={cfg.n_train}, n_test={cfg.n_test})")
    t0 = time.perf_counter()
    from toil.solver_chatter import captured_solver_chatter

    try:
        with captured_solver_chatter():  # CasADi's warning lines into the run's log, not the terminal
            rollouts, metrics, _ = run_algorithm(ctx)
    except (ResumeError, ConfigError) as exc:  # as train.py: an algorithm's own keys, checked before its first call
        fail(str(exc))
    finally:
        ctx.ledger.close()
    wall = time.perf_counter() - t0
    metrics = {"name": name, "algo": cfg.algo.name, "domain": ctx.domain.name, "setting": cfg.setting.name,
               "learner": metrics.pop("learner", ctx.spec.name), "n_train": cfg.n_train,
               "test_seed": cfg.test_seed, "disturbance_level": float(OmegaConf.select(cfg, "domain.disturbance.level",
                                                                                      default=0.0) or 0.0),
               **metrics, **rollout_metrics(rollouts),
               "oracle_build_time_s": oracle_build_times(ctx.ledger.oracle)["oracle_build_time_s"]}
    metrics.setdefault("policy_path", cfg.algo.name)
    evaluation_wall = wall - metrics["training_time_s"]
    metrics["simulation_time_s"] = max(evaluation_wall / len(rollouts) - metrics["generation_time_s"], 0.0)
    # an answer reused from an earlier row (same question) is still this row's oracle call: its
    # solve time is charged as if it were solved again
    charge_reused_calls(metrics, ctx.ledger)
    calls = metrics["oracle_calls"] + metrics.get("online_oracle_calls", 0)
    solve_time = ctx.ledger.solve_time_s + ctx.ledger.reused_time_s
    metrics["oracle_time_per_call_s"] = solve_time / calls if calls else None
    metrics["total_oracle_calls"] = calls
    metrics["instance_success"] = [int(r.success) for r in rollouts]
    save_rollouts(sub / "rollouts.npz", ctx.domain, rollouts, cfg.setting.name)
    save_json(sub / "metrics.json", metrics)
    return metrics


def _row_config(cfg) -> dict:
    """A row's config as it decides the row's results: resolved, without `resume`."""
    plain = OmegaConf.to_container(cfg, resolve=True)
    plain.pop("resume", None)
    return plain


def finished_row(cfg, sub: Path, name: str) -> dict | None:
    """On `resume=`: the row that already finished in `sub` (its metrics.json), kept as it is,
    if it was run with this same config; None if it has not finished (it is then run, its saved
    oracle calls replayed). A row finished with another config is a ConfigError."""
    import json

    if OmegaConf.select(cfg, "resume", default=None) is None:
        return None
    metrics, config = sub / "metrics.json", sub / "config.yaml"
    if not (metrics.is_file() and config.is_file()):
        return None
    if _row_config(OmegaConf.load(config)) != _row_config(cfg):
        raise ConfigError("resume", str(cfg.resume), f"row {name} in {sub} was run with another configuration; "
                                                      "resume continues a run with its own")
    try:
        return json.loads(metrics.read_text())
    except ValueError:  # cut by a kill while it was written (it is written atomically: not expected)
        return None


def add_paired_statistics(rows: list[dict], reference: str = "toil") -> list[dict]:
    """`success_ci` on every row; `p_vs_toil` (exact McNemar against the reference row on the same
    instances) on every other row, None where there is no reference row."""
    ref = next((r for r in rows if r["name"] == reference), None)
    for r in rows:
        outcome = np.asarray(r["instance_success"], bool)
        r["success_ci"] = list(wilson_interval(int(outcome.sum()), len(outcome)))
        if r is ref:
            continue
        if ref is None:
            r["p_vs_toil"] = None
            continue
        if len(ref["instance_success"]) != len(outcome) or r["test_seed"] != ref["test_seed"]:
            raise ValueError(f"{r['name']} and {reference} were not run on the same instances")
        r["p_vs_toil"] = mcnemar_exact(outcome, np.asarray(ref["instance_success"], bool))
    return rows


def wilson_yerr(rates, ci):
    """Matplotlib's `yerr` (2 x n: below, above) for success rates and their Wilson intervals."""
    rates, ci = np.asarray(rates, float), np.asarray(ci, float).reshape(-1, 2)
    return np.maximum([rates - ci[:, 0], ci[:, 1] - rates], 0)


def speedup(row: dict, online: dict | None, stat: str) -> str:
    """Generation time of the online oracle over this row's (`stat`: mean or median), as text."""
    key = "generation_time_s" if stat == "mean" else "generation_time_median_s"
    if online is None or row is online or not row.get(key):
        return "-"
    return f"{online[key] / row[key]:.0f}x"


def results_table(rows: list[dict]) -> list[str]:
    """Markdown rows: success with interval, paired p, calls, generation mean/median, speed-ups."""
    online = next((r for r in rows if r["algo"] == "trajopt"), None)
    lines = ["| algorithm | success [Wilson 95%] | McNemar p vs TOIL | oracle calls | generation / trajectory, "
             "mean | median | speed-up vs online oracle (mean / median) | training |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        calls = (f"{r.get('online_oracle_calls', 0)} online" if r["algo"] == "trajopt" else str(r["oracle_calls"]))
        if r.get("oracle_answers_used") is not None and r["oracle_answers_used"] != r["oracle_calls"]:
            calls += f" ({r['oracle_answers_used']} usable plans)"  # a table cannot use a mid-rollout plan
        lines.append(f"| {r['name']}{'/' + r['learner'] if r.get('learner') else ''} | "
                     f"{format_rate(r['n_success'], r['n_test'])} | {format_p(r.get('p_vs_toil'))} | {calls} | "
                     f"{1e3 * r['generation_time_s']:.3f} ms | {1e3 * r['generation_time_median_s']:.3f} ms | "
                     f"{speedup(r, online, 'mean')} / {speedup(r, online, 'median')} | "
                     f"{r['training_time_s']:.1f} s |")
    return lines


# -- shared by the comparison scripts (benchmark, budget, ablation, robustness, scaling) ---------
def comparison_main(main: Callable[[], None], default_run_dir: str, algo_overrides: list[str],
                    command_args: list[str], take_options: Callable[[list[str]], list[str]] | None = None) -> None:
    """A comparison script's `__main__`: its own options taken out first (`take_options(argv)` ->
    the other arguments; a ConfigError is one line and exit 2), the `algo.*` overrides split off
    into `algo_overrides`, the recorded command's arguments into `command_args`, the config
    composed once (a typo is one line and exit 2), the run directory claimed (one writer; a
    directory holding another run is refused unless `resume=`), then `main()` (a `hydra.main`)
    inside `stop_cleanly()`: Ctrl-C / SIGTERM stop at the next oracle call, one line, exit 130 / 143."""
    import sys

    from toil.cli import check_overrides, claim_run_dir
    from toil.errors import fail
    from toil.interrupt import stop_cleanly

    script = Path(sys.argv[0]).name
    argv, resume_dir, recorded = resumed_argv(sys.argv[1:], script)
    rest = argv
    if take_options is not None:
        try:
            rest = take_options(argv)
        except ConfigError as exc:
            fail(str(exc))
    hydra_args, algos, _ = script_argv(rest, default_run_dir)
    algo_overrides.extend(algos)
    command_args.extend(a for a in recorded if not a.startswith("hydra.run.dir=${"))
    sys.argv[1:] = hydra_args
    from toil.interrupt import resume_command
    from toil.io_faults import exit_on_io_fault

    with stop_cleanly() as stop:
        run_dir = check_overrides(sys.argv[1:])
        sys.argv[1:] = claim_run_dir(sys.argv[1:], run_dir)
        hint = resume_command(f"scripts/{script}", run_dir) if run_dir else None
        stop.resume_hint = hint
        if run_dir and resume_dir is None:  # what `resume=DIR` replays
            from toil.oracle_store import atomic_write_bytes

            with exit_on_io_fault(run_dir):
                atomic_write_bytes(Path(run_dir) / COMMAND_FILE, (json.dumps(argv, indent=1) + "\n").encode())
        os.environ["HYDRA_FULL_ERROR"] = "1"  # an I/O fault reaches the handler below, not Hydra's traceback
        with exit_on_io_fault(run_dir, hint):
            main()


COMMAND_FILE = "command.json"  # a comparison run's own arguments, replayed by resume=DIR


def resumed_argv(argv: list[str], script: str) -> tuple[list[str], Path | None, list[str]]:
    """`resume=DIR` -> (that run's saved arguments with resume=DIR and its directory, DIR, the
    saved arguments: the command the results record); anything else (argv, None, argv). As train.py: resume takes no other arguments, and the saved
    ones are someone else's input (no Hydra keys; targets checked once composed)."""
    import json

    from toil.errors import fail
    from toil.run_config import check_replayed_overrides

    resume = [a for a in argv if a.startswith("resume=") and a != "resume=null"]
    if not resume:
        return argv, None, argv
    run_dir = Path(resume[-1].split("=", 1)[1])
    if len(argv) != 1:
        fail(f"invalid arguments {[a for a in argv if not a.startswith('resume=')]}: resume={run_dir} continues "
             "that run with its own arguments and takes no other arguments")
    saved = run_dir / COMMAND_FILE
    if not saved.is_file():
        fail(f"invalid resume={str(run_dir)!r}: no {COMMAND_FILE} there (not a run directory of scripts/{script})")
    try:
        args = check_replayed_overrides(json.loads(saved.read_text()), saved)
    except ConfigError as exc:
        fail(str(exc))
    except ValueError as exc:
        fail(f"invalid resume={str(run_dir)!r}: {saved} is not a list of arguments ({exc})")
    replayed = [a for a in args if not a.startswith(("hydra.run.dir=", "resume="))]
    return [*replayed, f"hydra.run.dir={run_dir}", f"resume={run_dir}"], run_dir, args


def refuse_algo_choice(overrides: list[str], why: str) -> None:
    """`algo=NAME` given to a script that runs its own algorithms: one line naming what to use, exit 2."""
    from toil.errors import fail

    if any(o.startswith("algo=") for o in overrides):
        fail(f"invalid algo=...: {why}")


def recorded_command(script: str, args: list[str]) -> str:
    """The command line a results file records, quoted so it can be pasted into a shell."""
    import shlex

    return f"python scripts/{script} " + " ".join(shlex.quote(a) for a in args)


def script_argv(argv: list[str], default_run_dir: str) -> tuple[list[str], list[str], list[str]]:
    """What a comparison script does with its command line before `hydra.main`: checks the group
    choices, takes the `algo.KEY=VALUE` overrides out (the top-level compose would reject a key
    the default algorithm lacks; `compose_variant` gives each to the algorithms that have it) and
    adds `hydra.run.dir=default_run_dir` unless one is given. Returns (the arguments for Hydra,
    the algo overrides, the arguments of the recorded command)."""
    from toil.cli import check_group_choices

    check_group_choices(argv)
    algo_overrides = [a for a in argv if a.startswith("algo.")]
    command_args = [a for a in argv if not a.startswith("hydra.run.dir=${")]
    hydra_args = [a for a in argv if not a.startswith("algo.")]
    if not any(a.startswith("hydra.run.dir=") for a in hydra_args):
        hydra_args.append(f"hydra.run.dir={default_run_dir}")
    return hydra_args, algo_overrides, command_args


def script_options(argv: list[str], prefix: str, defaults: dict) -> tuple[dict, list[str]]:
    """A script's own `PREFIX.KEY=VALUE` arguments (YAML values), taken out of argv before Hydra
    composes (the config has no such group): (the options, the defaults filled in; the other
    arguments). An unknown key or a value that is not YAML: ConfigError naming the valid keys."""
    import yaml

    options, rest = dict(defaults), []
    for arg in argv:
        if not arg.startswith(prefix + "."):
            rest.append(arg)
            continue
        key, _, text = arg[len(prefix) + 1:].partition("=")
        if key not in defaults:
            raise ConfigError(f"{prefix}.{key}", text, f"unknown key; valid keys are {', '.join(defaults)}")
        try:
            options[key] = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError(f"{prefix}.{key}", text, "expected a YAML value") from None
    return options, rest


def progress_line(done: int, total: int, row: dict, started: float, label: str | None = None) -> str:
    """One plain line per finished row: count/total, the row, its success and interval, calls, elapsed."""
    lo, hi = wilson_interval(row["n_success"], row["n_test"])
    return (f"[{done}/{total}] {label or row['name']}: success {row['n_success']}/{row['n_test']} "
            f"[{lo:.2f}, {hi:.2f}], oracle calls {row['oracle_calls']}, training {row['training_time_s']:.1f} s, "
            f"elapsed {time.perf_counter() - started:.0f} s")
