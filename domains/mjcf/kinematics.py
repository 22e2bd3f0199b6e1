"""World positions of a task's feature sites and bodies with pytorch-kinematics (pk), batched.

`SiteKinematics(model_file, names, sim)` builds pk's chain from the same MJCF the simulator
loads (MuJoCo's own `MjSpec.to_xml()` of it, so `<include>`s are resolved) and one
`SerialChain` per named site or body. Two evaluations of each chain:
- `positions_torch`: pk's batched torch FK (differentiable);
- `positions`: the same chain in numpy for the per-step path: every step of every chain (pk's
  fixed offset, float32-rounded as pk parsed it, the joint's axis and type) is copied out once
  and a call is a few numpy products over the batch (pk's torch FK costs about a millisecond).
Both equal MuJoCo's own positions to float32 rounding (tests/test_mjcf.py). pk 0.10's MJCF
joint-type map needs `domains.manip.kinematics.import_pk`'s repair with mujoco >= 3.12; its
parser refuses a body with several joints and misplaces a joint anchored off its body's origin
or with a `ref`, so those are refused here with the element named.
"""

from __future__ import annotations

import numpy as np

from domains.manip.kinematics import FIXED, import_pk, step_terms
from toil.errors import ConfigError


class SiteKinematics:
    def __init__(self, model_file, names, sim):
        import mujoco
        import torch

        pk = import_pk()
        model = sim.model
        self.names = tuple(names)
        self.nq = sim.nq
        for b in range(model.nbody):
            if model.body_jntnum[b] > 1:
                raise ConfigError("domain.task.features", list(names),
                                  f"pytorch-kinematics cannot parse body {model.body(b).name} (several joints)")
        for j in range(model.njnt):
            if np.any(model.jnt_pos[j] != 0.0) or model.qpos0[model.jnt_qposadr[j]] != 0.0:
                raise ConfigError("domain.task.features", list(names),
                                  f"joint {model.joint(j).name} has an anchor off its body origin or a ref: "
                                  "pytorch-kinematics' chain would misplace it")
        xml = mujoco.MjSpec.from_file(str(model_file)).to_xml()
        tree = pk.build_chain_from_mjcf(xml)
        frames = set(tree.get_frame_names(exclude_fixed=False))
        for name in self.names:
            if name not in frames:
                raise ConfigError("domain.task.features", name, "is not a site or body of the model")
        self.dtype = torch.float64
        self.chains = [pk.SerialChain(tree, name).to(dtype=self.dtype) for name in self.names]
        self.chain_qpos = [np.array([int(model.joint(n).qposadr[0]) for n in c.get_joint_parameter_names()], int)
                           for c in self.chains]
        self.terms_, self.index_ = self._fused_steps()

    def _steps(self, chain, qpos):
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
        rows = []
        for chain, qpos in zip(self.chains, self.chain_qpos):
            steps, end = self._steps(chain, qpos)
            if not steps:
                steps = [(np.eye(4), (0.0, 0.0, 1.0), FIXED, 0)]
            rows.append(([step_terms(o, a, k) for o, a, k, _ in steps], [i for *_, i in steps], end))
        n = max(len(index) for _, index, _ in rows)
        pad = step_terms(np.eye(4), (0.0, 0.0, 1.0), FIXED)
        terms, indices = [], []
        for mats, index, end in rows:
            mats = mats + [pad] * (n - len(mats))
            mats[-1] = mats[-1] @ end
            terms.append(np.stack(mats))
            indices.append(index + [0] * (n - len(index)))
        terms = np.stack(terms)
        return np.ascontiguousarray(terms.reshape(*terms.shape[:3], 16)), np.array(indices)

    def positions(self, qpos) -> np.ndarray:
        """(B, F, 3) world positions of the named frames from qpos (B, nq), numpy."""
        theta = np.atleast_2d(np.asarray(qpos, float))[:, self.index_]  # (B, F, N)
        coefs = np.stack([np.ones_like(theta), np.sin(theta), 1.0 - np.cos(theta), theta], axis=-1)
        local = (coefs[..., None, :] @ self.terms_).reshape(theta.shape + (4, 4))
        p = local[:, :, -1, :, 3:]
        for k in range(local.shape[2] - 2, -1, -1):
            p = local[:, :, k] @ p
        return p[:, :, :3, 0]

    def positions_torch(self, qpos):
        """(B, F, 3) with pk's batched torch FK."""
        import torch

        q = torch.atleast_2d(torch.as_tensor(np.asarray(qpos, float), dtype=self.dtype))
        return torch.stack([chain.forward_kinematics(q[:, torch.as_tensor(idx)]).get_matrix()[:, :3, 3]
                            for chain, idx in zip(self.chains, self.chain_qpos)], dim=1)
