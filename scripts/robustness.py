#!/usr/bin/env python
"""Success against run-time disturbance level: TOIL, the look-up table, online trajopt open loop
and online trajopt replanning every k steps (model predictive), on the same instances and the
same disturbance realisations (docs/robustness.md).

    python scripts/robustness.py [domain=manip learner=rf] [instances=final]
        [robustness.levels=[0,0.5,1,2]] [robustness.methods=[toil,nearest,trajopt,mpc]]
        (also nearest_registered: the table's plan in the frame of the episode's start, for a
        domain that registers starts) [robustness.n_online=N] [robustness.n_mpc=M] [robustness.online_levels=[...]]
        [robustness.replan_every=K] [overrides]

TOIL is trained once in RUN_DIR/toil with the command's configuration: `domain.disturbance.level=L`
(L > 0) is the switch that turns on what the domain declares for disturbances (conf/tuned/: plans
scored under noise draws, start ratings, recovery plans); training tasks meet disturbances only
with `train_disturbance_level`. The table is given the answers TOIL had: every plan its oracle
solved from the undisturbed start. Every
level then evaluates both on all `n_test` test instances, each carrying its realisation from its
own stream [test_seed, 8, instance] (toil/rollout.py), drawn once per level from level-free
standard normals, so the levels share their random numbers. Online trajopt (`trajopt`: one solve
from the episode's own start, executed open loop) and MPC (`mpc`: a solve from the current state
every `replan_every` steps, with the remaining knot budget where the oracle has one; each solve's
wall time is the row's generation time) run on the first `n_online` (MPC: `n_mpc`, null: as
trajopt) instances (null: all of them), at `online_levels` (null: every level), every solve made again at every level (an online solve is timed as generation, so it is
never answered from another run: toil/oracle_store.py).

Writes RUN_DIR/robustness.json (one row per level and method: domain, setting, test_seed, level,
method, n_test, n_success, success_rate, success_ci (Wilson 95%), p_vs_toil (exact McNemar
against TOIL on the same instances; `toil_on_same_instances` where a row ran fewer),
instance_success, generation times (an online row's: every solve of the episode), online solves,
the disturbance magnitudes at level 1, the command), robustness.md (the table, the command on top),
robustness.png, and per level and method a sub-directory with rollouts.npz and config.yaml that
scripts/check_rollouts.py re-checks.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hydra  # noqa: E402
import numpy as np  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from toil.benchmarking import comparison_main, recorded_command, refuse_algo_choice  # noqa: E402
from toil.cli import CONF_DIR, fail  # noqa: E402
from toil.errors import ConfigError  # noqa: E402

METHODS = ("toil", "nearest", "nearest_registered", "trajopt", "mpc")
DEFAULTS = {"levels": [0.0, 0.5, 1.0, 2.0], "methods": ["toil", "nearest", "trajopt", "mpc"], "n_online": None, "n_mpc": None,
            "online_levels": None, "replan_every": 5}
OPTIONS: dict = {}  # robustness.* from the command line, checked before Hydra runs
DEFAULT_RUN_DIR = "benchmarks/robustness-${domain._target_}-${setting.name}/${now:%Y-%m-%d_%H-%M-%S}"
ALGO_OVERRIDES: list[str] = []
COMMAND_ARGS: list[str] = []


def parse_options(argv: list[str]) -> tuple[dict, list[str]]:
    """`robustness.KEY=VALUE` arguments (YAML values), checked: (options, the other arguments)."""
    from toil.benchmarking import script_options

    options, rest = script_options(argv, "robustness", DEFAULTS)
    check_options(options)
    return options, rest


def check_options(o: dict):
    levels = o["levels"]
    if (not isinstance(levels, list) or not levels
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 100 for v in levels)):
        raise ConfigError("robustness.levels", levels, "expected a non-empty list of numbers in [0, 100]")
    o["levels"] = sorted({float(v) for v in levels})
    methods = o["methods"]
    if not isinstance(methods, list) or not methods or any(m not in METHODS for m in methods):
        raise ConfigError("robustness.methods", methods, f"expected a non-empty list of {', '.join(METHODS)}")
    if "toil" not in methods:
        raise ConfigError("robustness.methods", methods, "must include toil (every row's paired test is against it)")
    online = o["online_levels"]
    if online is not None:
        if not isinstance(online, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                   and float(v) in o["levels"] for v in online):
            raise ConfigError("robustness.online_levels", online, f"expected null (every level) or a list of "
                                                                  f"robustness.levels {o['levels']}")
        o["online_levels"] = sorted({float(v) for v in online})
    for key, null in (("n_online", "every test instance"), ("n_mpc", "robustness.n_online"), ("replan_every", None)):
        v = o[key]
        if v is None and null:
            continue
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"robustness.{key}", v, "expected an integer >= 1" + (f", or null ({null})" if null else ""))


# -- the policies ----------------------------------------------------------------------------
class ModelPredictive:
    """Online trajopt replanning every `every` steps from the current state (the oracle's remaining
    knot budget where it has one, at least `min_intervals`); between solves it executes the
    current plan open loop, and a failed replan keeps the plan it has. Its solves are timed with
    the policy (the rollout's control time)."""

    def __init__(self, ledger, task, index: int, every: int, n_intervals, min_intervals: int = 3):
        self.ledger, self.task, self.index, self.every = ledger, task, index, every
        self.n_intervals, self.min_intervals = n_intervals, min_intervals
        self.plan, self.k, self.solves, self.failures = None, 0, 0, 0

    def __call__(self, state, condition, step):
        exhausted = self.plan is None or self.k >= len(self.plan.durations)
        if step % self.every == 0 or exhausted:
            n_knots = None
            if self.n_intervals is not None and step > 0:  # the first solve asks what trajopt asks
                n_knots = max(self.n_intervals - step, self.min_intervals) + 1
            plan = self.ledger.solve(state, self.task, "mpc", n_knots=n_knots, local=True,
                                     task_index=self.index, step=step)
            self.solves += 1
            if plan:
                self.plan, self.k = plan, 0
            else:
                self.failures += 1
        if self.plan is None or self.k >= len(self.plan.durations):
            return None, None, None
        u, dt = self.plan.controls[self.k], float(self.plan.durations[self.k])
        self.k += 1
        return u, dt, None


def run_rows(cfg: DictConfig, run_dir: Path, options: dict, command: str) -> list[dict]:
    from toil.algorithms.nearest import NearestPlanPolicy
    from toil.algorithms.supervised import given_answers
    from toil.algorithms.trajopt import run_trajopt
    from toil.benchmarking import Variant, compose_variant, run_variant
    from toil.cli import build_domain, make_tasks, prepare
    from toil.domain import KnotBudget, RunTimeDisturbances, StartRegistration
    from toil.evaluation import save_json, save_rollouts
    from toil.generator import TrajectoryGenerator
    from toil.progress import Progress, emit
    from toil.rollout import disturb_tasks, generator_policy, in_start_frame, rollout

    overrides = [o for o in HydraConfig.get().overrides.task if not o.startswith("domain.disturbance.level=")]
    methods, H = options["methods"], int(cfg.max_steps)

    # train once, with the command's own configuration: its domain.disturbance.level is the switch
    # (conf/tuned/) that turns on what the domain declares for disturbances; TOIL's own test
    # rollouts in RUN_DIR/toil meet that level
    toil_cfg = compose_variant(Variant("toil", "toil"), list(HydraConfig.get().overrides.task), ALGO_OVERRIDES)
    if not toil_cfg.save_generator:
        fail("invalid save_generator=false: robustness.py evaluates the saved generator at every level")
    try:
        base = build_domain(toil_cfg)
    except ConfigError as exc:
        fail(str(exc))
    if not isinstance(base, RunTimeDisturbances):
        fail(f"invalid domain={base.name}: it has no run-time disturbances (domain.disturbance); "
             "valid: airplane, manip")
    base = base.at_disturbance_level(0.0)  # the levels below are set on it
    if "nearest_registered" in methods and not isinstance(base, StartRegistration):
        fail(f"invalid robustness.methods={methods}: nearest_registered needs a domain that registers starts "
             "(StartRegistration); valid here: toil, nearest, trajopt, mpc")
    toil_metrics = run_variant(toil_cfg, run_dir / "toil", "toil")
    print(f"toil trained (train_disturbance_level={toil_cfg.get('train_disturbance_level', 0.0)}): "
          f"{toil_metrics['n_success']}/{toil_metrics['n_test']} at level {toil_cfg.domain.disturbance.level:g}, "
          f"{toil_metrics['oracle_calls']} oracle calls, {toil_metrics['training_time_s']:.0f} s", flush=True)
    generator = TrajectoryGenerator.load(run_dir / "toil" / "generator.npz", base)
    library = None
    if "nearest" in methods or "nearest_registered" in methods:
        # the table is given the answers TOIL had: every plan its oracle solved from the start (it
        # never looks at the state, so a mid-rollout plan is of no use to it)
        nearest_cfg = compose_variant(Variant("nearest", "nearest", (f"algo.answers_from={run_dir / 'toil'}",)),
                                      [*overrides, "domain.disturbance.level=0.0"], ALGO_OVERRIDES)
        ctx = prepare(nearest_cfg, run_dir / "nearest")
        try:
            trajectories, calls, _ = given_answers(ctx, whole_plans=True)
            library = NearestPlanPolicy(trajectories)
        finally:
            ctx.ledger.close()
        table_answers = {"oracle_calls": calls, "oracle_answers_used": len(trajectories)}
    test_tasks = make_tasks(base, toil_cfg)[2]  # undisturbed: level 0
    n_online = len(test_tasks) if options["n_online"] is None else min(options["n_online"], len(test_tasks))
    n_mpc = n_online if options["n_mpc"] is None else min(options["n_mpc"], len(test_tasks))
    online_levels = options["levels"] if options["online_levels"] is None else options["online_levels"]

    rows = []
    for level in options["levels"]:
        domain = base.at_disturbance_level(level)
        tasks = disturb_tasks(domain, test_tasks, cfg.test_seed, H)
        level_cfg = compose_variant(Variant("toil", "toil"), [*overrides, f"domain.disturbance.level={level!r}"],
                                    ALGO_OVERRIDES)
        disturbance = {k: v for k, v in OmegaConf.to_container(level_cfg.domain, resolve=True)["disturbance"].items()
                       if k != "level"}  # the magnitudes at level 1

        def record(method, runs, extra, sub_cfg=level_cfg):
            sub = run_dir / f"level{level:g}" / method
            sub.mkdir(parents=True, exist_ok=True)
            (sub / "config.yaml").write_text(OmegaConf.to_yaml(sub_cfg))
            save_rollouts(sub / "rollouts.npz", domain, runs, cfg.setting.name)
            times = np.array([r.control_time_s for r in runs])
            row = {"domain": domain.name, "setting": cfg.setting.name, "test_seed": int(cfg.test_seed),
                   "level": level, "method": method, "n_test": len(runs),
                   "n_success": int(sum(r.success for r in runs)), "instance_success": [int(r.success) for r in runs],
                   "generation_time_s": float(times.mean()), "generation_time_median_s": float(np.median(times)),
                   "outcomes": {o: int(sum(r.outcome == o for r in runs)) for o in sorted({r.outcome for r in runs})},
                   "disturbance": disturbance, "n_train": int(cfg.n_train), "learner": cfg.learner.name,
                   "train_disturbance_level": float(toil_cfg.get("train_disturbance_level", 0.0) or 0.0)
                   if method == "toil" else 0.0,
                   "run_dir": str(sub), **extra, "command": command}
            rows.append(row)
            print(f"  level {level:g} {method:<8} {row['n_success']}/{row['n_test']}  "
                  f"generation {1e3 * row['generation_time_s']:.2f} ms", flush=True)

        emit(f"level {level:g}: {len(tasks)} instances")
        policy = generator_policy(generator)
        runs = [rollout(domain, policy, t, H) for t in Progress(f"toil, level {level:g}", total=len(tasks)).iterate(tasks)]
        record("toil", runs, {"policy_path": generator.policy_path})
        # the table: its nearest plan open loop; nearest_registered: the same plan in the frame of
        # the episode's start (StartRegistration), what registration alone buys without TOIL
        for method in ("nearest", "nearest_registered"):
            if method not in methods:
                continue
            runs = [rollout(domain, in_start_frame(domain, library.policy()) if method == "nearest_registered"
                            else library.policy(), t, H) for t in tasks]
            record(method, runs, {"policy_path": "lookup_table", **table_answers})
        for method in ("trajopt", "mpc"):
            if method not in methods or level not in online_levels:
                continue
            sub_cfg = compose_variant(Variant("trajopt", "trajopt"), [*overrides, f"domain.disturbance.level={level!r}"],
                                      ALGO_OVERRIDES)
            sub = run_dir / f"level{level:g}" / method
            ctx = prepare(sub_cfg, sub)
            try:
                chosen = tasks[:n_online if method == "trajopt" else n_mpc]
                if method == "trajopt":
                    runs = run_trajopt(domain, ctx.ledger, chosen, H)
                    extra = {"online_solves": len(chosen)}
                else:
                    oracle = ctx.ledger.oracle
                    n_intervals = oracle.n_knots - 1 if isinstance(oracle, KnotBudget) else None
                    runs, solves, failed = [], 0, 0
                    for i, t in enumerate(Progress(f"mpc, level {level:g}", total=len(chosen)).iterate(chosen)):
                        mpc = ModelPredictive(ctx.ledger, t, i, options["replan_every"], n_intervals)
                        runs.append(rollout(domain, mpc, t, H))
                        solves, failed = solves + mpc.solves, failed + mpc.failures
                    extra = {"online_solves": solves, "online_solve_failures": failed,
                             "replan_every": options["replan_every"]}
                extra.update(solve_time_s=ctx.ledger.solve_time_s, policy_path="online_oracle")
            finally:
                ctx.ledger.close()
            record(method, runs, extra, sub_cfg)
    add_statistics(rows)
    save_json(run_dir / "robustness.json", rows)
    return rows


def add_statistics(rows: list[dict]):
    """Wilson intervals; exact McNemar against TOIL at the same level on the same instances (the
    first n of TOIL's where a row ran fewer)."""
    from toil.stats import mcnemar_exact, wilson_interval

    for r in rows:
        r["success_rate"] = r["n_success"] / r["n_test"]
        r["success_ci"] = list(wilson_interval(r["n_success"], r["n_test"]))
        ref = next(x for x in rows if x["level"] == r["level"] and x["method"] == "toil")
        if r is ref:
            r["p_vs_toil"] = None
            continue
        mine = np.asarray(r["instance_success"], bool)
        r["p_vs_toil"] = mcnemar_exact(mine, np.asarray(ref["instance_success"][:len(mine)], bool))
        if len(mine) < ref["n_test"]:
            r["toil_on_same_instances"] = int(np.sum(ref["instance_success"][:len(mine)]))


def markdown(rows: list[dict], command: str) -> str:
    from toil.stats import format_p, format_rate

    first = rows[0]
    lines = [f"`{command}`", "",
             f"{first['domain']} ({first['setting']}), test_seed={first['test_seed']}: success against the run-time "
             f"disturbance level (docs/robustness.md; magnitudes at level 1: {first['disturbance']}). Every method "
             "meets the same instances with the same realisation at a level; TOIL and the table are trained once, "
             "undisturbed. Success with its Wilson 95% interval; McNemar: exact two-sided test against TOIL on the "
             "same instances (for a row on fewer instances: TOIL's first n, its count in brackets). Generation: per "
             "trajectory (online rows: every solve of the episode).", "",
             "| level | method | success [Wilson 95%] | McNemar p vs TOIL | online solves | generation / trajectory |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        same = f" (TOIL {r['toil_on_same_instances']}/{r['n_test']})" if "toil_on_same_instances" in r else ""
        solves = r.get("online_solves", "-")
        if r["method"] == "mpc":
            solves = f"{solves} (every {r['replan_every']} steps)"
        lines.append(f"| {r['level']:g} | {r['method']} | {format_rate(r['n_success'], r['n_test'])} | "
                     f"{format_p(r['p_vs_toil'])}{same} | {solves} | {1e3 * r['generation_time_s']:.2f} ms |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from toil.benchmarking import wilson_yerr

    fig, ax = plt.subplots(figsize=(6, 3.8))
    colors = {"toil": "#1f77b4", "nearest": "#999999", "nearest_registered": "#2ca02c", "trajopt": "#444444",
              "mpc": "#d62728"}
    for method in [m for m in METHODS if any(r["method"] == m for r in rows)]:
        mine = [r for r in rows if r["method"] == method]
        x = np.array([r["level"] for r in mine])
        y = np.array([r["success_rate"] for r in mine])
        ci = np.array([r["success_ci"] for r in mine])
        label = f"{method} (n={mine[0]['n_test']})"
        ax.errorbar(x, y, yerr=wilson_yerr(y, ci), marker="o", capsize=3,
                    label=label, color=colors[method])
    ax.set_xlabel("disturbance level")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.05)
    ax.legend(fontsize=8)
    ax.set_title(f"{rows[0]['domain']} ({rows[0]['setting']}), test_seed={rows[0]['test_seed']}, Wilson 95%", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig):
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    overrides = list(HydraConfig.get().overrides.task)
    refuse_algo_choice(overrides, "robustness.py runs its methods itself; choose them with robustness.methods=[...]")
    command = recorded_command("robustness.py", COMMAND_ARGS)
    print(f"robustness -> {run_dir}", flush=True)
    rows = run_rows(cfg, run_dir, OPTIONS, command)
    text = markdown(rows, command)
    (run_dir / "robustness.md").write_text(text)
    plot(rows, run_dir / "robustness.png")
    print(text)


def take_options(argv: list[str]) -> list[str]:
    """The robustness.* arguments into OPTIONS (checked); the others back."""
    options, rest = parse_options(argv)
    OPTIONS.update(options)
    return rest


if __name__ == "__main__":
    comparison_main(main, DEFAULT_RUN_DIR, ALGO_OVERRIDES, COMMAND_ARGS, take_options)
