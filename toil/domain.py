"""The protocols at the seams: what TOIL needs from a domain and from an oracle.

Nothing in `toil/` knows which domain it runs; every domain-specific fact comes through the
methods declared here. `Domain` and `Oracle` are required. Everything else is an optional
capability: a small `@runtime_checkable` protocol that a domain (or oracle) offers by having
all of its members, and that toil/ asks for with `isinstance(domain, Capability)`, never by
probing an undeclared name. Each docstring is the contract: shapes, units, and what a caller
may rely on. tests/test_domain_conformance.py checks every capability's promise for every
domain in conf/domain/*.yaml; docs/architecture.md lists them.

Shapes: dx = state_dim, du = control_dim, dp = len(param_names), dc = len(condition).
Controls travel with their duration (seconds, held: zero-order hold); a control "row" for
feedback and boxes is [u..., dt] (du + 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from toil.errors import ConfigError
from toil.types import HotPathSpec, OracleFailure, Trajectory


@dataclass(frozen=True)
class StepResult:
    """The outcome of holding one control for its duration from one state."""

    next_state: np.ndarray
    status: str | None  # None: still running; "goal", "collision" or "invalid": the episode ended


@dataclass(frozen=True)
class Disturbance:
    """One rollout's run-time disturbance realisation, drawn by a `RunTimeDisturbances` domain.

    `start` (dx,): the state the episode starts in (instead of `Domain.x0`); `shocks` (H, ds):
    row t is what step t of the rollout is disturbed with (`step_disturbed`); its meaning is the
    domain's (documented in its disturbance module). Both finite, stored read-only.
    """

    start: np.ndarray
    shocks: np.ndarray

    def __post_init__(self):
        start = np.array(self.start, dtype=float)
        shocks = np.array(self.shocks, dtype=float)
        if start.ndim != 1 or shocks.ndim != 2:
            raise ValueError(f"a disturbance needs start (dx,) and shocks (H, ds), got {start.shape}, {shocks.shape}")
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(shocks))):
            raise ValueError("a disturbance's start and shocks must be finite")
        for name, arr in (("start", start), ("shocks", shocks)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


@dataclass(frozen=True)
class Task:
    """One problem instance: the true dynamics parameters and what the policy conditions on.

    In the partially observable setting `posterior_samples` holds the M draws from
    P(alpha | o) that a robust oracle optimizes over (Eqn. 3); `params` is the one alpha
    the instance is simulated with, and only `condition` (= o) reaches the policy.
    `disturbance`: the run-time disturbances this instance is executed under (test tasks of a
    run with `domain.disturbance.level` > 0; toil/rollout.py applies them), else None. No
    oracle sees it: oracles plan with the undisturbed dynamics.
    """

    params: np.ndarray  # true dynamics parameters used in simulation
    condition: np.ndarray  # what the policy sees: alpha (observable) or the observation (partial)
    posterior_samples: np.ndarray | None = None  # (M, n_params) for the robust oracle, or None
    disturbance: Disturbance | None = None

    def __post_init__(self):
        samples = self.posterior_samples
        if samples is not None:
            samples = np.atleast_2d(np.asarray(samples, dtype=float))
            if samples.shape[1] != len(np.atleast_1d(self.params)) or len(samples) < 1:
                raise ValueError(f"posterior_samples must be (M >= 1, {len(self.params)}), got {samples.shape}")
            object.__setattr__(self, "posterior_samples", samples)


@runtime_checkable
class Domain(Protocol):
    """What every domain provides.

    - `name`: names the domain in run directories and metrics.
    - `x0` (dx,): the start state of every episode.
    - `param_names` (dp,): the dynamics parameters alpha a `Task.params` holds, in order.
    - `observed_param_indices`: in the observable setting the condition is
      `params[list(observed_param_indices)]` (what `sample_tasks` puts in `Task.condition`), and
      these are the parameters a feedback law may use (toil/settings.py).
    - `features(states, condition)`: (n, d) finite, d the same for every call, and its last dc
      columns are the condition itself (selection bounds a controller's score from them).
    - `step`: one held control with the true dynamics, its fine path judged: `status` None while
      running, "goal" on success, any other string names a failure ("collision", "invalid", ...).
      A control outside what `clip_control` allows is "invalid", never an exception.
    - `step_batch(states (B, dx), controls (B, du), durations (B,), params (B, dp) or (dp,),
      n_substeps)`: (B, dx) next states with a fixed substep count, no judging; row b equals
      `step(...).next_state` when n_substeps == n_substeps(duration) (linearization uses it).
    - `n_substeps(duration)`: an int >= 1.
    - `clip_control(u, dt, nominal_dt)`: (u' (du,), dt' float) that `step` accepts; idempotent.
    - `lqr_weights()`: {"Q": (dx,), "R": (du + 1,), "Qf": (dx,)} non-negative diagonals.
    """

    name: str
    state_dim: int
    control_dim: int
    param_names: tuple[str, ...]
    observed_param_indices: tuple[int, ...]
    x0: np.ndarray

    def sample_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        """Draw `n` problem instances (dynamics parameters and conditions)."""

    def features(self, states: np.ndarray, condition: np.ndarray) -> np.ndarray:
        """Regression / detector features of states (n, dx) under one condition: (n, d)."""

    def state_difference(self, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """states (n, dx) - reference (dx,), with angles wrapped (for feedback laws): (n, dx)."""

    def step(self, state: np.ndarray, control: np.ndarray, duration: float,
             params: np.ndarray) -> StepResult:
        """Simulate one held control with the true dynamics and judge the fine path."""

    def step_batch(self, states: np.ndarray, controls: np.ndarray, durations: np.ndarray,
                   params: np.ndarray, n_substeps: int) -> np.ndarray:
        """The discrete step map for a batch, with a fixed substep count (for linearization)."""

    def n_substeps(self, duration: float) -> int:
        """How many integration substeps the simulator uses for a held control."""

    def clip_control(self, control: np.ndarray, duration: float, nominal_duration: float
                     ) -> tuple[np.ndarray, float]:
        """Project a proposed control and duration onto what the system accepts."""

    def lqr_weights(self) -> dict:
        """Q (dx), R (du + 1, the last for the duration) and Qf (dx) diagonals for TVLQR."""


# -- optional domain capabilities ------------------------------------------------------------
@runtime_checkable
class PartiallyObservableDomain(Protocol):
    """`setting=partial`: an observation model and a posterior over alpha.

    `sample_observation(rng)`: one observation o (do,), finite; the policy sees it instead of alpha.
    `sample_posterior(o, n, rng)`: (n, dp) finite draws of alpha from P(alpha | o); a task is
    simulated with one of them (toil/settings.py).
    """

    def sample_observation(self, rng: np.random.Generator) -> np.ndarray:
        """One observation o (do,): what the policy will see instead of alpha."""

    def sample_posterior(self, observation: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """`n` draws of the full dynamics parameters from P(alpha | o): (n, len(param_names))."""


@runtime_checkable
class JudgesPlans(Protocol):
    """Judges a whole open-loop plan in one simulation (recordings, plots and oracles replay with it).

    `judge_plan(x0 (dx,), controls (n, du), durations (n,), params (dp,))` ->
    (status, fine (T, dx), knots (m, dx)): `status` in `step`'s vocabulary (None: the plan ended
    with the episode still running); `fine` the simulator's path (every substep, x0 first or
    not, as the domain records it); `knots[0] == x0` and knots[k] the state after control k-1,
    m <= n + 1, stopping where the episode ended. Stepping the same controls with `step` gives
    the same knots and the same final status.
    """

    def judge_plan(self, x0: np.ndarray, controls: np.ndarray, durations: np.ndarray,
                   params: np.ndarray) -> tuple[str | None, np.ndarray, np.ndarray]:
        """(status, fine path, knot states) of an open-loop plan."""


@runtime_checkable
class BatchedStep(Protocol):
    """A batched `step` for batched rollouts (toil/rollout.py).

    `step_many(states (B, dx), controls (B, du), durations (B,), params: B arrays (dp,))` ->
    B `StepResult`s, each equal to `step` on that row (so a batched rollout is B single ones).
    """

    def step_many(self, states: np.ndarray, controls: np.ndarray, durations: np.ndarray,
                  params: list) -> list[StepResult]:
        """`step` on every row at once."""


@runtime_checkable
class HotPath(Protocol):
    """The full compiled per-step path (toil/compiled.py): `hot_path_spec()` -> `HotPathSpec`, or
    None (not for this configuration: e.g. a config that adds features beyond `[x, c]`; the
    generator then runs the reference path, as for a domain without the capability).

    A spec promises `features(x, c) == [x, c]`, `state_difference` is a difference with the spec's
    columns wrapped to [-pi, pi), and `clip_control` is the spec's box and duration clip; the
    generator checks these on probes before use and falls back to the reference path otherwise.
    """

    def hot_path_spec(self) -> HotPathSpec | None:
        """What the compiled kernels may assume about this domain's per-step methods, or None."""


@runtime_checkable
class FeedbackLaw(Protocol):
    """A domain's own feedback gains in place of finite-difference TVLQR (toil/learners/tvlqr.py).

    `feedback_gains(trajectory, feedback_params)` -> K (N, du + 1, dx + len(feedback_params))
    finite, N = trajectory.horizon, used as w = w*_k - K_k [x - x*_k; p - p*] with w = [u, dt]
    and p = params[list(feedback_params)]. An all-zero K is "no feedback".
    """

    def feedback_gains(self, trajectory: Trajectory, feedback_params: tuple[int, ...] = ()) -> np.ndarray:
        """Gains for every knot interval of `trajectory`."""


@runtime_checkable
class SelectionDefaults(Protocol):
    """The domain's default selection variant (`toil.algorithms.toil.selection_config`).

    `selection_defaults()` -> a dict over some of condition_weight (a number > 0, or a list of
    one per condition column), sticky, progress, knot_query (booleans) and fallback
    ("least_score" or "nearest_knot"); a key the command line sets wins over it, a key it
    leaves out is the paper's.
    """

    def selection_defaults(self) -> dict:
        """Selection keys and their values for this domain."""


@runtime_checkable
class BandwidthCandidates(Protocol):
    """`bandwidth_candidates`: what `detector.bandwidth=auto` tries when `detector.candidates`
    is null: None (the framework's list) or a non-empty list of positive numbers, 'median' or
    'F*median' (F > 0, a multiple of the median heuristic)."""

    bandwidth_candidates: list | None


def bandwidth_candidate(value, median: float, key: str = "detector.candidates") -> float:
    """A candidate bandwidth: a number, 'median', or a multiple of it ('0.5*median', 'median*2')."""
    text = str(value).replace(" ", "")
    try:
        if text == "median":
            h = median
        elif "median" in text:
            factor = text.replace("*median", "").replace("median*", "")
            h = float(factor) * median
        else:
            h = float(value)
    except (TypeError, ValueError):
        h = float("nan")
    if not (np.isfinite(h) and h > 0):
        raise ConfigError(key, value, "expected a positive number, 'median' or 'F*median'")
    return float(h)


@runtime_checkable
class ControlBox(Protocol):
    """`control_box()` -> (2, du + 1) [low; high] of [u..., dt], low <= high: `clip_control(u, dt,
    nominal)` is exactly the clip of [u, dt] to this box, whatever the nominal duration, so
    compiled kernels may clip in the same call."""

    def control_box(self) -> np.ndarray:
        """The box `clip_control` clips [u..., dt] to."""


@runtime_checkable
class ActionBox(Protocol):
    """`action_box()` -> (2, du + 1) finite [low; high] of [u..., dt], low <= high, low[-1] > 0:
    the controls an environment step (toil/envs) may hold, with no nominal duration to clip
    against. Every [u, dt] in the box is a control `step` accepts (never "invalid" for its
    range), and the box holds every control `clip_control` gives the domain's plans, so a
    generator run inside the environment is never clipped by it. A `ControlBox` domain's
    `control_box()` serves instead."""

    def action_box(self) -> np.ndarray:
        """The box an environment's actions [u..., dt] are clipped to."""


@runtime_checkable
class GoalDistance(Protocol):
    """`goal_distance(state (dx,))` -> a finite float >= 0: how far the state is from the
    domain's goal, in the domain's own units (the same scale for every state, so differences are
    progress). The environments' reward (toil/envs) is progress in it."""

    def goal_distance(self, state: np.ndarray) -> float:
        """Distance from the state to the goal."""


@runtime_checkable
class FeatureRowKernel(Protocol):
    """`feature_row_kernel()` -> None (not for this configuration) or f(state (dx,), condition
    (dc,), mean (d,), scale (d,)) -> (d,) equal to `(features(state[None], condition)[0] - mean)
    / scale`: one compiled call per step (toil.compiled.RowKernels checks it on probes first)."""

    def feature_row_kernel(self):
        """The compiled standardized feature row, or None."""


@runtime_checkable
class TransitionKernel(Protocol):
    """`transition_kernel()` -> None (not for this configuration) or a compiled (numba, `cache=True`)
    f(x (dx,), u (du,), dt, params (n, dp), n_substeps, out (n, dx)) writing into out[i] the
    state `step_batch` predicts from x under params[i] (row i of `step_batch(x repeated, u
    repeated, dt, params, n_substeps)`, the same floats): `detector.identify` on the compiled
    path (toil/compiled_rules.py checks it on probes first)."""

    def transition_kernel(self):
        """The compiled one-step prediction under many parameter rows, or None."""


@runtime_checkable
class NamedStates(Protocol):
    """`state_names`: dx distinct names of the state's columns (recordings and plots label with them)."""

    state_names: tuple[str, ...]


@runtime_checkable
class Draws2D(JudgesPlans, Protocol):
    """A domain drawn in a plane (recordings, scripts/plot.py).

    `world_2d()` -> {name: primitive}, the static scene; a primitive is {"type": "Points2D" or
    "LineStrips2D", "fixed": fields}, fields as rerun's archetype of that name takes them
    (Points2D: positions (m, 2), radii (m,) or a number, colors [(r, g, b)], labels; a point
    with a radius is a disk). `positions_2d(states (T, dx))` -> (T, 2) where each state is
    drawn, in the world's coordinates. Paths are drawn from `judge_plan`'s fine path.
    """

    def world_2d(self) -> dict:
        """The static 2-D scene: named primitives."""

    def positions_2d(self, states: np.ndarray) -> np.ndarray:
        """(T, 2) drawn position of each state."""


@runtime_checkable
class Draws3D(JudgesPlans, Protocol):
    """A domain that draws itself in 3D from its own simulator (recordings, scripts/plot.py).

    `scene_3d(states (T, dx), params)` and `world_3d()` -> {name: primitive}, a primitive
    {"type": a rerun 3-D archetype name, "frames": {field: (T, m, ...)} (scene_3d only),
    "fixed": {field: value}}; `scene_3d_trace` names the primitive of `scene_3d` whose first
    instance's centre (or position) traces a rollout's path.
    """

    scene_3d_trace: str

    def scene_3d(self, states: np.ndarray, params: np.ndarray) -> dict:
        """Named primitives at every state."""

    def world_3d(self) -> dict:
        """The static 3-D world: named primitives."""


@runtime_checkable
class RunTimeDisturbances(Protocol):
    """Disturbances at run time (`domain.disturbance`, docs/robustness.md): what no plan expects.

    `disturbance_level` (float >= 0) scales every disturbance of the domain (its per-kind
    magnitudes are config keys with units, documented in its disturbance module); 0 means off,
    and then nothing is drawn and every rollout is exactly the undisturbed one.
    `shock_dim` (ds, an int >= 0): the width of a shock row.
    `at_disturbance_level(level)` -> a domain of the same type with that level and everything
    else equal (dynamics, judge, magnitudes); `at_disturbance_level(self.disturbance_level)`
    behaves as this one.
    `draw_disturbance(rng, max_steps)` -> a `Disturbance` with start (dx,) and shocks
    (max_steps, ds), drawn from `rng` alone (same generator state, same realisation). Its
    draws do not depend on the level (only their scale does), so levels share their random
    numbers; at level 0, start == x0 and every shock is the zero (no-op) shock.
    `step_disturbed(state, control, duration, params, shock (ds,))` -> `StepResult`: `step`
    with the shock applied to the true dynamics (e.g. wind, actuator noise, friction), in
    `step`'s vocabulary; with the zero shock it equals `step` bit for bit. A control that
    `step` accepts is never made invalid by the shock (noise saturates at the limits).
    Nothing of this reaches an oracle: its answers never depend on `domain.disturbance`.
    """

    disturbance_level: float
    shock_dim: int

    def at_disturbance_level(self, level: float):
        """This domain with another disturbance level."""

    def draw_disturbance(self, rng: np.random.Generator, max_steps: int) -> Disturbance:
        """One rollout's realisation: start state and `max_steps` shock rows."""

    def step_disturbed(self, state: np.ndarray, control: np.ndarray, duration: float,
                       params: np.ndarray, shock: np.ndarray) -> StepResult:
        """`step` under one shock row."""


class StartFrame(Protocol):
    """One episode's plan frame (`StartRegistration`): `to_plan(state)` -> the state as the
    library's plans see it; `plan_condition(condition)` -> the condition as they see it (the same
    shape); `from_plan(control)` -> that frame's control as the world executes it (a control
    `step` accepts)."""

    def to_plan(self, state: np.ndarray) -> np.ndarray:
        """The world state in the plan frame."""

    def plan_condition(self, condition: np.ndarray) -> np.ndarray:
        """The condition in the plan frame."""

    def from_plan(self, control: np.ndarray) -> np.ndarray:
        """A plan-frame control in the world."""


@runtime_checkable
class StartRegistration(Protocol):
    """A domain whose task looks the same from other starts up to a transform (a symmetry, or an
    approximation of one): a plan made from `x0` serves an episode that starts elsewhere when it
    runs in that start's frame. `registers_start` (bool): whether the domain's config turned it on.
    `start_frame(start)` -> a `StartFrame`, or None where the start needs none (it is x0, or not
    an episode start the domain can register): fixed for the whole episode, so a deviation that
    arises during it is left to the controller's own feedback. Policies run in it through
    `toil.rollout.in_start_frame`; rollouts record world states and controls."""

    registers_start: bool

    def start_frame(self, start: np.ndarray):
        """The episode's plan frame, or None."""


@runtime_checkable
class RestartRegistration(Protocol):
    """A domain in which a plan made from one mid-episode state serves another up to a transform,
    for recovery plans (toil/recovery.py). `restart_frame(state, start)` -> a frame with the
    `start_frame` frame's methods (`to_plan(state)`, `from_plan(control)`,
    `plan_condition(condition)`) in which `state` looks like `start` as far as the transform
    can make it, or None where the two cannot be related."""

    def restart_frame(self, state: np.ndarray, start: np.ndarray):
        """The frame mapping `state` onto `start`, or None."""


DOMAIN_CAPABILITIES = (PartiallyObservableDomain, JudgesPlans, BatchedStep, HotPath, FeedbackLaw,
                       SelectionDefaults, BandwidthCandidates, ControlBox, FeatureRowKernel, TransitionKernel,
                       NamedStates,
                       Draws2D, Draws3D, RunTimeDisturbances, StartRegistration, RestartRegistration,
                       ActionBox, GoalDistance)


# -- oracles ---------------------------------------------------------------------------------
@runtime_checkable
class Oracle(Protocol):
    """`solve(x0, task, rng=None)` -> a `Trajectory` verified by simulation under `task.params`
    (for a task with `posterior_samples`, under every sample: Eqn. 3) starting at x0, with
    `condition == task.condition`; or an `OracleFailure` when it found no such plan. An
    exception means the oracle is broken, not that no plan exists: the ledger records it as an
    `OracleError`, counted apart, and a run whose first calls all raise stops (exit 2)."""

    def solve(self, x0: np.ndarray, task: Task, rng: np.random.Generator | None = None
              ) -> Trajectory | OracleFailure:
        """Optimize from state `x0` for `task`; a verified plan or a failure, never a guess.

        A task with `posterior_samples` asks for one plan robust to all of them (Eqn. 3).
        """


@runtime_checkable
class ServesDomains(Protocol):
    """An oracle class that says which domains it can solve for (checked before any call).
    Optional like every capability: an oracle without it is tried on whatever domain it is given.

    `domain_type`: a class or a capability protocol; the oracle serves `domain` exactly when
    `isinstance(domain, domain_type)`. A class attribute, so a config can be checked against its
    domain without building the oracle (toil/parallel.py `check_oracle_serves`)."""

    domain_type: type


@runtime_checkable
class AnswerNeutralKeys(Protocol):
    """`answer_neutral_keys`: a class attribute, the dotted config keys (e.g. "domain.n_threads")
    whose values change none of this oracle's answers, so saved answers of a run that differs
    only in them may be reused (`reuse_oracle_from`)."""

    answer_neutral_keys: frozenset


@runtime_checkable
class KnotBudget(Protocol):
    """An oracle that plans with a fixed number of knots and can make a variant with another.

    `n_knots`: its own knot count (an int >= 2). `with_knots(n)` -> an oracle of the same problem
    and options planning with exactly n knots (n >= 2; DAgger labels with the remaining budget);
    `with_knots(self.n_knots)` answers as this one does."""

    n_knots: int

    def with_knots(self, n_knots: int) -> Oracle:
        """The same oracle with `n_knots` knots."""


@runtime_checkable
class ReportsBuildTime(Protocol):
    """`build_time_s`: seconds spent building the oracle's problem before its first solve;
    `robust_build_time_s`: the same for its robust (M-sample) problem, None when not built.
    metrics.json reports them beside the solve times. Both or neither (conformance checks it)."""

    build_time_s: float
    robust_build_time_s: float | None


ORACLE_CAPABILITIES = (ServesDomains, AnswerNeutralKeys, KnotBudget, ReportsBuildTime)


def capability_members(capability) -> tuple[str, ...]:
    """The names a capability protocol declares (what having it means)."""
    names = set()
    for klass in capability.__mro__:
        if klass in (Protocol, object) or not getattr(klass, "_is_protocol", False):
            continue
        names |= set(getattr(klass, "__annotations__", {}))
        names |= {k for k, v in vars(klass).items() if callable(v) and not k.startswith("_")}
    return tuple(sorted(names))
