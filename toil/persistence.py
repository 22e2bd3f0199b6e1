"""Saving and loading a trained generator without executing code from the file.

The file is a numpy `.npz` of plain arrays (loaded with `allow_pickle=False`) plus one
JSON string: format name and version, the learner spec, and a SHA-256 of every array,
so a truncated, tampered or incompatible file fails with a clear `GeneratorFileError`.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from toil.errors import GeneratorFileError
from toil.generator import ControllerSpec, FeatureScaler, LocalController, TrajectoryGenerator
from toil.learners.forest import RandomForest
from toil.oracle_store import _jsonable, atomic_write_bytes
from toil.types import Trajectory

FORMAT = "toil-generator"
FORMAT_VERSION = 1
_FOREST_KEYS = ("feature", "threshold", "left", "right", "value", "depth")


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _regressor_meta(regressor):
    if regressor is None:
        return None
    if isinstance(regressor, RandomForest):
        return {"kind": "random_forest", "params": regressor.get_params(), "n_outputs": regressor.n_outputs_,
                "n_features": regressor.n_features_in_}
    raise TypeError(f"cannot save a regressor of type {type(regressor).__name__}")


def save_generator(generator: TrajectoryGenerator, path):
    arrays = {"scaler_mean": generator.scaler.mean_, "scaler_scale": generator.scaler.scale_}
    controllers = []
    for k, c in enumerate(generator.controllers):
        t = c.trajectory
        for name in ("states", "controls", "durations", "params", "condition"):
            arrays[f"c{k}_{name}"] = getattr(t, name)
        arrays[f"c{k}_features"] = c.features
        if c.gains is not None:
            arrays[f"c{k}_gains"] = c.gains
        if c.regressor is not None:
            for key in _FOREST_KEYS:
                arrays[f"c{k}_forest_{key}"] = c.regressor.arrays_[key]
        controllers.append({"regressor": _regressor_meta(c.regressor), "has_gains": c.gains is not None,
                            "feedback_params": list(c.feedback_params), "origin": c.origin})
    spec = generator.spec
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "domain": generator.domain.name,
            "bandwidth": generator.bandwidth, "feedback_params": list(generator.feedback_params),
            "spec": {"name": spec.name, "feedback": spec.feedback,
                     "regressor": None if spec.regressor is None else
                     {"kind": "random_forest", "params": spec.regressor.get_params()}},
            "controllers": controllers, "sha256": _digest(arrays)}
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(_jsonable(meta))), **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_generator(path, domain) -> TrajectoryGenerator:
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
    if meta.get("version") != FORMAT_VERSION:
        raise GeneratorFileError(f"{path}: generator format version {meta.get('version')!r}; this TOIL "
                                 f"reads version {FORMAT_VERSION} only, retrain with this version")
    if meta.get("sha256") != _digest(arrays):
        raise GeneratorFileError(f"{path}: checksum mismatch, the file was modified after it was saved")
    if meta.get("domain") != domain.name:
        raise GeneratorFileError(f"{path}: trained for domain {meta.get('domain')!r}, not {domain.name!r}")
    try:
        return _rebuild(meta, arrays, domain)
    except (KeyError, ValueError, TypeError) as exc:
        raise GeneratorFileError(f"{path}: inconsistent generator contents ({exc})")


def _rebuild(meta, arrays, domain) -> TrajectoryGenerator:
    scaler = FeatureScaler()
    scaler.mean_, scaler.scale_ = arrays["scaler_mean"], arrays["scaler_scale"]
    spec_meta = meta["spec"]
    prototype = RandomForest(**spec_meta["regressor"]["params"]) if spec_meta["regressor"] else None
    spec = ControllerSpec(name=spec_meta["name"], regressor=prototype, feedback=spec_meta["feedback"])
    generator = TrajectoryGenerator(domain, scaler, meta["bandwidth"], spec, tuple(meta["feedback_params"]))
    for k, cm in enumerate(meta["controllers"]):
        traj = Trajectory(**{n: arrays[f"c{k}_{n}"] for n in
                             ("states", "controls", "durations", "params", "condition")})
        regressor = None
        if cm["regressor"] is not None:
            if cm["regressor"]["kind"] != "random_forest":
                raise ValueError(f"unknown regressor kind {cm['regressor']['kind']!r}")
            regressor = RandomForest(**cm["regressor"]["params"])
            regressor.arrays_ = {key: arrays[f"c{k}_forest_{key}"] for key in _FOREST_KEYS}
            regressor.n_outputs_ = cm["regressor"]["n_outputs"]
            regressor.n_features_in_ = cm["regressor"]["n_features"]
        generator.add(LocalController(
            trajectory=traj, features=arrays[f"c{k}_features"],
            gains=arrays[f"c{k}_gains"] if cm["has_gains"] else None, regressor=regressor,
            feedback_params=tuple(cm["feedback_params"]), origin=cm["origin"]))
    return generator
