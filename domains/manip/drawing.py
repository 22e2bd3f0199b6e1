"""The hand scene in 3D, for the rerun recording (`log=rerun`, toil/recording.py), from MuJoCo itself.

Positions and orientations are MuJoCo's own forward kinematics of the instance's model
(`ManipDomain.model_for(params)`): qpos from the state, `mj_kinematics`, then the geoms'
and bodies' world poses, so what is drawn is what was simulated (the cylinder's actual radius
and length, its centre and tilt; the palm disc; each finger as its joint chain).

Primitives are plain dicts (no rerun import here), named after the rerun archetype that draws
them and its fields:
  {"type": "Cylinders3D", "frames": {field: (T, m, ...) per state}, "fixed": {field: value}}
`frames` change per state (logged on a timeline), `fixed` hold for the whole rollout (static).
Quaternions are (x, y, z, w) as rerun wants them (MuJoCo's are (w, x, y, z)).
"""

from __future__ import annotations

import numpy as np

from domains.manip.model import NQ, TIP_SITES

# one joint chain per finger: proximal joint, distal joint (MuJoCo bodies), tip (site)
FINGERS = (("f1_prox", "f1_dist", "f1_tip"), ("f2_prox", "f2_dist", "f2_tip"), ("f3_prox", "f3_dist", "f3_tip"))
# colours for the viewer's dark background (the MJCF's rgba, lightened where it is too dark)
CYLINDER_RGB = (60, 110, 220)
PALM_RGB = (150, 150, 165)
FINGER_RGB = (200, 200, 210)
TIP_RGB = (255, 170, 40)
GOAL_RGB = (40, 220, 60)
TABLE_RGB = (170, 140, 110)


def _xyzw(mujoco, xmat) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(xmat, float).reshape(9))
    return q[[1, 2, 3, 0]]


def scene_frames(model, states, finger_radius: float) -> dict:
    """Named primitives of the cylinder and the hand at every state (T, 55)."""
    import mujoco

    states = np.atleast_2d(np.asarray(states, float))
    T = len(states)
    data = mujoco.MjData(model)
    cyl, palm = model.geom("object"), model.geom("palm")
    chains = [[model.body(b).id for b in chain[:2]] for chain in FINGERS]
    tips = [model.site(s).id for s in TIP_SITES]
    cyl_c, cyl_q = np.empty((T, 1, 3)), np.empty((T, 1, 4))
    palm_c, palm_q = np.empty((T, 1, 3)), np.empty((T, 1, 4))
    strips = np.empty((T, len(FINGERS), 3, 3))
    tip_xyz = np.empty((T, len(tips), 3))
    for t, s in enumerate(states):
        data.qpos[:] = s[:NQ]
        mujoco.mj_kinematics(model, data)
        cyl_c[t, 0], cyl_q[t, 0] = data.geom_xpos[cyl.id], _xyzw(mujoco, data.geom_xmat[cyl.id])
        palm_c[t, 0], palm_q[t, 0] = data.geom_xpos[palm.id], _xyzw(mujoco, data.geom_xmat[palm.id])
        for f, (prox, dist) in enumerate(chains):
            strips[t, f] = data.xpos[prox], data.xpos[dist], data.site_xpos[tips[f]]
        tip_xyz[t] = data.site_xpos[tips]
    r, half = (float(v) for v in cyl.size[:2])
    pr, phalf = (float(v) for v in palm.size[:2])
    return {
        "cylinder": {"type": "Cylinders3D", "frames": {"centers": cyl_c, "quaternions": cyl_q},
                     "fixed": {"radii": [r], "lengths": [2 * half], "colors": [CYLINDER_RGB], "fill_mode": "solid",
                               "labels": ["cylinder"], "show_labels": False}},
        "palm": {"type": "Cylinders3D", "frames": {"centers": palm_c, "quaternions": palm_q},
                 "fixed": {"radii": [pr], "lengths": [2 * phalf], "colors": [PALM_RGB], "fill_mode": "solid",
                           "labels": ["palm"], "show_labels": False}},
        "fingers": {"type": "LineStrips3D", "frames": {"strips": strips},
                    "fixed": {"radii": [finger_radius], "colors": [FINGER_RGB],
                              "labels": ["finger 1", "finger 2", "finger 3 (thumb)"], "show_labels": False}},
        "fingertips": {"type": "Points3D", "frames": {"positions": tip_xyz},
                       "fixed": {"radii": [0.006], "colors": [TIP_RGB], "labels": ["tip 1", "tip 2", "tip 3"],
                                 "show_labels": False}},
    }


def world_primitives(goal, goal_tolerance: float, table_half: float) -> dict:
    """The static world: the table's outline (z = 0) and the goal with its tolerance circle."""
    h = float(table_half)
    outline = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0], [-h, -h, 0.0]])
    phi = np.linspace(0.0, 2 * np.pi, 65)
    gx, gy = (float(v) for v in goal)
    circle = np.column_stack([gx + goal_tolerance * np.cos(phi), gy + goal_tolerance * np.sin(phi),
                              np.full(len(phi), 0.001)])
    return {
        "table": {"type": "LineStrips3D", "fixed": {"strips": [outline], "radii": [0.002], "colors": [TABLE_RGB],
                                                    "labels": ["table"], "show_labels": False}},
        "goal": {"type": "Points3D", "fixed": {"positions": [[gx, gy, 0.001]], "radii": [0.006], "colors": [GOAL_RGB],
                                               "labels": ["goal"]}},
        "goal/tolerance": {"type": "LineStrips3D",
                           "fixed": {"strips": [circle], "radii": [0.001], "colors": [GOAL_RGB],
                                     "labels": [f"goal tolerance ({1e3 * goal_tolerance:g} mm)"],
                                     "show_labels": False}},
    }
