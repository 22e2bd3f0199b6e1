"""Declared config schemas: each config group's keys, with their type, range and choices, written
once, in one record per option, checked on the composed config before the run directory exists
and before any heavy import (torch, casadi, mujoco, numba, ray).

- `Schema` is a record (pydantic): unknown keys are refused, nothing is coerced (a Hydra or YAML
  value is taken as it is: a bool is no number, "3" no integer, 1.0 no integer), a float must be
  finite. A key left out is not checked here (tests build small configs; `conf/` gives every key).
- `register(group, value)` declares the record of one option of a group; which record a group's
  node uses is its discriminator: `name` (setting, algo, parallel, log) or `_target_` (domain,
  oracle, learner, detector, and a learner's or algorithm's `regressor`). The framework's own
  records are declared here; a domain's records live beside it: a package (`domains/<name>/`)
  declares the records of its `domain` and `oracle` targets in its `schema.py` as
  `SCHEMAS = {"<_target_>": Record}`, found from the target's dotted path, so toil/ names none.
  A `_target_` that declares no schema anywhere (a plug-in of the user's) is passed unchecked:
  its constructor checks its own keys.
- `validate_run_config(cfg)`: the composed config against these; the first problem as one
  `ConfigError` line naming the key, the value and what is valid (an unknown key: the nearest
  valid one). Checks a record cannot express (that an oracle serves the domain, a layout's
  geometry, what the domain offers) stay with the code that needs them.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import math
import types
from typing import Annotated, Any, Literal, Optional, Union, get_args, get_origin  # noqa: F401 (Optional: records)

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from toil.errors import ConfigError, number_range


class Schema(BaseModel):
    """A config record: unknown keys refused, values taken as they are, floats finite."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True,
                              populate_by_name=False)


class TargetNode:
    """Marks a record field holding a nested `_target_` node (a regressor): after its record passes,
    the node is checked against the record its own `_target_` names (group `regressor`)."""


# -- the types keys are declared with ---------------------------------------------------------
PositiveInt = Annotated[int, Field(ge=1)]
Count = Annotated[int, Field(ge=0)]
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]
OpenFraction = Annotated[float, Field(gt=0, lt=1)]  # strictly between 0 and 1
Level = Annotated[float, Field(ge=0, le=100)]  # a domain.disturbance level
Regressor = Annotated[dict, TargetNode]


def numbers(n: int | None = None, element=float):
    """A list of `n` numbers (any length where None) of the `element` type."""
    if n is None:
        return list[element]
    return Annotated[list[element], Field(min_length=n, max_length=n)]


# -- the registry -------------------------------------------------------------------------------
DISCRIMINATORS = {"domain": "_target_", "oracle": "_target_", "learner": "_target_", "detector": "_target_",
                  "regressor": "_target_", "algo": "name", "setting": "name", "parallel": "name", "log": "name"}
_RECORDS: dict[str, dict[str, type[Schema]]] = {group: {} for group in DISCRIMINATORS}


def register(group: str, value: str):
    """Class decorator: `cls` is the record of the `group` option whose discriminator is `value`."""

    def decorate(cls):
        _RECORDS[group][value] = cls
        return cls

    return decorate


def declared_records(target: str) -> dict[str, type[Schema]]:
    """The `SCHEMAS` a target's package declares in its `schema` module (nearest package first)."""
    parts = target.split(".")[:-2]  # the packages above the target's module
    while parts:
        name = ".".join(parts + ["schema"])
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if found:
            schemas = getattr(importlib.import_module(name), "SCHEMAS", {})
            if target in schemas:
                return schemas
        parts.pop()
    return {}


def record_for(group: str, node: dict, key: str) -> type[Schema] | None:
    """The record `node` (the `group` node at `key`) is checked against; None: a plug-in target
    that declares none. An unknown `name`: ConfigError naming the valid ones."""
    field = DISCRIMINATORS[group]
    value = node.get(field)
    records = _RECORDS[group]
    if field == "name":
        if value not in records:
            raise ConfigError(key if key == group else f"{key}.name", value,
                              f"valid options are {', '.join(sorted(records))}")
        return records[value]
    if field not in node:
        return None  # a node a test builds without its target: nothing to dispatch on
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{key}._target_", value, "expected the dotted path of a class or function")
    return records.get(value) or declared_records(value).get(value)


# -- checking -----------------------------------------------------------------------------------
def validate_node(group: str, node, key: str | None = None) -> None:
    """`node` (a plain mapping) against its `group` option's record; ConfigError on the first problem."""
    key = key or group
    if not isinstance(node, dict):
        raise ConfigError(key, node, "expected a mapping")
    record = record_for(group, node, key)
    if record is None:
        return
    validate_record(record, node, key)


def plain(value):
    """`value` as YAML would give it: tuples and arrays as lists, numpy scalars as Python ones (a
    constructor called from Python passes its arguments through a record this way)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "tolist") and hasattr(value, "dtype"):  # a numpy array or scalar
        return plain(value.tolist())
    return value


def built(record: type[Schema], config: dict, key: str) -> Schema:
    """A constructor's keyword arguments (`config`) as its checked `record` (the record's defaults
    where a key is left out): the one place its keys are checked, on the command line and in Python."""
    return validate_record(record, plain(dict(config)), key)


def checked(record: type[Schema], node, key: str) -> dict:
    """`node` (a mapping or an OmegaConf node; None: empty) checked against `record`: the keys it
    gives, as the record's types (an integer given for a float key comes back a float)."""
    from omegaconf import OmegaConf

    node = {} if node is None else OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
    return validate_record(record, node, key).model_dump(by_alias=True, exclude_unset=True)


def validate_record(record: type[Schema], node: dict, key: str) -> Schema:
    if not isinstance(node, dict):
        raise ConfigError(key, node, f"expected a mapping of {', '.join(_aliases(record))}")
    try:
        checked_node = record.model_validate(node)
    except ValidationError as exc:
        raise _config_error(record, node, key, exc.errors()[0]) from None
    for name, field in record.model_fields.items():  # nested target nodes
        alias = field.alias or name
        if _holds_target_node(field.annotation, field.metadata) and node.get(alias) is not None:
            validate_node("regressor", node[alias], f"{key}.{alias}")
    return checked_node


def validate_run_config(cfg) -> None:
    """The composed run config (an OmegaConf node or a mapping; its `hydra` node is left out)
    against the records: the top-level keys, then each group present."""
    from omegaconf import DictConfig, OmegaConf

    if isinstance(cfg, DictConfig):
        data = {}
        for k in cfg:
            if k != "hydra":
                value = cfg[k]
                data[k] = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
    else:
        data = {k: v for k, v in dict(cfg).items() if k != "hydra"}
    validate_record(RunConfig, data, "")
    for group in RUN_GROUPS:
        if data.get(group) is not None:
            validate_node(group, data[group])


def _holds_target_node(annotation, metadata=()) -> bool:
    if TargetNode in metadata:
        return True
    args = get_args(annotation)
    if get_origin(annotation) is Annotated:
        return TargetNode in args[1:] or _holds_target_node(args[0])
    return get_origin(annotation) in (Union, types.UnionType) and any(_holds_target_node(a) for a in args)


def _config_error(record, node, key: str, error: dict) -> ConfigError:
    """One pydantic error as the ConfigError a user reads: the key's full dotted name, the value
    given, and what the record declares valid there (an unknown key: the nearest valid one)."""
    if error["type"] == "value_error" and isinstance(error.get("ctx", {}).get("error"), ConfigError):
        return error["ctx"]["error"]  # a record's own check, already naming its key
    path, annotation, model, value = [], None, record, node
    for part in error["loc"]:
        if model is None or not isinstance(part, str):
            break
        fields = {f.alias or n: f for n, f in model.model_fields.items()}
        if part not in fields:
            if error["type"] == "extra_forbidden":
                return _unknown_key(".".join(filter(None, [key, *path, part])), value.get(part), list(fields))
            break
        path.append(part)
        annotation = fields[part].annotation
        value = value.get(part) if isinstance(value, dict) else None
        model = _nested_record(annotation, fields[part].metadata)
        if model is not None and not isinstance(value, dict):
            break
    full = ".".join(filter(None, [key, *path])) or key
    if error["type"] == "value_error":
        return ConfigError(full, value, str(error["ctx"]["error"]))
    if error["type"] == "missing":
        return ConfigError(full, None, "a required key is missing")
    if not path:
        return ConfigError(full, value, f"expected a mapping of {', '.join(_aliases(record))}")
    field = {f.alias or n: f for n, f in (model_of(record, path[:-1]) or record).model_fields.items()}[path[-1]]
    return ConfigError(full, value, "expected " + describe(field.annotation, tuple(field.metadata)))


def model_of(record, path):
    model = record
    for part in path:
        fields = {f.alias or n: f for n, f in model.model_fields.items()}
        model = _nested_record(fields[part].annotation, fields[part].metadata)
    return model


def _aliases(record) -> list[str]:
    return [f.alias or n for n, f in record.model_fields.items()]


def _nested_record(annotation, metadata=()):
    for arg in (annotation, *get_args(annotation)):
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg
    return None


def _unknown_key(full: str, value, valid: list[str]) -> ConfigError:
    name = full.rsplit(".", 1)[-1]
    parent = full[: -len(name) - 1]
    nearest = difflib.get_close_matches(name, valid, n=1, cutoff=0.6)
    where = f"{parent}." if parent else ""
    hint = f"did you mean {where}{nearest[0]}? " if nearest else ""
    return ConfigError(full, value, f"unknown key; {hint}valid keys{' of ' + parent if parent else ''} are "
                                    f"{', '.join(valid)}")


def describe(annotation, metadata: tuple = ()) -> str:
    """What a declared type accepts, in words (for the one-line error)."""
    origin, args = get_origin(annotation), get_args(annotation)
    if origin is Annotated:
        return describe(args[0], (*metadata, *args[1:]))
    bounds = _bounds(metadata)
    if origin in (Union, types.UnionType):
        items = [item for a in args if a is not type(None)
                 for item in (_choices(a) if get_origin(a) is Literal else [describe(a, metadata)])]
        items = ["null"] * (type(None) in args) + items
        return ", ".join(items[:-1]) + " or " + items[-1] if len(items) > 1 else items[0]
    if origin is Literal:
        return "one of " + ", ".join(_choices(annotation))
    if annotation is bool:
        return "true or false"
    if annotation is int:
        lo, hi = bounds.get("low", -math.inf), bounds.get("high", math.inf)
        lo = lo + 1 if bounds.get("low_open") else lo
        if math.isinf(hi):
            return "an integer" + ("" if math.isinf(lo) else f" >= {lo:g}")
        return f"an integer in [{lo:g}, {hi:g}]"
    if annotation is float:
        return number_range(bounds.get("low", -math.inf), bounds.get("high", math.inf),
                            bounds.get("low_open", False), bounds.get("high_open", False))
    if annotation is str:
        return "a non-empty string" if bounds.get("min_length") else "a string"
    if origin is list:
        element = describe(args[0]) if args else "values"
        lo, hi = bounds.get("min_length"), bounds.get("max_length")
        if lo is not None and lo == hi:
            return f"a list of {lo} ({element} each)"
        if lo is not None and hi is not None:
            return f"a list of {lo} to {hi} ({element} each)"
        return f"a {'non-empty ' if lo else ''}list ({element} each)"
    if annotation is dict or origin is dict:
        return "a mapping"
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return f"a mapping of {', '.join(_aliases(annotation))}"
    return str(annotation)


def _choices(literal) -> list[str]:
    return [str(a).lower() if isinstance(a, bool) else str(a) for a in get_args(literal)]


def _bounds(metadata) -> dict:
    out = {}
    for item in metadata:
        for constraint in getattr(item, "metadata", [item]):
            for attr, key, is_open in (("ge", "low", False), ("gt", "low", True), ("le", "high", False),
                                       ("lt", "high", True)):
                if getattr(constraint, attr, None) is not None:
                    out[key] = getattr(constraint, attr)
                    out[f"{key}_open"] = is_open
            for attr in ("min_length", "max_length"):
                if getattr(constraint, attr, None) is not None:
                    out[attr] = getattr(constraint, attr)
    return out


# == the framework's records ====================================================================
# -- top level ----------------------------------------------------------------------------------
RUN_GROUPS = ("domain", "setting", "algo", "learner", "detector", "oracle", "parallel", "log")


class RunConfig(Schema):
    """conf/config.yaml's own keys (and the `instances` option's, which sets them); each group
    node is checked against its option's record."""

    domain: dict = None
    setting: dict = None
    algo: dict = None
    learner: dict = None
    detector: dict = None
    oracle: dict = None
    parallel: dict = None
    log: dict = None
    seed: Count = None
    test_seed: Count = None
    n_train: PositiveInt = None
    n_test: PositiveInt = None
    n_val: PositiveInt = None
    max_steps: PositiveInt = None
    save_generator: bool = None
    resume: Optional[str] = None
    reuse_oracle_from: Union[list[str], str] = None
    inject_oracle_failures: Count = None
    train_disturbance_level: Level = None
    benchmark_algos: list[str] = None
    budget_grid: list[PositiveInt] = None
    budget_algos: list[str] = None
    budget_dagger_max_n_train: Optional[PositiveInt] = None
    ablation_rows: list[str] = None
    task: dict = None  # domain=mjcf's task file (conf/task/<name>.yaml), checked by its record (domains/mjcf/schema.py)


# -- setting ------------------------------------------------------------------------------------
@register("setting", "observable")
class ObservableSetting(Schema):
    name: Literal["observable"]


@register("setting", "partial")
class PartialSetting(Schema):
    name: Literal["partial"]
    n_samples: PositiveInt  # posterior samples per task


# -- algo ---------------------------------------------------------------------------------------
class StartRatingRecord(Schema):
    """algo.start_rating (toil/start_rating.py)."""

    tasks: Count = None
    level: Level = None
    neighbours: PositiveInt = None
    commit: bool = None


class RecoveryRecord(Schema):
    """algo.recovery (toil/recovery.py)."""

    draws: Count = None
    level: Annotated[float, Field(gt=0, le=100)] = None
    max_calls: PositiveInt = None


class AlgoRecord(Schema):
    name: str
    target: str = Field(None, alias="_target_")  # its entry point run(ctx), checked when it is looked up


class AdaptiveRecord(Schema):
    """The keys of algo.coverage=adaptive (toil/coverage.py AdaptiveOptions)."""

    target_success: OpenFraction = None
    confidence: OpenFraction = None
    max_oracle_calls: PositiveInt = None
    fresh_per_pass: Count = None
    n_certify: Optional[PositiveInt] = None
    max_certify: PositiveInt = None
    call_from: Literal["x0", "first_uncovered", "before_failure"] = None
    call_uncovered: bool = None


@register("algo", "toil")
class ToilAlgo(AlgoRecord, AdaptiveRecord):
    max_passes: Count = None
    coverage: Literal["sequential", "batched", "adaptive"] = None
    start_rating: Optional[StartRatingRecord] = None
    recovery: Optional[RecoveryRecord] = None


@register("algo", "dagger")
class DaggerAlgo(AlgoRecord):
    iterations: PositiveInt = None
    beta0: Fraction = None
    beta_decay: Fraction = None
    min_intervals: PositiveInt = None
    tasks_per_iteration: Optional[PositiveInt] = None  # null: every training task
    regressor_name: str = None
    regressor: Regressor = None


@register("algo", "supervised")
class SupervisedAlgo(AlgoRecord):
    regressor_name: str = None
    regressor: Regressor = None
    answers_from: Optional[str] = None  # a TOIL run directory whose oracle answers it is fit on


@register("algo", "nearest")
class NearestAlgo(AlgoRecord):
    """The look-up table."""

    answers_from: Optional[str] = None  # a TOIL run directory whose plans from the start it holds
register("algo", "trajopt")(type("TrajoptAlgo", (AlgoRecord,), {"__doc__": "Online trajopt: no keys."}))


@register("algo", "sb3")
class Sb3Algo(AlgoRecord):
    """algo=sb3 (toil/algorithms/sb3.py); the agent's name and its hyper-parameters (SB3's own
    constructor keys) are checked when it is built, before any training."""

    agent: str = None
    total_timesteps: PositiveInt = None
    max_wall_s: Positive = None
    max_cpu_s: Optional[Positive] = None  # null: no CPU-time budget
    n_envs: PositiveInt = None
    curve_every: PositiveInt = None
    torch_threads: PositiveInt = None
    presets: dict = None
    hyperparameters: dict = None


# -- detector -----------------------------------------------------------------------------------
Bandwidth = Union[Literal["auto", "median"], Positive]


def _candidate(value):
    from toil.domain import bandwidth_candidate

    try:
        bandwidth_candidate(value, 1.0)
    except ConfigError as exc:
        raise ValueError(exc.valid) from None
    return value


Candidate = Annotated[Union[Positive, str], AfterValidator(_candidate)]  # a number, 'median' or 'F*median'


class DetectorRecord(Schema):
    """The selection variants every detector takes (docs/architecture.md); null: the domain's
    choice (`selection_defaults`), else the paper's."""

    target: str = Field(alias="_target_")
    name: str = None
    condition_weight: Optional[Union[Positive, Annotated[list[Positive], Field(min_length=1)]]] = None  # one, or per column
    sticky: Optional[bool] = None
    progress: Optional[bool] = None
    knot_query: Optional[bool] = None
    fallback: Optional[Literal["least_score", "nearest_knot"]] = None
    identify: Optional[Literal["none", "plan", "library"]] = None


@register("detector", "toil.detectors.GaussianMMD")
class MMDDetector(DetectorRecord):
    bandwidth: Bandwidth = None
    candidates: Optional[list[Candidate]] = None


@register("detector", "toil.detectors.KNNDistance")
class KNNDetector(DetectorRecord):
    n_neighbors: PositiveInt = None


@register("detector", "toil.detectors.EnsembleDisagreement")
class EnsembleDetector(DetectorRecord):
    n_members: Annotated[int, Field(ge=2)] = None  # a disagreement needs two
    n_features: PositiveInt = None
    bandwidth: Bandwidth = None
    candidates: Optional[list[Candidate]] = None
    noise: Positive = None
    margin: Positive = None
    relative: bool = None
    random_state: Optional[int] = None


# -- learner and the regressors -------------------------------------------------------------------
class LearnerRecord(Schema):
    target: str = Field(alias="_target_")
    name: str
    feedback: bool = None
    regressor: Optional[Regressor] = None
    fit_on: Literal["knots", "tube", "sobolev", "sobolev_feedforward"] = None  # toil/controllers.py
    tube_samples: PositiveInt = None
    tube_scale: Positive = None
    tube_condition_scale: NonNegative = None


register("learner", "toil.generator.ControllerSpec")(LearnerRecord)
register("learner", "toil.controllers.ControllerSpec")(LearnerRecord)


@register("learner", "toil.controllers.controller_spec")
class MLPLearner(LearnerRecord):
    device: Annotated[str, Field(pattern=r"^(cpu|cuda(:\d+)?)$")] = None  # is CUDA there: when built


@register("regressor", "toil.learners.forest.RandomForest")
class RandomForestRecord(Schema):
    target: str = Field(alias="_target_")
    n_estimators: PositiveInt = None
    bootstrap: bool = None
    max_features: Union[Annotated[float, Field(gt=0, le=1)], Literal["sqrt", "log2"], PositiveInt] = None
    min_samples_leaf: PositiveInt = None
    max_depth: Optional[PositiveInt] = None
    random_state: Optional[int] = None


@register("regressor", "toil.learners.mlp.MLPEnsemble")
class MLPEnsembleRecord(Schema):
    target: str = Field(alias="_target_")
    n_members: PositiveInt = None
    hidden: PositiveInt = None
    depth: PositiveInt = None
    activation: Literal["tanh", "relu"] = None
    max_iter: PositiveInt = None
    learning_rate: Positive = None
    weight_decay: NonNegative = None
    random_state: Optional[int] = None
    jacobian_weight: NonNegative = None
    refit_output: bool = None
    ignore_constant: bool = None
    device: Annotated[str, Field(pattern=r"^(cpu|cuda(:\d+)?)$")] = None
    n_threads: Optional[PositiveInt] = None


# -- parallel and log -----------------------------------------------------------------------------
@register("parallel", "serial")
class SerialParallel(Schema):
    name: Literal["serial"]


@register("parallel", "processes")
class ProcessesParallel(Schema):
    name: Literal["processes"]
    n_workers: Optional[PositiveInt] = None  # null: all cores


@register("parallel", "ray")
class RayParallel(Schema):
    name: Literal["ray"]
    address: Optional[Annotated[str, Field(min_length=1)]] = None  # null: a local Ray (probed when built)
    n_workers: Optional[PositiveInt] = None


@register("log", "none")
class NoLog(Schema):
    name: Literal["none"]


@register("log", "rerun")
class RerunLog(Schema):
    name: Literal["rerun"]
    file: Annotated[str, Field(pattern=r"^.*[^/.\s]$")] = None  # a file name inside the run directory
    spawn: bool = None
    oracle_run: Optional[str] = None  # a trajopt run directory holding rollouts.npz (checked when recorded)
    fps: Positive = None
