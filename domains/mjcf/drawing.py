"""Any task's model in 3D for the rerun recording (`log=rerun`), from MuJoCo's own kinematics.

Every geom of the model is drawn as its rerun archetype: boxes (Boxes3D), spheres and
ellipsoids (Ellipsoids3D), capsules (Capsules3D) and cylinders (Cylinders3D); planes and
meshes are left out. Geoms on moving bodies change per state (`frames`), the world's are
static (`world_3d`). The goal's target (its site or body term's point) is drawn per instance,
and the trace is the first goal term's site or body (else the first moving body).
Quaternions are (x, y, z, w) as rerun wants them (MuJoCo's are (w, x, y, z)).
"""

from __future__ import annotations

import mujoco
import numpy as np

TRACE = "trace"
G = mujoco.mjtGeom
KINDS = {int(G.mjGEOM_BOX): "Boxes3D", int(G.mjGEOM_SPHERE): "Ellipsoids3D", int(G.mjGEOM_ELLIPSOID): "Ellipsoids3D",
         int(G.mjGEOM_CAPSULE): "Capsules3D", int(G.mjGEOM_CYLINDER): "Cylinders3D"}


def _xyzw(xmat) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(xmat, float).reshape(9))
    return q[[1, 2, 3, 0]]


def _rgb(model, g):
    r = np.clip(model.geom_rgba[g, :3], 0.0, 1.0)
    return tuple(int(255 * max(v, 0.25)) for v in r)  # lightened for the viewer's dark background


def _groups(model, moving: bool) -> dict:
    groups = {}
    for g in range(model.ngeom):
        kind = KINDS.get(int(model.geom_type[g]))
        if kind is None or (model.geom_bodyid[g] != 0) != moving or model.geom_rgba[g, 3] == 0:
            continue
        groups.setdefault(kind, []).append(g)
    return groups


def _fields(model, data, kind, geoms) -> dict:
    """Per-state fields of one archetype's geoms."""
    pos, mats = data.geom_xpos[geoms], data.geom_xmat[geoms]
    quats = np.array([_xyzw(m) for m in mats])
    size = model.geom_size[geoms]
    if kind == "Boxes3D":
        return {"centers": pos, "quaternions": quats}
    if kind == "Ellipsoids3D":
        return {"centers": pos, "quaternions": quats}
    if kind == "Capsules3D":  # rerun's capsule starts at its translation and runs along +z
        axis = mats.reshape(-1, 3, 3)[:, :, 2]
        return {"translations": pos - size[:, 1:2] * axis, "quaternions": quats}
    return {"centers": pos, "quaternions": quats}


def _fixed(model, kind, geoms) -> dict:
    size = model.geom_size[geoms]
    colors = [_rgb(model, g) for g in geoms]
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}" for g in geoms]
    base = {"colors": colors, "labels": names, "show_labels": False}
    if kind == "Boxes3D":
        return {**base, "half_sizes": size.tolist(), "fill_mode": "solid"}
    if kind == "Ellipsoids3D":
        spheres = model.geom_type[geoms] == G.mjGEOM_SPHERE
        half = np.where(spheres[:, None], size[:, :1].repeat(3, axis=1), size)
        return {**base, "half_sizes": half.tolist(), "fill_mode": "solid"}
    if kind == "Capsules3D":
        return {**base, "lengths": (2 * size[:, 1]).tolist(), "radii": size[:, 0].tolist()}
    return {**base, "lengths": (2 * size[:, 1]).tolist(), "radii": size[:, 0].tolist(), "fill_mode": "solid"}


def _trace_point(sim, data) -> np.ndarray:
    for term, i, col, _ in sim._terms:
        i = i[0] if term.relative_to is not None else i
        if term.kind == "site_pos":
            return data.site_xpos[i].copy()
        if term.kind == "body_pos":
            return data.xpos[i].copy()
    moving = [b for b in range(1, sim.model.nbody) if sim.model.body_jntnum[b] > 0]
    return data.xpos[moving[-1] if moving else 0].copy()


def scene_3d(sim, states: np.ndarray, params: np.ndarray) -> dict:
    model = sim.work
    sim.apply(model, params)
    data = mujoco.MjData(model)
    groups = _groups(model, moving=True)
    frames = {kind: {} for kind in groups}
    trace = np.empty((len(states), 1, 3))
    for t, x in enumerate(states):
        data.qpos[:] = x[:sim.nq]
        mujoco.mj_kinematics(model, data)
        for kind, geoms in groups.items():
            for key, value in _fields(model, data, kind, geoms).items():
                frames[kind].setdefault(key, []).append(value)
        trace[t, 0] = _trace_point(sim, data)
    scene = {f"model/{kind}": {"type": kind, "frames": {k: np.array(v) for k, v in frames[kind].items()},
                               "fixed": _fixed(model, kind, geoms)} for kind, geoms in groups.items()}
    scene[TRACE] = {"type": "Points3D", "frames": {"positions": trace},
                    "fixed": {"radii": [0.01], "colors": [(255, 170, 40)], "labels": ["trace"], "show_labels": False}}
    goal = sim.goal_target(params)
    if any(term.target == "goal" for term, *_ in sim._terms):
        scene["goal"] = {"type": "Points3D", "frames": {"positions": np.repeat(goal[None, None], len(states), axis=0)},
                         "fixed": {"radii": [0.015], "colors": [(40, 220, 60)], "labels": ["goal"]}}
    return scene


def world_3d(sim, params) -> dict:
    model = sim.work
    sim.apply(model, params)
    data = mujoco.MjData(model)
    data.qpos[:] = sim.x0[:sim.nq]
    mujoco.mj_kinematics(model, data)
    world = {}
    for kind, geoms in _groups(model, moving=False).items():
        fields = _fields(model, data, kind, geoms)
        world[f"world/{kind}"] = {"type": kind, "fixed": {**_fixed(model, kind, geoms),
                                                          **{k: v.tolist() for k, v in fields.items()}}}
    start = _trace_point(sim, data)
    world["start"] = {"type": "Points3D", "fixed": {"positions": [start.tolist()], "radii": [0.01],
                                                    "colors": [(230, 230, 230)], "labels": ["start"]}}
    return world
