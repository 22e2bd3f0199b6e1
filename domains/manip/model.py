"""The MuJoCo model of the hand-and-cylinder task, and batched simulation of knot sequences.

One compiled `MjModel` per cylinder instance (radius, length, centre of mass): the COM is
written as `<inertial pos>` in the XML before compiling, never by writing `body_ipos` at run
time (a body compiled with a zero offset is "simple" and later writes are silently ignored).
Compiling from the template costs about 1 ms, so models are cached per parameter vector.

The domain state is the whole simulator state: qpos (21), qvel (20) and the servo targets
ctrl (14) = 55 numbers. Warm-starting is disabled in the model, so nothing else carries over
between steps and a knot executed from a stored state is bit-identical to the same knot
inside a longer run.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path
from string import Template

import numpy as np

TEMPLATE = Path(__file__).with_name("hand_cylinder.xml")

HAND_JOINTS = ("palm_x", "palm_y", "palm_z", "palm_yaw", "palm_pitch", "palm_roll",
               "f1_spread", "f1_prox", "f1_dist", "f2_spread", "f2_prox", "f2_dist",
               "f3_prox", "f3_dist")
N_HAND = len(HAND_JOINTS)  # 14: 6 palm DOF + 8 finger joints
NQ, NV = N_HAND + 7, N_HAND + 6  # the cylinder's free joint adds 7 qpos / 6 qvel
STATE_DIM = NQ + NV + N_HAND  # qpos, qvel, ctrl
OBJ_POS = slice(N_HAND, N_HAND + 3)  # cylinder base centre in qpos
OBJ_QUAT = slice(N_HAND + 3, N_HAND + 7)
OBJ_LINVEL = slice(NQ + N_HAND, NQ + N_HAND + 3)  # cylinder linear velocity in the state
CTRL = slice(NQ + NV, STATE_DIM)
TIP_SITES = ("f1_tip", "f2_tip", "f3_tip")
# the state's columns by name: qpos (hand, cylinder base position + quaternion), qvel, servo targets
STATE_NAMES = (HAND_JOINTS + ("cyl_x", "cyl_y", "cyl_z", "cyl_qw", "cyl_qx", "cyl_qy", "cyl_qz")
               + tuple(f"d_{j}" for j in HAND_JOINTS) + ("cyl_vx", "cyl_vy", "cyl_vz", "cyl_wx", "cyl_wy", "cyl_wz")
               + tuple(f"target_{j}" for j in HAND_JOINTS))
# state columns the features copy as they are: servo targets, palm position, cylinder position
PLAIN_FEATURES = np.r_[np.arange(STATE_DIM)[CTRL], 0:3, np.arange(STATE_DIM)[OBJ_POS]]


@dataclass(frozen=True)
class HandGeometry:
    """Sizes and servo gains of the hand (lengths in metres, see docs/manip.md)."""

    prox_len: float = 0.07
    dist_len: float = 0.058
    finger_radius: float = 0.011
    mount_radius: float = 0.025
    finger_friction: float = 1.0
    table_friction: float = 0.3
    kp_slide: float = 2000.0
    f_slide: float = 60.0
    kp_wrist: float = 200.0
    f_wrist: float = 20.0
    kp_finger: float = 20.0
    f_finger: float = 4.0
    timestep: float = 0.002
    table_half: float = 0.5


def model_xml(radius: float, length: float, com, mass: float, goal, hand: HandGeometry) -> str:
    """The MJCF of one instance: the template with this cylinder and COM filled in."""
    fingers_angle = np.deg2rad(140.0)  # fingers 1 and 2 sit at +-140 deg from the thumb
    ixx = mass * (3 * radius ** 2 + length ** 2) / 12.0
    izz = mass * radius ** 2 / 2.0
    values = dict(hand.__dict__)
    values.update(radius=radius, half_length=length / 2, com_x=com[0], com_y=com[1], com_z=com[2],
                  mass=mass, ixx=ixx, izz=izz, goal_x=goal[0], goal_y=goal[1],
                  f12_x=hand.mount_radius * np.cos(fingers_angle),
                  f12_y=hand.mount_radius * np.sin(fingers_angle), f1_yaw=fingers_angle)
    return Template(TEMPLATE.read_text()).substitute({k: repr(float(v)) for k, v in values.items()})


class ModelCache:
    """Compiled models keyed by (radius, length, com): compile once, reuse (thread-safe, LRU)."""

    def __init__(self, mass: float, goal, hand: HandGeometry, max_size: int = 256):
        self.mass, self.goal, self.hand, self.max_size = float(mass), tuple(goal), hand, max_size
        self._models: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, radius: float, length: float, com, friction_scale=(1.0, 1.0)):
        """`friction_scale` (finger, table) multiplies the hand's two friction coefficients (run-time
        disturbances, domains/manip/disturbance.py); (1, 1) is the configured model itself."""
        import mujoco

        scale = tuple(float(f) for f in friction_scale)
        key = (float(radius), float(length), *map(float, com)) + (() if scale == (1.0, 1.0) else scale)
        with self._lock:
            if key in self._models:
                self._models.move_to_end(key)
                return self._models[key]
        hand = self.hand if scale == (1.0, 1.0) else replace(
            self.hand, finger_friction=self.hand.finger_friction * scale[0],
            table_friction=self.hand.table_friction * scale[1])
        model = mujoco.MjModel.from_xml_string(model_xml(radius, length, com, self.mass, self.goal, hand))
        with self._lock:
            self._models[key] = model
            while len(self._models) > self.max_size:
                self._models.popitem(last=False)
        return model


def joint_ranges(model) -> np.ndarray:
    """(14, 2) limits of the hand joints = the servo-target ranges."""
    return np.asarray(model.actuator_ctrlrange, dtype=float).copy()


def ramp_controls(start: np.ndarray, targets: np.ndarray, n_steps: np.ndarray) -> np.ndarray:
    """Servo targets per physics step: a linear ramp from each knot's start to its target."""
    segments, previous = [], np.asarray(start, float)
    for target, n in zip(np.atleast_2d(targets), n_steps):
        frac = (np.arange(1, n + 1) / n)[:, None]
        segment = previous + frac * (target - previous)
        segment[-1] = target  # exactly: the next knot (or a knot-by-knot replay from this state) starts here
        segments.append(segment)
        previous = np.asarray(target, float)
    return np.concatenate(segments) if segments else np.zeros((0, N_HAND))


class Simulator:
    """Batched open-loop execution with `mujoco.rollout` on a fixed thread pool."""

    def __init__(self, n_threads: int = 2):
        import mujoco
        from mujoco import rollout as mj_rollout

        self.n_threads = max(1, int(n_threads))
        self._mujoco = mujoco
        self._roller = mj_rollout.Rollout(nthread=self.n_threads)
        self._data = None  # one MjData per thread; every instance has the same size signature
        self._lock = threading.Lock()

    def _data_for(self, model):
        if self._data is None:
            self._data = [self._mujoco.MjData(model) for _ in range(self.n_threads)]
        return self._data

    def run(self, models: list, states: np.ndarray, controls: np.ndarray):
        """Roll out B (model, start state, per-step ctrl (B, T, 14)).

        Returns states (B, T, 55) after every step, sensor data (B, T, 12) and a (B,) flag of
        rollouts MuJoCo had to reset (a warning: NaN / instability)."""
        mujoco = self._mujoco
        states = np.atleast_2d(states)
        B, T = controls.shape[:2]
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
        init = np.zeros((B, mujoco.mj_stateSize(models[0], spec)))
        init[:, 1:1 + NQ + NV] = states[:, :NQ + NV]  # [time, qpos, qvel, ...]
        with self._lock:  # one rollout at a time on the pool; the pool itself uses every thread
            data = self._data_for(models[0])
            for d in data:  # a thread that runs nothing this time must not report old warnings
                for w in d.warning:
                    w.number = 0
            out, sensors = self._roller.rollout(models, data, init, controls)
            warned = B == 1 and any(w.number for d in data for w in d.warning)
        # MuJoCo answers an unstable step with a warning and a reset of the data (time back to
        # 0): a time that ever decreases marks that rollout; a lone rollout also reports its warnings
        reset = np.any(np.diff(out[:, :, 0], axis=1) < 0, axis=1) | warned
        full = np.concatenate([out[:, :, 1:1 + NQ + NV], controls], axis=2)
        return full, sensors, reset

    def close(self):
        self._roller.close()
