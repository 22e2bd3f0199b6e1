"""Saving and loading a trained generator without executing code from the file.

The file is a numpy `.npz` of plain arrays (loaded with `allow_pickle=False`) plus one
JSON string: format name and version, the learner spec, the detector (by name, from a
fixed list: nothing named in a file is imported), and a SHA-256 of every array, so a
truncated, tampered or incompatible file fails with a clear `GeneratorFileError`.
Regressors are stored as their arrays: a forest's flattened trees, an MLP ensemble's
weights; so are the ensemble detector's fitted members (`c{k}_detector_*`). Version 1 files
(MMD only, no MLP) still load.

What is saved is a generator's data: its `ControllerSet`, its `SelectionRule`, its
recovery plans (toil/recovery.py; whole `Trajectory` arrays `r{j}_*`) and its start rating
(toil/start_rating.py; arrays `start_rating_*`)
(`TrajectoryGenerator.save` / `.load` call `save_controller_set` / `load_controller_set`);
this module imports those two and never the generator, whose policy path is chosen again on load.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from toil.detectors import DETECTORS, StackedEnsemble, detector_kind
from toil.errors import GeneratorFileError
from toil.controllers import ControllerSet, ControllerSpec, FeatureScaler, LocalController
from toil.learners.forest import RandomForest
from toil.learners.mlp import MLPEnsemble
from toil.oracle_store import _jsonable, arrays_digest, atomic_write_bytes
from toil.selection import SelectionRule
from toil.start_rating import StartRating
from toil.types import Trajectory

FORMAT = "toil-generator"
FORMAT_VERSION = 2
# version 3: a file whose selection rule identifies the plan online (`identify`); a reader of
# versions 1-2 would fly it with the rule it knows, so it must refuse the file instead
IDENTIFY_VERSION = 3
# version 4: a file with recovery plans (`r{j}_*`, toil/recovery.py); a reader of versions 1-3
# would fly it without them, so it must refuse the file instead
RECOVERY_VERSION = 4
# version 5: a file with a start rating (`start_rating_*`, toil/start_rating.py); a reader of
# versions 1-4 would start every episode on its rule's own pick, so it must refuse the file instead
START_RATING_VERSION = 5
READABLE_VERSIONS = (1, 2, 3, 4, 5)
_TRAJECTORY_FIELDS = ("states", "controls", "durations", "params", "condition")
_FOREST_KEYS = ("feature", "threshold", "left", "right", "value", "depth")
REGRESSORS = {"random_forest": RandomForest, "mlp_ensemble": MLPEnsemble}
_SPEC_FIELDS = ("name", "feedback", "fit_on", "tube_samples", "tube_scale", "tube_condition_scale")


def _regressor_kind(regressor) -> str:
    for kind, cls in REGRESSORS.items():
        if type(regressor) is cls:
            return kind
    raise TypeError(f"cannot save a regressor of type {type(regressor).__name__}")


def _regressor_meta(regressor):
    if regressor is None:
        return None
    return {"kind": _regressor_kind(regressor), "params": regressor.get_params(),
            "n_outputs": regressor.n_outputs_, "n_features": regressor.n_features_in_}


def _regressor_arrays(regressor) -> dict[str, np.ndarray]:
    if isinstance(regressor, RandomForest):
        return {f"forest_{key}": regressor.arrays_[key] for key in _FOREST_KEYS}
    return {f"mlp_{key}": a for key, a in regressor.to_arrays().items()}


def _rebuild_regressor(cm, arrays, k):
    kind = cm["kind"]
    if kind not in REGRESSORS:
        raise ValueError(f"unknown regressor kind {kind!r}")
    regressor = REGRESSORS[kind](**cm["params"])
    if kind == "random_forest":
        regressor.arrays_ = {key: arrays[f"c{k}_forest_{key}"] for key in _FOREST_KEYS}
        regressor.n_outputs_ = cm["n_outputs"]
        regressor.n_features_in_ = cm["n_features"]
        return regressor
    prefix = f"c{k}_mlp_"
    return regressor.set_arrays({key[len(prefix):]: a for key, a in arrays.items() if key.startswith(prefix)},
                                cm["n_outputs"])


class SavedGenerator(NamedTuple):
    """What a generator file holds: the controller set, the selection rule, the recovery plans,
    the start rating (None: none)."""

    controller_set: ControllerSet
    rule: SelectionRule
    recovery: tuple
    start_rating: StartRating | None = None


def save_controller_set(cset: ControllerSet, rule: SelectionRule, path, recovery=(),
                        start_rating: StartRating | None = None):
    arrays = {"scaler_mean": cset.scaler.mean_, "scaler_scale": cset.scaler.scale_}
    for j, plan in enumerate(recovery):
        for name in _TRAJECTORY_FIELDS:
            arrays[f"r{j}_{name}"] = getattr(plan, name)
    if start_rating is not None:
        arrays.update({f"start_rating_{k}": a for k, a in start_rating.to_arrays().items()})
    # a detector with fitted state of its own per controller (the ensemble's members)
    detector_arrays = cset.selector.member_arrays if cset.controllers and isinstance(
        cset.selector, StackedEnsemble) else None
    controllers = []
    for k, c in enumerate(cset.controllers):
        t = c.trajectory
        for name in _TRAJECTORY_FIELDS:
            arrays[f"c{k}_{name}"] = getattr(t, name)
        arrays[f"c{k}_features"] = c.features
        if c.gains is not None:
            arrays[f"c{k}_gains"] = c.gains
        if c.regressor is not None:
            for key, a in _regressor_arrays(c.regressor).items():
                arrays[f"c{k}_{key}"] = a
        if detector_arrays is not None:
            for key, a in detector_arrays(k).items():
                arrays[f"c{k}_detector_{key}"] = a
        controllers.append({"regressor": _regressor_meta(c.regressor), "has_gains": c.gains is not None,
                            "feedback_params": list(c.feedback_params), "origin": c.origin})
    spec = cset.spec
    version = START_RATING_VERSION if start_rating is not None else RECOVERY_VERSION if recovery else \
        FORMAT_VERSION if rule.identify == "none" else IDENTIFY_VERSION
    meta = {"format": FORMAT, "version": version, "domain": cset.domain.name, "recovery_plans": len(recovery),
            "bandwidth": cset.bandwidth, "feedback_params": list(cset.feedback_params),
            "detector": {"kind": detector_kind(cset.detector), "params": cset.detector.get_params()},
            "selection": {"sticky": rule.sticky, "progress": rule.progress,
                          "knot_query": rule.knot_query, "fallback": rule.fallback, "identify": rule.identify},
            "spec": {**{f: getattr(spec, f) for f in _SPEC_FIELDS},
                     "regressor": None if spec.regressor is None else
                     {"kind": _regressor_kind(spec.regressor), "params": spec.regressor.get_params()}},
            "controllers": controllers, "sha256": arrays_digest(arrays)}
    if start_rating is not None:
        meta["start_rating"] = start_rating.meta()
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(_jsonable(meta))), **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_controller_set(path, domain) -> SavedGenerator:
    path = Path(path)
    if not path.is_file():
        raise GeneratorFileError(f"{path}: no such generator file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise GeneratorFileError(f"{path}: not a readable generator file (truncated or corrupt: {exc})")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except (KeyError, json.JSONDecodeError) as exc:
        raise GeneratorFileError(f"{path}: missing or unreadable metadata ({exc})")
    if meta.get("format") != FORMAT:
        raise GeneratorFileError(f"{path}: not a TOIL generator (format={meta.get('format')!r})")
    if meta.get("version") not in READABLE_VERSIONS:
        raise GeneratorFileError(f"{path}: generator format version {meta.get('version')!r}; this TOIL "
                                 f"reads versions {READABLE_VERSIONS} only, retrain with this version")
    if meta.get("sha256") != arrays_digest(arrays):
        raise GeneratorFileError(f"{path}: checksum mismatch, the file was modified after it was saved")
    if meta.get("domain") != domain.name:
        raise GeneratorFileError(f"{path}: trained for domain {meta.get('domain')!r}, not {domain.name!r}")
    try:
        return _rebuild(meta, arrays, domain)
    except (KeyError, ValueError, TypeError) as exc:
        raise GeneratorFileError(f"{path}: inconsistent generator contents ({exc})")


def _rebuild(meta, arrays, domain) -> SavedGenerator:
    scaler = FeatureScaler()
    scaler.mean_, scaler.scale_ = arrays["scaler_mean"], arrays["scaler_scale"]
    spec_meta = meta["spec"]
    reg_meta = spec_meta["regressor"]
    if reg_meta and reg_meta.get("kind", "random_forest") not in REGRESSORS:
        raise ValueError(f"unknown regressor kind {reg_meta['kind']!r}")
    prototype = REGRESSORS[reg_meta.get("kind", "random_forest")](**reg_meta["params"]) if reg_meta else None
    spec = ControllerSpec(**{f: spec_meta[f] for f in _SPEC_FIELDS if f in spec_meta}, regressor=prototype)
    det_meta = meta.get("detector") or {"kind": "mmd", "params": {"bandwidth": meta["bandwidth"]}}  # version 1
    if det_meta["kind"] not in DETECTORS:
        raise ValueError(f"unknown detector kind {det_meta['kind']!r}")
    unknown = set(det_meta["params"]) - set(DETECTORS[det_meta["kind"]]._get_param_names())
    if unknown:  # the ensemble detector's MLP members (before its randomized-prior members)
        raise ValueError(f"detector {det_meta['kind']!r} parameters {sorted(unknown)} are no longer known "
                         "(a generator saved with an earlier version of it): train it again")
    # (the ensemble's saved members are for readers of the file: its closed-form fit is redone here)
    detector = DETECTORS[det_meta["kind"]](**det_meta["params"])
    selection = meta.get("selection") or {}  # absent: the paper's rule
    fallback = str(selection.get("fallback", "least_score"))
    if fallback not in SelectionRule.FALLBACKS:
        raise ValueError(f"unknown selection fallback {fallback!r}")
    identify = str(selection.get("identify", "none"))  # absent (older files): none
    if identify not in SelectionRule.IDENTIFY:
        raise ValueError(f"unknown selection identify {identify!r}")
    rule = SelectionRule(**{k: bool(v) for k, v in selection.items() if k in ("sticky", "progress", "knot_query")},
                         fallback=fallback, identify=identify)
    cset = ControllerSet(domain, scaler, spec, tuple(meta["feedback_params"]), detector=detector)
    for k, cm in enumerate(meta["controllers"]):
        traj = Trajectory(**{n: arrays[f"c{k}_{n}"] for n in _TRAJECTORY_FIELDS})
        regressor = None if cm["regressor"] is None else _rebuild_regressor(cm["regressor"], arrays, k)
        cset.add(LocalController(
            trajectory=traj, features=arrays[f"c{k}_features"],
            gains=arrays[f"c{k}_gains"] if cm["has_gains"] else None, regressor=regressor,
            feedback_params=tuple(cm["feedback_params"]), origin=cm["origin"]))
    recovery = tuple(Trajectory(**{n: arrays[f"r{j}_{n}"] for n in _TRAJECTORY_FIELDS})
                     for j in range(int(meta.get("recovery_plans", 0))))  # absent (older files): none
    rating_meta = meta.get("start_rating")  # absent (older files): none
    rating = None if rating_meta is None else StartRating.from_arrays(
        {k: arrays[f"start_rating_{k}"] for k in ("candidates", "conditions", "success", "plan_conditions")},
        rating_meta)
    if rating is not None and (rating.candidates.min() < 0 or rating.candidates.max() >= len(cset.controllers)):
        raise ValueError(f"start rating names controllers {rating.candidates.tolist()} of {len(cset.controllers)}")
    return SavedGenerator(cset, rule, recovery, rating)
