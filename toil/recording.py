"""Rerun recordings of a run (`log=rerun`): what TOIL decided, step by step.

Everything here runs after evaluation, from what the run already holds (the test rollouts,
the generator, the oracle ledger), so the timed per-step path is untouched: the MMD series
are recomputed from the stored states with the generator's own (deterministic) selection,
and checked against the choices the rollout made. With `log=none` this module is not even
imported; rerun itself is imported only inside the functions that write or read.

What the recording holds (entity paths; `NNN` is the test instance, zero-padded):
  timelines `step` (sequence) and `sim_time` (duration, s), per test rollout:
    rollouts/NNN/selected      index of the controller used at each step
    rollouts/NNN/covered       1 where it passed the MMD test, 0 where none covered (fallback)
    rollouts/NNN/mmd           MMD(x_t, D_k) against every controller k (K series)
    rollouts/NNN/threshold     max MMD(D_k), each controller's coverage threshold (K series)
    rollouts/NNN/selected_mmd  [MMD of the selected controller, its threshold]
    rollouts/NNN/state, control, duration
    world/rollouts/NNN/position  where the system is drawn at that step
  a domain drawn in a plane (`Draws2D`, toil/domain.py):
    static: rollouts/NNN/info (task, outcome), world/<name> (its `world_2d()`, e.g. obstacles,
    goal, start) and world/rollouts/NNN/{path (segments coloured by controller, paper Fig. 1c),
    states, anomalies (uncovered states, Fig. 1b), oracle (the oracle's path for that instance)}
  a domain that draws itself in 3D (`Draws3D`: `scene_3d`, `world_3d`) instead:
    world/<name>                 its static world (`world_3d()`)
    world/rollouts/NNN/<name>    its primitives (`scene_3d`) at the knot states on `step`, and
                                 along the re-simulated fine path (every physics step that
                                 makes `log.fps`) on `sim_time`
    world/rollouts/NNN/{path, states, anomalies, oracle}  as above, of the traced point
                                 (`domain.scene_3d_trace`), in 3D
    rollouts/NNN/replay          a warning when the replayed verdict differs from the stored one
  timeline `oracle_call`, training:
    training/oracle            one event per oracle call: why, from which state, what came back
    training/oracle_trajectories  successful calls so far
    world/training/x0          every state the oracle was called from so far
    world/training/trajectories/CCCC  the trajectory call CCCC returned
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toil.domain import Draws2D, Draws3D, NamedStates
from toil.errors import fail

log = logging.getLogger(__name__)

ANOMALY_RGB = (230, 0, 200)  # magenta, as in the paper's Fig. 1b
COVERED_RGB = (40, 90, 230)  # blue
ORACLE_RGB = (20, 30, 110)  # navy: the oracle's own trajectories (Fig. 1c)
# the viewer's background is dark: black and navy become white and a light navy there
START_VIEWER_RGB = (235, 235, 235)
ORACLE_VIEWER_RGB = (120, 140, 255)
REASON_RGB = {"initial": START_VIEWER_RGB, "uncovered": ANOMALY_RGB, "online": ORACLE_VIEWER_RGB}
INSTALL_HINT = 'log=rerun needs rerun-sdk: pip install -e ".[rerun]" (or pip install "rerun-sdk>=0.41,<0.42")'


def require_rerun():
    """Stop with one line saying how to install rerun-sdk when it is missing (before any oracle call).

    Only looks for it: importing rerun starts its runtime threads, which have no business
    running beside the timed rollouts; `record_run` imports it after evaluation."""
    import importlib.util

    if importlib.util.find_spec("rerun") is None:
        fail(INSTALL_HINT)


def _import_rerun():
    try:
        import rerun
    except ImportError:
        fail(INSTALL_HINT)
    return rerun


def rollout_entity(i: int) -> str:
    return f"rollouts/{i:03d}"


def controller_order(generator) -> np.ndarray:
    """Controller indices sorted by the condition they were trained for (first component), then index."""
    conditions = np.array([np.ravel(c.trajectory.condition)[:1] for c in generator.controllers]).reshape(-1)
    return np.lexsort((np.arange(len(conditions)), conditions))


def controller_colors(generator) -> np.ndarray:
    """(K, 3) uint8, one distinct colour per controller: viridis by rank of its training condition,
    so neighbouring speeds get neighbouring shades (and no colour is navy or magenta, used above)."""
    from matplotlib import colormaps

    K = len(generator) if generator is not None else 0
    if K == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    rank = np.empty(K)
    rank[controller_order(generator)] = np.arange(K)
    shade = 0.12 + 0.83 * (rank / max(K - 1, 1))
    return np.round(255 * colormaps["viridis"](shade)[:, :3]).astype(np.uint8)


# -- what the generator decided, recomputed after the fact -----------------------------------
@dataclass(frozen=True)
class StepDecisions:
    selected: np.ndarray  # (n,) controller index per real step
    covered: np.ndarray  # (n,) bool
    scores: np.ndarray  # (n, K) MMD against every controller
    thresholds: np.ndarray  # (K,) max MMD of each controller's own data


def replay_decisions(generator, rollout) -> StepDecisions:
    """Algorithm 2 re-run on the states the rollout visited; it must make the same choices. A
    stateful rule (sticky, progress, fallback, identify) is re-run step by step with a fresh
    `SelectionMemory`, as the rollout's policy ran it (`act`: the memory needs each step's control)."""
    n = rollout.n_steps
    if generator.rule.stateful:
        memory = generator.new_memory()
        picks = [generator.act(rollout.states[t], rollout.condition, with_scores=True, memory=memory)[2]
                 for t in range(n)]
    else:
        picks = [generator.select(generator.feature_row(rollout.states[t], rollout.condition), with_scores=True)
                 for t in range(n)]
    selected = np.array([p.index for p in picks], dtype=np.int64)
    covered = np.array([p.covered for p in picks], dtype=bool)
    mismatch = (selected != rollout.selected[:n]) | (covered != rollout.covered[:n])
    if mismatch.any():
        t = int(np.argmax(mismatch))
        raise RuntimeError(f"replayed selection differs from the rollout at step {t}: controller "
                           f"{selected[t]} covered={covered[t]} vs {rollout.selected[t]} covered="
                           f"{rollout.covered[t]}; the recording would not show what the rollout did")
    scores = np.array([p.scores for p in picks], dtype=float).reshape(n, len(generator))
    return StepDecisions(selected, covered, scores, np.asarray(generator.selector.thresholds, float))


# -- domain scenes: how a state is drawn -------------------------------------------------------
def state_names(domain) -> tuple[str, ...]:
    """The state's column names: the domain's own (`NamedStates`), else s0, s1, ..."""
    if isinstance(domain, NamedStates):
        return tuple(domain.state_names)
    return tuple(f"s{j}" for j in range(domain.state_dim))


class Scene2D:
    """A domain drawn in a plane (`Draws2D`): its static world, paths from its own fine path."""

    def __init__(self, domain):
        self.domain = domain
        self.state_names = state_names(domain)

    def points(self, states) -> np.ndarray:
        """(T, 2) where each state is drawn."""
        return np.asarray(self.domain.positions_2d(np.atleast_2d(states)), float)

    def segment_xy(self, state, control, duration, params) -> np.ndarray:
        """(m, 2) fine path of one held control, so a segment shows the curve actually travelled."""
        _, fine, _ = self.domain.judge_plan(state, np.reshape(control, (1, -1)), [duration], params)
        return self.points(fine)

    def plan_xy(self, x0, controls, durations, params) -> np.ndarray:
        _, fine, _ = self.domain.judge_plan(x0, controls, durations, params)
        return self.points(fine)

    def log_world(self, rec, rr):
        # data stays in the domain's coordinates; the flip only makes +y point up in the 2D view
        rec.log("world", rr.Transform3D(mat3x3=np.diag([1.0, -1.0, 1.0])), static=True)
        for name, prim in self.domain.world_2d().items():
            rec.log(f"world/{name}", _archetype(rr, prim).from_fields(**prim["fixed"]), static=True)

    def training_point(self, x0, params) -> np.ndarray:
        return self.points(x0)[0]

    def training_path(self, traj) -> np.ndarray:
        return self.plan_xy(traj.states[0], traj.controls, traj.durations, traj.params)


@dataclass(frozen=True)
class Replay:
    """A rollout's stored controls executed again in a fresh simulation (`domain.judge_plan`)."""

    verdict: str  # the replayed outcome ("timeout" where the judge ended nothing)
    same: bool  # same verdict, ending at the same step, as the stored rollout
    knot_gap: float  # max |replayed knot state - stored knot state| over the knots both have
    times: np.ndarray  # (m,) sim_time of each kept fine state, knot ends at the recorded sim_time
    states: np.ndarray  # (m, dx) every `every`-th state of the fine path (and its last)

    def text(self, stored: str) -> str:
        agree = "the same" if self.same else "DIFFERENT"
        return (f"replay (same controls, fresh simulation): verdict {self.verdict}, stored {stored}: {agree}; "
                f"knot states differ by at most {self.knot_gap:.3g}")


def _archetype(rr, prim):
    return getattr(rr, prim["type"])


class Scene3D:
    """A domain that draws itself in 3D from its own simulator (`Draws3D`, toil/domain.py).

    The domain provides `scene_3d(states (T, dx), params)` and `world_3d()`: dicts of named
    primitives {"type": a rerun archetype name, "frames": {field: (T, m, ...)}, "fixed": {field:
    value}}, and `scene_3d_trace`, the primitive whose first centre traces a rollout's path.
    The fine path comes from `judge_plan` (the domain's physics and judge), so recording a
    rollout also replays it: the same controls in a fresh simulation must give the same verdict.
    """

    def __init__(self, domain, fps: float = 25.0):
        self.domain = domain
        self.trace = domain.scene_3d_trace
        self.every = max(1, int(domain.n_substeps(1.0 / float(fps))))  # physics steps per frame
        self.state_names = state_names(domain)

    def log_world(self, rec, rr):
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for name, prim in self.domain.world_3d().items():
            rec.log(f"world/{name}", _archetype(rr, prim).from_fields(**prim["fixed"]), static=True)

    def traced(self, primitives) -> np.ndarray:
        """(T, 3) the traced point of each frame (the first instance's centre or position)."""
        frames = primitives[self.trace]["frames"]
        key = "centers" if "centers" in frames else "positions"
        return np.asarray(frames[key], float)[:, 0]

    def points(self, states, params) -> np.ndarray:
        return self.traced(self.domain.scene_3d(np.atleast_2d(states), params))

    def plan_xy(self, x0, controls, durations, params) -> np.ndarray:
        """The traced point along a plan's fine path (every `every`-th physics step), (m, 3)."""
        _, fine, _ = self.domain.judge_plan(x0, controls, durations, params)
        path = np.vstack([np.asarray(x0, float)[None], fine])
        return self.points(path[_subsample(len(path), self.every)], params)

    def training_point(self, x0, params) -> np.ndarray:
        return self.points(x0, params)[0]

    def training_path(self, traj) -> np.ndarray:
        return self.points(traj.states, traj.params)  # the knots: no simulation per oracle call

    def replay(self, rollout) -> Replay:
        d, n = self.domain, rollout.n_steps
        x0 = np.asarray(rollout.states[0], float)
        if n == 0:
            return Replay(rollout.outcome, True, 0.0, np.zeros(1), x0[None])
        durations = np.asarray(rollout.durations[:n], float)
        status, fine, knots = d.judge_plan(x0, rollout.controls[:n], durations, rollout.params)
        verdict = status or "timeout"
        both = min(len(knots), n + 1)
        gap = float(np.max(np.abs(knots[:both] - rollout.states[:both]))) if both else float("nan")
        same = verdict == rollout.outcome and len(knots) == n + 1
        path = np.vstack([x0[None], fine])
        # physics step i of knot k (S_k < i <= S_k + n_k) at t_k + (i - S_k) / n_k * dt_k: knot ends
        # land on the recorded sim_time (n_k = round(dt_k / timestep) differs from dt_k by < a step)
        n_sub = np.array([d.n_substeps(dt) for dt in durations])
        ends = np.cumsum(n_sub)
        if len(path) > ends[-1] + 1:  # not one row per physics step: show the knots only
            times, states = np.concatenate([[0.0], np.cumsum(durations)])[:len(knots)], knots
        else:
            i = np.arange(len(path))
            k = np.minimum(np.searchsorted(ends, i, side="left"), n - 1)
            start = ends[k] - n_sub[k]
            t_k = np.concatenate([[0.0], np.cumsum(durations)])[k]
            times = t_k + (i - start) / n_sub[k] * durations[k]
            keep = _subsample(len(path), self.every)
            times, states = times[keep], path[keep]
        return Replay(verdict, same, gap, times, states)


def _subsample(length: int, every: int) -> np.ndarray:
    """Every `every`-th index of `length` rows, and the last."""
    keep = np.arange(0, length, every)
    return keep if keep[-1] == length - 1 else np.append(keep, length - 1)


def scene_for(domain, fps: float = 25.0):
    """The drawable scene of a domain, or None (then only the scalar series are recorded)."""
    if isinstance(domain, Draws3D):
        return Scene3D(domain, fps)
    if isinstance(domain, Draws2D):
        return Scene2D(domain)
    log.info("recording: %s offers neither Draws2D nor Draws3D (toil/domain.py), so only the scalar "
             "series are recorded, no scene", domain.name)
    return None


def rollout_segments(scene, rollout) -> list[np.ndarray]:
    """One (m, 2) polyline per real step, from state t under control t."""
    return [scene.segment_xy(rollout.states[t], rollout.controls[t], rollout.durations[t], rollout.params)
            for t in range(rollout.n_steps)]


# -- the oracle's path for a test instance -----------------------------------------------------
def oracle_references(log_cfg, scene, rollouts, generator) -> list[tuple[str, np.ndarray] | None]:
    """Per test instance (label, xy): a trajopt run's plan for the same task when `log.oracle_run`
    names one, else the generator's training trajectory from x0 with the nearest condition."""
    if scene is None:
        return [None] * len(rollouts)
    oracle_run = log_cfg.get("oracle_run") if log_cfg is not None else None
    if oracle_run:
        return _trajopt_run_paths(Path(oracle_run), scene, rollouts)
    if generator is None:
        return [None] * len(rollouts)
    initial = [c.trajectory for c in generator.controllers if c.origin.get("reason", "initial") == "initial"]
    initial = initial or [c.trajectory for c in generator.controllers]
    refs = []
    for r in rollouts:
        gaps = [np.linalg.norm(t.condition - r.condition) for t in initial]
        t = initial[int(np.argmin(gaps))]
        label = f"oracle: nearest training trajectory (condition {np.round(t.condition, 2).tolist()})"
        refs.append((label, scene.plan_xy(t.states[0], t.controls, t.durations, t.params)))
    return refs


def _trajopt_run_paths(run_dir: Path, scene, rollouts):
    path = run_dir / "rollouts.npz"
    if not path.is_file():
        raise FileNotFoundError(f"log.oracle_run={run_dir}: no rollouts.npz there")
    with np.load(path, allow_pickle=False) as z:
        params, states, controls, durations, n_steps = (z["params"], z["states"], z["controls"],
                                                        z["durations"], z["n_steps"])
    refs = []
    for r in rollouts:
        same = np.flatnonzero(np.all(np.isclose(params, r.params), axis=1))
        if not len(same) or n_steps[same[0]] == 0:
            refs.append(None)
            continue
        j, n = int(same[0]), int(n_steps[same[0]])
        refs.append(("oracle: online trajopt plan for this task",
                     scene.plan_xy(states[j, 0], controls[j, :n], durations[j, :n], r.params)))
    return refs


# -- writing -----------------------------------------------------------------------------------
def _step_times(rollout):
    """Sequence and cumulative simulated time for the n+1 states of a rollout."""
    n = rollout.n_steps
    return np.arange(n + 1), np.concatenate([[0.0], np.cumsum(rollout.durations[:n])])


def _send_series(rec, rr, entity, steps, sim_time, values):
    rec.send_columns(entity, indexes=[rr.TimeColumn("step", sequence=steps),
                                      rr.TimeColumn("sim_time", duration=sim_time)],
                     columns=rr.Scalars.columns(scalars=np.asarray(values, float).reshape(len(steps), -1)))


def _name_series(rec, rr, entity, names, colors=None, width=None):
    rec.log(entity, rr.SeriesLines(names=list(names), colors=colors, widths=width), static=True)


def log_rollout(rec, rr, i, rollout, decisions, scene, colors, reference, replay=None):
    """One test rollout: per-step series on `step`/`sim_time`, and its static 2D picture (or,
    for a 3D scene, its animated 3D scene and what replaying it gave)."""
    base = rollout_entity(i)
    n = rollout.n_steps
    steps, sim_time = _step_times(rollout)
    info = (f"test instance {i}: params {np.round(rollout.params, 3).tolist()}, condition "
            f"{np.round(rollout.condition, 3).tolist()}, outcome {rollout.outcome}, {n} steps, "
            f"control time {1e3 * rollout.control_time_s:.2f} ms")
    if replay is not None:
        info += "\n" + replay.text(rollout.outcome)
        if not replay.same:
            log.warning("rerun: test instance %d: %s", i, replay.text(rollout.outcome))
            rec.set_time("step", sequence=n)  # where the stored episode ended
            rec.set_time("sim_time", duration=float(sim_time[n]))
            rec.log(f"{base}/replay", rr.TextLog(replay.text(rollout.outcome), level="WARN"))
            rec.reset_time()
    rec.log(f"{base}/info", rr.TextDocument(info), static=True)
    names = scene.state_names if scene else [f"s{j}" for j in range(rollout.states.shape[1])]
    _name_series(rec, rr, f"{base}/state", names)
    _send_series(rec, rr, f"{base}/state", steps, sim_time, rollout.states[:n + 1])
    if n == 0:
        return
    _send_series(rec, rr, f"{base}/control", steps[:n], sim_time[:n], rollout.controls[:n])
    _send_series(rec, rr, f"{base}/duration", steps[:n], sim_time[:n], rollout.durations[:n])
    if decisions is not None:
        _log_decisions(rec, rr, base, decisions, steps[:n], sim_time[:n], colors)
    if isinstance(scene, Scene3D):
        _log_rollout_3d(rec, rr, i, rollout, decisions, scene, colors, reference, replay)
    elif scene is not None:
        _log_rollout_picture(rec, rr, i, rollout, decisions, scene, colors, reference)


def _log_decisions(rec, rr, base, d: StepDecisions, steps, sim_time, colors):
    K = len(d.thresholds)
    names = [f"controller {k}" for k in range(K)]
    _send_series(rec, rr, f"{base}/selected", steps, sim_time, d.selected)
    _send_series(rec, rr, f"{base}/covered", steps, sim_time, d.covered.astype(float))
    _name_series(rec, rr, f"{base}/mmd", names, colors)
    _send_series(rec, rr, f"{base}/mmd", steps, sim_time, d.scores)
    _name_series(rec, rr, f"{base}/threshold", [f"threshold {k}" for k in range(K)], colors, width=0.5)
    _send_series(rec, rr, f"{base}/threshold", steps, sim_time, np.broadcast_to(d.thresholds, d.scores.shape))
    picked = d.scores[np.arange(len(steps)), d.selected]
    _name_series(rec, rr, f"{base}/selected_mmd", ["MMD of the selected controller", "its threshold"])
    _send_series(rec, rr, f"{base}/selected_mmd", steps, sim_time,
                 np.column_stack([picked, d.thresholds[d.selected]]))


def _log_rollout_picture(rec, rr, i, rollout, decisions, scene, colors, reference):
    world = f"world/{rollout_entity(i)}"
    n = rollout.n_steps
    xy = scene.points(rollout.states[:n + 1])
    selected = decisions.selected if decisions is not None else np.full(n, -1)
    seg_colors = [tuple(colors[k]) if k >= 0 else ORACLE_VIEWER_RGB for k in selected]
    rec.log(f"{world}/path", rr.LineStrips2D(rollout_segments(scene, rollout), colors=seg_colors, radii=0.15,
                                             labels=[f"controller {k}" for k in selected], show_labels=False),
            static=True)
    rec.log(f"{world}/states", rr.Points2D(xy[:n], colors=seg_colors, radii=0.3), static=True)
    if decisions is not None and not decisions.covered.all():
        anomalous = ~decisions.covered
        rec.log(f"{world}/anomalies", rr.Points2D(xy[:n][anomalous], colors=[ANOMALY_RGB], radii=0.7,
                                                  labels="anomaly: no controller covers", show_labels=False),
                static=True)
    if reference is not None:
        label, ref_xy = reference
        rec.log(f"{world}/oracle", rr.LineStrips2D([ref_xy], colors=[ORACLE_VIEWER_RGB], radii=0.08, labels=[label],
                                                   show_labels=False), static=True)
    steps, sim_time = _step_times(rollout)
    rec.send_columns(f"{world}/position", indexes=[rr.TimeColumn("step", sequence=steps),
                                                   rr.TimeColumn("sim_time", duration=sim_time)],
                     columns=rr.Points2D.columns(positions=xy, radii=np.full(n + 1, 0.9),
                                                 colors=np.tile(START_VIEWER_RGB, (n + 1, 1))
                                                 ).partition(np.ones(n + 1, dtype=int)))


def _send_frames(rec, rr, entity, prim, index):
    """A primitive's per-frame fields as one column chunk on `index` (m instances per frame)."""
    frames = {k: np.asarray(v, float) for k, v in prim["frames"].items()}
    T, m = next(iter(frames.values())).shape[:2]
    flat = {k: (list(v.reshape(T * m, *v.shape[2:])) if v.ndim > 3 else v.reshape(T * m, *v.shape[2:]))
            for k, v in frames.items()}
    rec.send_columns(entity, indexes=[index],
                     columns=_archetype(rr, prim).columns(**flat).partition(np.full(T, m)))


def _log_rollout_3d(rec, rr, i, rollout, decisions, scene, colors, reference, replay):
    """The domain's primitives at the knots (`step`) and along the replayed fine path (`sim_time`),
    and the static path of the traced point, one segment per step in its controller's colour."""
    world = f"world/{rollout_entity(i)}"
    n = rollout.n_steps
    steps, _ = _step_times(rollout)
    knots = scene.domain.scene_3d(rollout.states[:n + 1], rollout.params)
    fine = scene.domain.scene_3d(replay.states, rollout.params)
    for name, prim in knots.items():
        entity = f"{world}/{name}"
        rec.log(entity, _archetype(rr, prim).from_fields(**prim.get("fixed", {})), static=True)
        _send_frames(rec, rr, entity, prim, rr.TimeColumn("step", sequence=steps))
        _send_frames(rec, rr, entity, fine[name], rr.TimeColumn("sim_time", duration=replay.times))
    knot_xyz, fine_xyz = scene.traced(knots), scene.traced(fine)
    selected = decisions.selected if decisions is not None else np.full(n, -1)
    seg_colors = [tuple(colors[k]) if k >= 0 else ORACLE_VIEWER_RGB for k in selected]
    _, sim_time = _step_times(rollout)
    segments = []
    for t in range(n):  # knot t to knot t + 1 through the fine frames between them
        inside = (replay.times > sim_time[t]) & (replay.times < sim_time[t + 1])
        segments.append(np.vstack([knot_xyz[t], fine_xyz[inside], knot_xyz[t + 1]]))
    rec.log(f"{world}/path", rr.LineStrips3D(segments, colors=seg_colors, radii=0.002,
                                             labels=[f"controller {k}" for k in selected], show_labels=False),
            static=True)
    rec.log(f"{world}/states", rr.Points3D(knot_xyz[:n], colors=seg_colors, radii=0.003), static=True)
    if decisions is not None and not decisions.covered.all():
        rec.log(f"{world}/anomalies", rr.Points3D(knot_xyz[:n][~decisions.covered], colors=[ANOMALY_RGB],
                                                  radii=0.006, labels="anomaly: no controller covers",
                                                  show_labels=False), static=True)
    if reference is not None:
        label, ref_xyz = reference
        rec.log(f"{world}/oracle", rr.LineStrips3D([ref_xyz], colors=[ORACLE_VIEWER_RGB], radii=0.0015,
                                                   labels=[label], show_labels=False), static=True)


def _event_text(e: dict) -> str:
    where = ", ".join(f"{k} {e[k]}" for k in ("task_index", "step", "pass_index") if k in e)
    verdict = "ok" if e["ok"] else f"failed ({e.get('failure', '?')})"
    return (f"oracle call {e['call']}: {e['reason']} ({where}) from x0={np.round(e['x0'], 3).tolist()} "
            f"params={np.round(e['params'], 3).tolist()}: {verdict} in {1e3 * e['time_s']:.1f} ms")


def log_training(rec, rr, ledger, generator, scene, colors):
    """Every oracle call on the `oracle_call` timeline: scrub it to watch the set of controllers grow."""
    from toil.oracle_store import load_trajectory

    controller_of = {c.trajectory.states.tobytes(): k for k, c in enumerate(generator.controllers)} \
        if generator is not None else {}
    x0s, x0_colors, n_ok = [], [], 0
    if isinstance(scene, Scene3D):  # the same pictures in 3D, at a 3D scene's (metre) scale
        points, strips, point_radius, strip_radius = rr.Points3D, rr.LineStrips3D, 0.004, 0.001
    else:
        points, strips, point_radius, strip_radius = rr.Points2D, rr.LineStrips2D, 0.5, 0.1
    for e in ledger.events:
        rec.set_time("oracle_call", sequence=e["call"])
        rec.log("training/oracle", rr.TextLog(_event_text(e), level="INFO" if e["ok"] else "WARN"))
        n_ok += bool(e["ok"])
        rec.log("training/oracle_trajectories", rr.Scalars(float(n_ok)))
        if scene is None:
            continue
        x0s.append(scene.training_point(e["x0"], np.asarray(e["params"], float)))
        x0_colors.append(REASON_RGB.get(e["reason"], (128, 128, 128)))
        rec.log("world/training/x0", points(np.array(x0s), colors=x0_colors, radii=point_radius))
        path = ledger.directory / f"{e['call']:04d}.npz" if ledger.directory is not None else None
        if e["ok"] and path is not None and path.is_file():
            traj, _ = load_trajectory(path)
            k = controller_of.get(traj.states.tobytes())
            label = f"call {e['call']} ({e['reason']})" + (f" -> controller {k}" if k is not None else "")
            rec.log(f"world/training/trajectories/{e['call']:04d}",
                    strips([scene.training_path(traj)],
                           colors=[tuple(colors[k]) if k is not None else ORACLE_VIEWER_RGB],
                           radii=strip_radius, labels=[label], show_labels=False))
    rec.reset_time()


def _blueprint(rrb, n_rollouts: int, has_scene: bool, has_decisions: bool, world_3d=None):
    """Default layout: the scene and the oracle events on the left, one tab of series per rollout.

    `world_3d`, the static entities of a 3D scene: then every rollout's path is on the left and
    each rollout's animated scene atop its tab."""
    tabs = []
    scene_3d = world_3d is not None
    world = ["/world"] + [f"/world/{name}" for name in world_3d or ()]  # not every rollout's scene
    for i in range(n_rollouts):
        o = f"/{rollout_entity(i)}"
        views = [rrb.TimeSeriesView(origin=o, contents="$origin/state", name="state"),
                 rrb.TimeSeriesView(origin=o, contents=["$origin/control", "$origin/duration"],
                                    name="control, duration")]
        if has_decisions:
            views = [rrb.TimeSeriesView(origin=o, contents="$origin/selected", name="selected controller"),
                     rrb.TimeSeriesView(origin=o, contents="$origin/covered", name="covered (MMD test passed)"),
                     rrb.TimeSeriesView(origin=o, contents="$origin/selected_mmd",
                                        name="MMD of the selected controller vs its threshold"),
                     rrb.TimeSeriesView(origin=o, contents=["$origin/mmd", "$origin/threshold"],
                                        name="MMD against every controller, thresholds")] + views
        if scene_3d:
            views = [rrb.Spatial3DView(origin="/world", contents=world + [f"/world{o}/**"],
                                       name=f"test {i} in 3D (timeline sim_time: replayed at log.fps; step: knots)")
                     ] + views
            tabs.append(rrb.Vertical(*views, name=f"test {i}", row_shares=[4] + [1] * (len(views) - 1)))
        else:
            tabs.append(rrb.Vertical(*views, name=f"test {i}"))
    replays = [f"/{rollout_entity(i)}/replay" for i in range(n_rollouts)]
    left = [rrb.TextLogView(origin="/", contents=["/training/**"] + replays,
                            name="oracle calls (timeline oracle_call), replay warnings")] if scene_3d else \
        [rrb.TextLogView(origin="/training", name="oracle calls (timeline oracle_call)")]
    if has_scene and scene_3d:
        paths = [f"/world/{rollout_entity(i)}/{p}" for i in range(n_rollouts)
                 for p in ("path", "states", "anomalies", "oracle")]
        left.insert(0, rrb.Spatial3DView(origin="/world", contents=world + paths + ["/world/training/**"],
                                         name="scene (3D): every test path, the oracle's trajectories"))
    elif has_scene:
        left.insert(0, rrb.Spatial2DView(origin="/", contents="/world/**", name="scene (x, y)"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left, row_shares=[3, 1][:len(left)]), rrb.Tabs(*tabs),
                                        column_shares=[3, 2]), collapse_panels=False)


def _viewer_executable() -> str | None:
    """The `rerun` viewer shipped with rerun-sdk: beside this Python when the venv is not on PATH."""
    import shutil
    import sys

    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")


def _no_display() -> bool:
    import os
    import sys

    return sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _open_stream(rr, run_dir: Path, blueprint):
    """A recording held in memory until it is complete; the file is written from it in one
    atomic write (a full disk leaves no half recording that looks whole)."""
    rec = rr.RecordingStream("toil", recording_id=str(run_dir.resolve()))
    stream = rec.binary_stream()
    rec.send_blueprint(blueprint, make_active=False, make_default=True)
    rec.send_recording_name(run_dir.name)
    return rec, stream


def _show(path: Path):
    """log.spawn=true: a rerun viewer on the finished file (never on a half one)."""
    import subprocess

    if _no_display():
        log.warning("log.spawn=true: no display here (DISPLAY/WAYLAND_DISPLAY unset); wrote %s only, "
                    "open it with `rerun %s`", path, path)
        return
    viewer = _viewer_executable()
    if viewer is None:
        log.warning("log.spawn=true: no rerun viewer found; wrote %s only", path)
        return
    try:
        subprocess.Popen([viewer, str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         start_new_session=True)
    except OSError as exc:
        log.warning("log.spawn=true: could not start a rerun viewer (%s); wrote %s only", exc, path)


def record_run(log_cfg, ctx, rollouts, generator) -> Path:
    """Write RUN_DIR/<log.file> (and open it in a rerun viewer with log.spawn=true)."""
    from toil.oracle_store import atomic_write_bytes

    t0 = time.perf_counter()
    rr = _import_rerun()
    import rerun.blueprint as rrb

    domain, run_dir = ctx.domain, Path(ctx.run_dir)
    path = run_dir / log_cfg.get("file", "rollouts.rrd")
    scene = scene_for(domain, float(log_cfg.get("fps", 25.0)))
    decisions = [replay_decisions(generator, r) for r in rollouts] if generator is not None else [None] * len(rollouts)
    replays = [scene.replay(r) for r in rollouts] if isinstance(scene, Scene3D) else [None] * len(rollouts)
    references = oracle_references(log_cfg, scene, rollouts, generator)
    colors = controller_colors(generator)
    world_3d = list(domain.world_3d()) if isinstance(scene, Scene3D) else None
    blueprint = _blueprint(rrb, len(rollouts), scene is not None, generator is not None, world_3d)

    rec, stream = _open_stream(rr, run_dir, blueprint)
    if scene is not None:
        scene.log_world(rec, rr)
    for i, r in enumerate(rollouts):
        log_rollout(rec, rr, i, r, decisions[i], scene, colors, references[i], replays[i])
    log_training(rec, rr, ctx.ledger, generator, scene, colors)
    data = stream.read(flush=True) or b""
    rec.disconnect()
    data += stream.read(flush=True) or b""
    atomic_write_bytes(path, data)  # an OSError (full disk) names the path: one line, exit 1, no file
    log.info("rerun recording -> %s (%.2f MB, %.1f s)", path, len(data) / 1e6, time.perf_counter() - t0)
    if log_cfg.get("spawn", False):
        _show(path)
    return path


# -- reading back --------------------------------------------------------------------------------
def read_scalars(path, entity: str, timeline: str = "step") -> tuple[np.ndarray, np.ndarray]:
    """(index values, (n, k) scalars) of one Scalars entity of an .rrd, sorted by `timeline`
    (sequence numbers, or seconds for a duration timeline such as `sim_time`)."""
    from rerun.chunk import RrdReader

    entity = "/" + entity.strip("/")
    index, values = [], []
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if str(chunk.entity_path) != entity:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names or timeline not in batch.schema.names:
            continue
        stamps = batch.column(timeline).to_numpy(zero_copy_only=False)
        index.extend(stamps.astype("int64") / 1e9 if stamps.dtype.kind == "m" else stamps)  # durations in s
        values.extend(batch.column("Scalars:scalars").to_pylist())
    order = np.argsort(index, kind="stable")
    return np.asarray(index)[order], np.asarray(values, dtype=float).reshape(len(index), -1)[order]
