"""Fingertip forward kinematics of the hand with pytorch-kinematics (issue 5 item 6).

`FingertipKinematics` gives the world positions of the three fingertip sites (`TIP_SITES`) for
a batch of hand configurations (the first 14 qpos). The fingers come from pytorch-kinematics
(pk): one `SerialChain` per fingertip, rooted at the palm. pk cannot take the palm itself (it
rejects bodies with more than one joint, and the palm carries six: three slides and the yaw,
pitch and roll hinges), so the palm's joints are read from the compiled MuJoCo model and
composed here, in MuJoCo's order (each joint acts in the frame the ones before it left).

Why two evaluations of the same chain:
- `tip_positions_torch`: pk's batched torch FK (differentiable; the chains are what IK or
  Jacobians would use). It costs 0.5-0.8 ms per call even for one configuration,
  more than a whole TOIL control step, and `ManipDomain.features` lies on that per-step path.
- `tip_positions`: the same chain in numpy, for the hot path. At construction every step of
  every chain (the 4x4 fixed offset pk's FK multiplies, float32-rounded as pk parsed it, the
  joint axis and type) is copied out once, the palm's six steps are put in front of each
  finger's and the tip site's offset folded into the last; a call then costs a handful of
  numpy operations vectorised over the batch (20-30 us for one configuration). It equals
  pk's torch FK to rounding, and both equal MuJoCo's own site positions to about 1e-8 m
  (tests/test_manip_kinematics.py; errors and timings in docs/manip.md).

pytorch-kinematics imports matplotlib.pyplot (about 2 s), so it is imported only here and this
module only when fingertip kinematics are built (`ManipDomain(fingertip_features=True)`).
"""

from __future__ import annotations

import numpy as np

from domains.manip.model import TIP_SITES

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2  # pk's joint type indices (pk.frame.Joint.TYPES)


def import_pk():
    """pytorch_kinematics, with its MJCF joint-type map made usable with mujoco >= 3.12.

    pk 0.10 keys `mjcf.JOINT_TYPE_MAP` by mujoco enum objects and looks it up with the
    `np.int32` that `MjModel.joint(...).type[0]` returns now (`KeyError: np.int32(3)`);
    integer keys match both. Rebuilding it is idempotent."""
    import pytorch_kinematics as pk
    from pytorch_kinematics import mjcf

    mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in mjcf.JOINT_TYPE_MAP.items()}
    return pk


def _translation(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _quat_matrix(q) -> np.ndarray:
    """4x4 rotation of a MuJoCo quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return T


def step_terms(offset: np.ndarray, axis: np.ndarray, kind: int) -> np.ndarray:
    """(4, 4, 4) matrices M with offset @ joint(theta) = M0 + sin(theta) M1 + (1 - cos(theta)) M2 + theta M3.

    Rodrigues: a rotation about the unit axis a is I + sin K + (1 - cos) K^2 with K = [a]x; a
    slide is I + theta [0 a; 0 0]. So one step of any kind is linear in (1, sin, 1 - cos, theta)
    and a whole batch of steps is one matrix product."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    terms = np.zeros((4, 4, 4))
    terms[0] = np.eye(4)
    if kind == REVOLUTE:
        K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        terms[1, :3, :3], terms[2, :3, :3] = K, K @ K
    elif kind == PRISMATIC:
        terms[3, :3, 3] = a
    elif kind != FIXED:
        raise ValueError(f"unknown joint kind {kind}")
    return offset @ terms


class FingertipKinematics:
    """World positions of the fingertip sites from hand configurations q_hand (..., 14).

    Built from a hand-and-cylinder MJCF string (an instance's `model_xml`; the hand does not
    depend on the cylinder). `dtype` is the torch dtype of the pk chains (float64 default).
    """

    def __init__(self, xml: str, tip_sites=TIP_SITES, palm: str = "palm", dtype=None):
        import mujoco
        import torch

        pk = import_pk()
        self.dtype = dtype or torch.float64
        self.tip_sites = tuple(tip_sites)
        model = mujoco.MjModel.from_xml_string(xml)
        self.palm_steps, self.palm_end = self._palm_steps(model, palm)
        tree = pk.build_chain_from_mjcf(xml, body=palm)
        # each SerialChain is built from the float32 tree first, then cast: pk cannot build one in float64
        self.chains = [pk.SerialChain(tree, site).to(dtype=self.dtype) for site in self.tip_sites]
        names = [chain.get_joint_parameter_names() for chain in self.chains]
        for name in sum(names, []):
            # pk's frame after a hinge at anchor p is Trans(p) R, MuJoCo's Trans(p) R Trans(-p)
            if np.any(model.joint(name).pos != 0.0):
                raise ValueError(f"finger joint {name} has an anchor off its body origin: pk's chain misplaces it")
        self.chain_qpos = [np.array([self._qpos_index(model, n) for n in chain_names]) for chain_names in names]
        self.terms_, self.qpos_index_ = self._fused_steps()
        self._to_torch()

    # -- construction -------------------------------------------------------------------------
    @staticmethod
    def _qpos_index(model, joint: str) -> int:
        """The qpos address of a hinge or slide; pk ignores a joint's `ref`, so it must be 0."""
        adr = int(model.joint(joint).qposadr[0])
        if model.qpos0[adr] != 0.0:
            raise ValueError(f"joint {joint} has ref {model.qpos0[adr]}: pk's chains assume 0")
        return adr

    @classmethod
    def _palm_steps(cls, model, palm: str):
        """The palm's own joints as steps (offset before the joint, axis, kind, qpos index):
        world <- palm body frame <- joint 1 <- ... <- joint n, MuJoCo's order; and the offset
        after the last joint (to the body frame the pk chains start from).

        A hinge turns about its anchor p: Trans(p) R Trans(-p); the Trans(-p) joins the next
        step's offset."""
        import mujoco

        body = model.body(palm)
        if int(body.parentid[0]) != 0:
            raise ValueError(f"body {palm} must be a child of the world body")
        kinds = {int(mujoco.mjtJoint.mjJNT_HINGE): REVOLUTE, int(mujoco.mjtJoint.mjJNT_SLIDE): PRISMATIC}
        pending, steps = _translation(body.pos) @ _quat_matrix(body.quat), []
        for j in range(int(body.jntadr[0]), int(body.jntadr[0] + body.jntnum[0])):
            kind = kinds.get(int(model.jnt_type[j]))
            if kind is None:
                raise ValueError(f"palm joint {model.joint(j).name}: only hinges and slides are supported")
            anchor = model.jnt_pos[j] if kind == REVOLUTE else np.zeros(3)
            axis = model.jnt_axis[j] / np.linalg.norm(model.jnt_axis[j])
            steps.append((pending @ _translation(anchor), axis, kind, cls._qpos_index(model, model.joint(j).name)))
            pending = _translation(-anchor)
        return steps, pending

    def _chain_steps(self, chain, qpos):
        """A pk serial chain's frames as steps, fixed frames merged into the next joint's offset;
        and the offset after the last joint (to the tip site)."""
        parents = chain._direct_parent_idx.cpu().numpy()
        if not np.array_equal(parents, np.arange(len(parents)) - 1):
            raise ValueError("expected a serial chain with its frames in order")
        static = chain._static_offsets.cpu().numpy().astype(float)  # exactly what pk's FK multiplies
        axes = chain.axes.cpu().numpy().astype(float)
        kinds = chain.joint_type_indices.cpu().numpy()
        joints = chain.joint_indices.cpu().numpy()
        steps, pending = [], np.eye(4)
        for f in range(len(parents)):
            pending = pending @ static[f]
            if kinds[f] != FIXED:
                steps.append((pending, axes[joints[f]], int(kinds[f]), int(qpos[joints[f]])))
                pending = np.eye(4)
        return steps, pending

    def _fused_steps(self):
        """(F, N, 4, 16) step terms and (F, N) qpos indices: the palm's steps, then the finger's,
        per fingertip, padded with fixed identity steps to one length, the tip offset folded in."""
        rows = []
        for chain, qpos in zip(self.chains, self.chain_qpos):
            finger, tip = self._chain_steps(chain, qpos)
            (offset, *joint), *rest = finger  # the chain starts at the palm body frame: palm_end leads there
            steps = self.palm_steps + [(self.palm_end @ offset, *joint)] + rest
            rows.append(([step_terms(o, a, k) for o, a, k, _ in steps], [i for *_, i in steps], tip))
        n = max(len(index) for _, index, _ in rows)
        pad = step_terms(np.eye(4), (0.0, 0.0, 1.0), FIXED)
        terms, indices = [], []
        for mats, index, tip in rows:
            mats = mats + [pad] * (n - len(mats))
            mats[-1] = mats[-1] @ tip  # the tip's fixed offset after the last step (linear in the terms)
            terms.append(np.stack(mats))
            indices.append(index + [0] * (n - len(index)))  # a fixed step ignores its angle
        terms = np.stack(terms)  # (F, N, 4 terms, 4, 4)
        return np.ascontiguousarray(terms.reshape(*terms.shape[:3], 16)), np.array(indices)

    def _to_torch(self):
        import torch

        def t(a):
            return torch.as_tensor(np.asarray(a), dtype=self.dtype)

        self.palm_torch_ = (t([o for o, *_ in self.palm_steps]), t([a for _, a, _, _ in self.palm_steps]),
                            torch.as_tensor([k == REVOLUTE for _, _, k, _ in self.palm_steps]),
                            torch.as_tensor([i for *_, i in self.palm_steps]), t(self.palm_end))
        self.chain_qpos_torch_ = [torch.as_tensor(i) for i in self.chain_qpos]

    # -- numpy forward kinematics (the hot path) ------------------------------------------------
    def tip_positions(self, q_hand) -> np.ndarray:
        """(B, 3, 3) world positions of the fingertip sites (row f = tip f's xyz), numpy.

        Each step's transform is its terms times (1, sin, 1 - cos, theta); the tip is then the
        origin of the last step carried back through the others (matrix-vector products)."""
        theta = np.atleast_2d(np.asarray(q_hand, float))[:, self.qpos_index_]  # (B, F, N)
        coefs = np.stack([np.ones_like(theta), np.sin(theta), 1.0 - np.cos(theta), theta], axis=-1)
        local = (coefs[..., None, :] @ self.terms_).reshape(theta.shape + (4, 4))
        p = local[:, :, -1, :, 3:]
        for k in range(local.shape[2] - 2, -1, -1):
            p = local[:, :, k] @ p
        return p[:, :, :3, 0]

    # -- torch forward kinematics (pk) -------------------------------------------------------------
    def palm_frames_torch(self, q):
        """(B, 4, 4) world transforms of the frame the pk chains start from (q: (B, n) tensor)."""
        import torch
        from pytorch_kinematics.transforms.rotation_conversions import (axis_and_angle_to_matrix_44,
                                                                         axis_and_d_to_pris_matrix)

        offsets, axes, revolute, qidx, end = self.palm_torch_
        theta, axes = q[:, qidx], axes.expand(len(q), -1, -1)
        joints = torch.where(revolute[None, :, None, None], axis_and_angle_to_matrix_44(axes, theta),
                             axis_and_d_to_pris_matrix(axes, theta))
        local = offsets @ joints
        T = local[:, 0]
        for k in range(1, local.shape[1]):
            T = T @ local[:, k]
        return T @ end

    def tip_positions_torch(self, q_hand):
        """(B, 3, 3) world positions of the fingertip sites with pk's batched FK (torch)."""
        import torch

        q = torch.atleast_2d(torch.as_tensor(q_hand, dtype=self.dtype))
        palm = self.palm_frames_torch(q)
        tips = [(palm @ chain.forward_kinematics(q[:, idx]).get_matrix())[:, :3, 3]
                for chain, idx in zip(self.chains, self.chain_qpos_torch_)]
        return torch.stack(tips, dim=1)
