"""A task file (conf/task/<name>.yaml) read into frozen records, every key validated.

docs/mjcf.md is the user's guide to the format; this module is its reference. A task names a
MuJoCo model (a path, or a file shipped inside an installed package), the goal as weighted
residual terms (mujoco_mpc style; the terms with a tolerance together make the goal region),
the failure conditions, the horizon and knot duration, the task distribution (the goal's
target range and the start), the uncertain parameters alpha (named model fields with ranges)
and, for `setting=partial`, which of them are observed with what noise and the prior of the
rest. Nothing here imports mujoco: the names are checked against the compiled model in
domains/mjcf/model.py.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path

from toil.errors import ConfigError

TASK_DIR = Path(__file__).resolve().parents[2] / "conf" / "task"  # where task=<name> files live
TERMS = ("joint_pos", "joint_vel", "site_pos", "body_pos", "ctrl")
FIELDS = ("body_mass", "body_inertia", "geom_friction", "dof_damping", "actuator_gain")
TASK_KEYS = ("name", "model", "knot_duration", "horizon", "initial", "goal", "goal_range", "failure", "params",
             "partial", "cost", "lqr", "features", "dt_clip")


def _key(path: str) -> str:
    return f"domain.task.{path}"


def _number(path, value, lo=-math.inf, hi=math.inf, low_open=False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigError(_key(path), value, "expected a number")
    if not math.isfinite(x) or x < lo or x > hi or (low_open and x == lo):
        bound = f"> {lo:g}" if low_open else f">= {lo:g}"
        raise ConfigError(_key(path), value, f"expected a finite number {bound}" + (f" and <= {hi:g}" if hi < math.inf else ""))
    return x


def _pair(path, value, positive=False) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(_key(path), value, "expected [lo, hi]")
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi) or (positive and lo <= 0):
        raise ConfigError(_key(path), value, "expected [lo, hi] with lo <= hi" + (" and lo > 0" if positive else ""))
    return lo, hi


def _vector(path, value, n=None) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(_key(path), value, f"expected a list of {n or 'some'} numbers")
    if (n is not None and len(out) != n) or not all(math.isfinite(v) for v in out):
        raise ConfigError(_key(path), value, f"expected a list of {n or 'some'} finite numbers")
    return out


def _mapping(path, value) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(_key(path), value, "expected a mapping")
    return dict(value)


def _only(path, node: dict, valid) -> None:
    for name in node:
        if name not in valid:
            raise ConfigError(_key(f"{path}.{name}" if path else name), node[name],
                              f"unknown key; valid keys are {', '.join(valid)}")


@dataclass(frozen=True)
class Term:
    """One residual term: `kind` in TERMS, on `element` (a joint, site or body name; '' for ctrl).

    joint_pos / joint_vel: the joint's qpos / qvel minus `target` (a hinge without limits is
    wrapped to [-pi, pi)); site_pos / body_pos: its world position (minus `relative_to`'s) minus
    `target` over `axes` ('goal': the task's drawn target); ctrl: the control. The oracle's cost is `weight` x the
    squared norm; with a `tolerance`, the term is part of the goal region (norm <= tolerance)."""

    kind: str
    element: str
    target: tuple[float, ...] | str
    weight: float
    tolerance: float | None
    axes: tuple[int, ...]
    relative_to: tuple[str, str] | None = None  # ("site" | "body", name): the residual is the difference


@dataclass(frozen=True)
class Param:
    """One uncertain model field: `field` in FIELDS of the named `element`, uniform over `range`.

    body_mass: the body's mass (its inertia scaled with it); body_inertia: a factor on the
    body's inertia; geom_friction: the sliding friction; dof_damping: the joint's damping;
    actuator_gain: the actuator's gain (and the matching bias of a position servo)."""

    name: str
    field: str
    element: str
    range: tuple[float, float]


@dataclass(frozen=True)
class Partial:
    """setting=partial: `observed` {param: noise std} seen with Gaussian noise; the rest hidden,
    drawn from `prior` {param: [lo, hi]} (default: the param's own range)."""

    observed: tuple[tuple[str, float], ...]
    prior: tuple[tuple[str, tuple[float, float]], ...]


@dataclass(frozen=True)
class TaskSpec:
    name: str
    model_file: Path
    knot_duration: float
    horizon: int
    initial_qpos: tuple[tuple[str, float], ...]
    initial_qvel: tuple[tuple[str, float], ...]
    terms: tuple[Term, ...]
    goal_center: tuple[float, float, float] | None
    goal_box: tuple[tuple[float, float], ...] | None  # per axis offset [lo, hi] around goal_center
    goal_annulus: tuple[float, float] | None  # radius range in the xy-plane around goal_center
    joint_limits: tuple[tuple[str, tuple[float, float]], ...]
    velocity_limits: tuple[tuple[str, tuple[float, float]], ...]
    contacts: tuple[tuple[str, str], ...]  # (geom, geom or '*'): touching fails
    params: tuple[Param, ...]
    partial: Partial | None
    running_weight: float  # running cost = this x the goal terms' cost, at every knot
    terminal_weight: float
    limit_weight: float
    limit_margin: float
    lqr_q: float
    lqr_qv: float
    lqr_r: float
    lqr_goal: float
    features: tuple[str, ...]  # site / body names whose positions (minus the target) are features
    dt_clip: tuple[float, float]


def resolve_model(node, task_dir: Path | None) -> Path:
    """`{path: FILE}` (relative to the task file's folder, then the working directory) or
    `{package: NAME, file: PATH}` (a file inside an installed package, e.g. dm_control's suite)."""
    node = _mapping("model", node)
    _only("model", node, ("path", "package", "file"))
    if "path" in node:
        path = Path(str(node["path"])).expanduser()
        candidates = [path] if path.is_absolute() else [p for p in ((task_dir / path) if task_dir else None, path) if p]
        for c in candidates:
            if c.is_file():
                return c.resolve()
        raise ConfigError(_key("model.path"), node["path"], "no such file (relative paths: to the task file's folder "
                                                             "or the working directory)")
    if "package" not in node or "file" not in node:
        raise ConfigError(_key("model"), node, "expected {path: FILE} or {package: NAME, file: PATH}")
    spec = importlib.util.find_spec(str(node["package"])) if isinstance(node["package"], str) else None
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError(_key("model.package"), node["package"],
                          "is not installed (pip install 'toil[mjcf]' brings dm_control and gymnasium)")
    root = Path(list(spec.submodule_search_locations)[0])
    path = root / str(node["file"])
    if not path.is_file():
        shipped = sorted(str(p.relative_to(root)) for p in root.rglob("*.xml"))[:40]
        raise ConfigError(_key("model.file"), node["file"], f"not in {node['package']}; it ships {', '.join(shipped)}")
    return path


def _terms(goal) -> tuple[Term, ...]:
    if not isinstance(goal, (list, tuple)) or not goal:
        raise ConfigError(_key("goal"), goal, "expected a non-empty list of terms {term, ...}")
    out = []
    for i, raw in enumerate(goal):
        path = f"goal[{i}]"
        node = _mapping(path, raw)
        _only(path, node, ("term", "joint", "site", "body", "target", "weight", "tolerance", "axes", "relative_to"))
        kind = node.get("term")
        if kind not in TERMS:
            raise ConfigError(_key(f"{path}.term"), kind, f"expected one of {', '.join(TERMS)}")
        element_key = {"joint_pos": "joint", "joint_vel": "joint", "site_pos": "site", "body_pos": "body"}.get(kind)
        element = ""
        if element_key:
            element = node.get(element_key)
            if not isinstance(element, str) or not element:
                raise ConfigError(_key(f"{path}.{element_key}"), element, f"a {kind} term names its {element_key}")
        weight = _number(f"{path}.weight", node.get("weight", 1.0), 0.0)
        tol = node.get("tolerance")
        tol = None if tol is None else _number(f"{path}.tolerance", tol, 0.0, low_open=True)
        if kind == "ctrl" and tol is not None:
            raise ConfigError(_key(f"{path}.tolerance"), tol, "a ctrl term is a cost only (no tolerance)")
        axes = (0, 1, 2)
        relative = None
        if kind in ("site_pos", "body_pos"):
            target = node.get("target", (0.0, 0.0, 0.0))
            if target != "goal":
                target = _vector(f"{path}.target", target, 3)
            if node.get("relative_to") is not None:  # the position minus another site's or body's
                rel = _mapping(f"{path}.relative_to", node["relative_to"])
                if len(rel) != 1 or next(iter(rel)) not in ("site", "body") or not isinstance(next(iter(rel.values())), str):
                    raise ConfigError(_key(f"{path}.relative_to"), node["relative_to"], "expected {site: NAME} or {body: NAME}")
                relative = next(iter(rel.items()))
            axes = tuple(int(a) for a in node.get("axes", (0, 1, 2)))
            if not axes or any(a not in (0, 1, 2) for a in axes) or len(set(axes)) != len(axes):
                raise ConfigError(_key(f"{path}.axes"), node.get("axes"), "expected distinct axes among 0, 1, 2")
        elif kind == "ctrl":
            target = ()
        else:
            target = (_number(f"{path}.target", node.get("target", 0.0)),)
        if relative is None and node.get("relative_to") is not None:
            raise ConfigError(_key(f"{path}.relative_to"), node["relative_to"], "only a site_pos or body_pos term has one")
        out.append(Term(kind, element, target, weight, tol, axes, relative))
    if not any(t.tolerance is not None for t in out):
        raise ConfigError(_key("goal"), goal, "at least one term needs a tolerance (the goal region)")
    return tuple(out)


def _named_pairs(path, node, positive=False) -> tuple:
    node = _mapping(path, node)
    return tuple((str(k), _pair(f"{path}.{k}", v, positive)) for k, v in node.items())


def _named_numbers(path, node) -> tuple:
    node = _mapping(path, node)
    return tuple((str(k), _number(f"{path}.{k}", v)) for k, v in node.items())


def parse_task(task, task_dir: Path | None = None) -> TaskSpec:
    """The task file's mapping, validated (a bad key: one ConfigError naming it)."""
    node = _mapping("", task)
    if not node:
        raise ConfigError("domain.task", task, "expected a task file's mapping (task=<name>, conf/task/<name>.yaml)")
    _only("", node, TASK_KEYS)
    for required in ("name", "model", "knot_duration", "horizon", "goal"):
        if required not in node:
            raise ConfigError(_key(required), None, "is required")
    name = str(node["name"])
    model_file = resolve_model(node["model"], task_dir)
    knot = _number("knot_duration", node["knot_duration"], 0.0, 10.0, low_open=True)
    horizon = node["horizon"]
    if not isinstance(horizon, int) or isinstance(horizon, bool) or not 2 <= horizon <= 500:
        raise ConfigError(_key("horizon"), horizon, "expected an integer number of knots in [2, 500]")
    initial = _mapping("initial", node.get("initial"))
    _only("initial", initial, ("qpos", "qvel"))
    terms = _terms(node["goal"])
    uses_goal = any(t.target == "goal" for t in terms)
    goal_range = _mapping("goal_range", node.get("goal_range"))
    _only("goal_range", goal_range, ("center", "box", "annulus"))
    center = box = annulus = None
    if uses_goal:
        if "center" not in goal_range:
            raise ConfigError(_key("goal_range.center"), None, "a term with target: goal needs goal_range.center")
        center = _vector("goal_range.center", goal_range["center"], 3)
        if "box" in goal_range and "annulus" in goal_range:
            raise ConfigError(_key("goal_range"), goal_range, "give box or annulus, not both")
        if "box" in goal_range:
            rows = goal_range["box"]
            if not isinstance(rows, (list, tuple)) or len(rows) != 3:
                raise ConfigError(_key("goal_range.box"), rows, "expected three [lo, hi] offsets (x, y, z)")
            box = tuple(_pair(f"goal_range.box[{i}]", r) for i, r in enumerate(rows))
        if "annulus" in goal_range:
            annulus = _pair("goal_range.annulus", goal_range["annulus"])
            if annulus[0] < 0:
                raise ConfigError(_key("goal_range.annulus"), goal_range["annulus"], "expected radii 0 <= lo <= hi")
    elif goal_range:
        raise ConfigError(_key("goal_range"), goal_range, "no goal term has target: goal")
    failure = _mapping("failure", node.get("failure"))
    _only("failure", failure, ("joint_limits", "velocity_limits", "contacts"))
    contacts = []
    for i, pair in enumerate(failure.get("contacts") or ()):
        if not (isinstance(pair, (list, tuple)) and len(pair) == 2 and all(isinstance(g, str) for g in pair)):
            raise ConfigError(_key(f"failure.contacts[{i}]"), pair, "expected [geom, geom] (or [geom, '*'])")
        contacts.append((pair[0], pair[1]))
    params = []
    for pname, raw in _mapping("params", node.get("params")).items():
        path = f"params.{pname}"
        pnode = _mapping(path, raw)
        _only(path, pnode, ("field", "element", "range"))
        if pnode.get("field") not in FIELDS:
            raise ConfigError(_key(f"{path}.field"), pnode.get("field"), f"expected one of {', '.join(FIELDS)}")
        if not isinstance(pnode.get("element"), str):
            raise ConfigError(_key(f"{path}.element"), pnode.get("element"), "expected the name of a model element")
        rng = _pair(f"{path}.range", pnode.get("range"), positive=pnode["field"] != "dof_damping")
        if rng[0] < 0:
            raise ConfigError(_key(f"{path}.range"), pnode.get("range"), "expected [lo, hi] with 0 <= lo <= hi")
        params.append(Param(str(pname), pnode["field"], pnode["element"], rng))
    names = [p.name for p in params]
    partial = None
    if node.get("partial") is not None:
        pnode = _mapping("partial", node["partial"])
        _only("partial", pnode, ("observed", "prior"))
        observed = tuple((k, _number(f"partial.observed.{k}", v, 0.0, low_open=True))
                         for k, v in _mapping("partial.observed", pnode.get("observed")).items())
        prior = _named_pairs("partial.prior", pnode.get("prior"))
        for k, _ in observed + prior:
            if k not in names:
                raise ConfigError(_key(f"partial.{k}"), k, f"is not a param; the params are {', '.join(names) or 'none'}")
        if not observed and not uses_goal:
            raise ConfigError(_key("partial.observed"), pnode.get("observed"),
                              "observe at least one param (the policy needs something to condition on)")
        partial = Partial(observed, prior)
    cost = _mapping("cost", node.get("cost"))
    _only("cost", cost, ("running", "terminal", "limits", "limit_margin"))
    lqr = _mapping("lqr", node.get("lqr"))
    _only("lqr", lqr, ("q", "qv", "r", "goal"))
    features = node.get("features") or ()
    if not isinstance(features, (list, tuple)) or not all(isinstance(f, str) for f in features):
        raise ConfigError(_key("features"), features, "expected a list of site or body names")
    dt_clip = _pair("dt_clip", node.get("dt_clip", (1.0, 1.0)), positive=True)
    if not dt_clip[0] <= 1.0 <= dt_clip[1]:
        raise ConfigError(_key("dt_clip"), node.get("dt_clip"), "expected [lo, hi] with 0 < lo <= 1 <= hi")
    return TaskSpec(
        name=name, model_file=model_file, knot_duration=knot, horizon=horizon,
        initial_qpos=_named_numbers("initial.qpos", initial.get("qpos")),
        initial_qvel=_named_numbers("initial.qvel", initial.get("qvel")),
        terms=terms, goal_center=center, goal_box=box, goal_annulus=annulus,
        joint_limits=_named_pairs("failure.joint_limits", failure.get("joint_limits")),
        velocity_limits=_named_pairs("failure.velocity_limits", failure.get("velocity_limits")),
        contacts=tuple(contacts), params=tuple(params), partial=partial,
        running_weight=_number("cost.running", cost.get("running", 0.1), 0.0),
        terminal_weight=_number("cost.terminal", cost.get("terminal", 10.0), 0.0),
        limit_weight=_number("cost.limits", cost.get("limits", 100.0), 0.0),
        limit_margin=_number("cost.limit_margin", cost.get("limit_margin", 0.05), 0.0),
        lqr_q=_number("lqr.q", lqr.get("q", 1.0), 0.0), lqr_qv=_number("lqr.qv", lqr.get("qv", 0.1), 0.0),
        lqr_r=_number("lqr.r", lqr.get("r", 0.1), 0.0, low_open=True),
        lqr_goal=_number("lqr.goal", lqr.get("goal", 10.0), 0.0),
        features=tuple(features), dt_clip=dt_clip)
