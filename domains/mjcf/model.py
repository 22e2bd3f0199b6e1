"""The compiled MuJoCo model of a task: state layout, uncertain fields, stepping, the judge.

State x = [qpos, qvel, act] (dx = nq + nv + na); a control is the actuators' ctrl (du = nu)
held for a knot's duration dt, integrated with n = ceil(dt / the model's timestep) plain
`mj_step`s of dt / n each, every knot starting from a clean `MjData` (no warm start carried
over), so one knot's result depends only on (x, u, dt, params). The judge looks at the state
after every `mj_step` (`mj_fwdPosition`: positions and contacts): a failure condition first
("collision": a listed contact; "out_of_bounds": a joint or velocity limit; "invalid": a state
that is not finite), then the goal region (every term with a tolerance within it).

Only hinge and slide joints: the state's qpos then is its own tangent space, so differences,
`mjd_transitionFD`'s Jacobians and the features need no quaternion algebra.
"""

from __future__ import annotations

import math

import copy

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from domains.mjcf.task import TaskSpec
from toil.errors import ConfigError

GOAL_AXES = ("x", "y", "z")


def _copy(model):
    return copy.copy(model)


def _id(model, kind, name: str, key: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        count = {mujoco.mjtObj.mjOBJ_JOINT: model.njnt, mujoco.mjtObj.mjOBJ_SITE: model.nsite,
                 mujoco.mjtObj.mjOBJ_BODY: model.nbody, mujoco.mjtObj.mjOBJ_GEOM: model.ngeom,
                 mujoco.mjtObj.mjOBJ_ACTUATOR: model.nu}[kind]
        names = [mujoco.mj_id2name(model, kind, j) for j in range(count)]
        raise ConfigError(key, name, f"is not in the model; it has {', '.join(n for n in names if n)}")
    return i


class Simulator:
    """One task's model: `params` (dp,) = [alpha..., the goal's varying coordinates...]."""

    def __init__(self, spec: TaskSpec):
        self.spec = spec
        try:
            self.model = mujoco.MjModel.from_xml_path(str(spec.model_file))
        except ValueError as exc:
            raise ConfigError("domain.task.model", str(spec.model_file), f"MuJoCo cannot load it: {exc}")
        m = self.model
        kinds = set(int(t) for t in m.jnt_type)
        if kinds - {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}:
            raise ConfigError("domain.task.model", str(spec.model_file),
                              "has a free or ball joint; only hinge and slide joints are supported")
        if m.nu == 0:
            raise ConfigError("domain.task.model", str(spec.model_file), "has no actuators to control")
        self.nq, self.nv, self.na, self.nu = m.nq, m.nv, m.na, m.nu
        self.dx = m.nq + m.nv + m.na
        self.base_timestep = float(m.opt.timestep)
        low, high = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        unlimited = ~m.actuator_ctrllimited.astype(bool)
        if unlimited.any():
            j = int(np.argmax(unlimited))
            raise ConfigError("domain.task.model", mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j),
                              "every actuator needs a ctrlrange (ctrllimited) for the control box")
        self.ctrl_low, self.ctrl_high = low, high
        J = mujoco.mjtObj.mjOBJ_JOINT
        self.wrap_columns = tuple(int(m.jnt_qposadr[j]) for j in range(m.njnt)
                                  if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and not m.jnt_limited[j])
        self.state_names = tuple(
            [f"qpos_{mujoco.mj_id2name(m, J, j) or j}" for j in range(m.njnt)]
            + [f"qvel_{mujoco.mj_id2name(m, J, j) or j}" for j in range(m.njnt)] + [f"act_{i}" for i in range(m.na)])
        # the start: the model's qpos0, the task's `initial` by joint name
        x0 = np.zeros(self.dx)
        x0[:m.nq] = m.qpos0
        for name, value in spec.initial_qpos:
            x0[m.jnt_qposadr[_id(m, J, name, f"domain.task.initial.qpos.{name}")]] = value
        for name, value in spec.initial_qvel:
            x0[m.nq + m.jnt_dofadr[_id(m, J, name, f"domain.task.initial.qvel.{name}")]] = value
        self.x0 = x0
        self._terms = []  # (term, element id (or (id, kind, id) with relative_to), state column or -1, wrapped)
        for i, t in enumerate(spec.terms):
            key = f"domain.task.goal[{i}]"
            if t.kind in ("joint_pos", "joint_vel"):
                j = _id(m, J, t.element, f"{key}.joint")
                col = m.jnt_qposadr[j] if t.kind == "joint_pos" else m.nq + m.jnt_dofadr[j]
                wrap = t.kind == "joint_pos" and int(col) in self.wrap_columns
                self._terms.append((t, j, int(col), wrap))
            elif t.kind in ("site_pos", "body_pos"):
                kind = mujoco.mjtObj.mjOBJ_SITE if t.kind == "site_pos" else mujoco.mjtObj.mjOBJ_BODY
                i = _id(m, kind, t.element, f"{key}.{t.kind[:4]}")
                if t.relative_to is not None:
                    rk, rn = t.relative_to
                    rkind = mujoco.mjtObj.mjOBJ_SITE if rk == "site" else mujoco.mjtObj.mjOBJ_BODY
                    i = (i, rk, _id(m, rkind, rn, f"{key}.relative_to.{rk}"))
                self._terms.append((t, i, -1, False))
            else:
                self._terms.append((t, -1, -1, False))
        self._limits = [(m.jnt_qposadr[_id(m, J, n, f"domain.task.failure.joint_limits.{n}")], lo, hi)
                        for n, (lo, hi) in spec.joint_limits]
        self._limits += [(m.nq + m.jnt_dofadr[_id(m, J, n, f"domain.task.failure.velocity_limits.{n}")], lo, hi)
                         for n, (lo, hi) in spec.velocity_limits]
        G = mujoco.mjtObj.mjOBJ_GEOM
        self._contacts = [(_id(m, G, a, f"domain.task.failure.contacts[{i}]"),
                           -1 if b == "*" else _id(m, G, b, f"domain.task.failure.contacts[{i}]"))
                          for i, (a, b) in enumerate(spec.contacts)]
        self._fields = [self._field(p) for p in spec.params]
        # the goal's target: centre + the drawn offset on the axes the range varies
        self.goal_axes = ()
        if spec.goal_center is not None:
            if spec.goal_annulus is not None:
                self.goal_axes = (0, 1)
            elif spec.goal_box is not None:
                self.goal_axes = tuple(a for a in range(3) if spec.goal_box[a][0] < spec.goal_box[a][1])
        self.param_names = tuple(p.name for p in spec.params) + tuple(f"goal_{GOAL_AXES[a]}" for a in self.goal_axes)
        self.n_alpha = len(spec.params)
        self.data = mujoco.MjData(m)
        self._rollout_data = mujoco.MjData(m)
        self.work = mujoco.MjModel.from_xml_path(str(spec.model_file))  # params are written into this copy
        self._batch_models = {}  # (params, timestep) -> a model copy for mujoco.rollout
        self._state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._state0 = np.zeros(mujoco.mj_stateSize(m, self._state_spec))
        mujoco.mj_resetData(m, self.data)
        mujoco.mj_getState(m, self.data, self._state0, self._state_spec)
        self._state0[0] = 0.0  # [time, qpos, qvel, act, warm start (0: a clean MjData), ...]

    def _field(self, p):
        m, key = self.model, f"domain.task.params.{p.name}.element"
        if p.field in ("body_mass", "body_inertia"):
            i = _id(m, mujoco.mjtObj.mjOBJ_BODY, p.element, key)
            if p.field == "body_mass" and m.body_mass[i] <= 0:
                raise ConfigError(key, p.element, "has no mass to vary")
            return (p.field, i, float(m.body_mass[i]), m.body_inertia[i].copy())
        if p.field == "geom_friction":  # a geom by name, or every geom of a body (unnamed geoms)
            if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, p.element) < 0 and \
                    mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p.element) >= 0:
                b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p.element)
                return (p.field, np.flatnonzero(m.geom_bodyid == b), None, None)
            return (p.field, _id(m, mujoco.mjtObj.mjOBJ_GEOM, p.element, key), None, None)
        if p.field == "dof_damping":
            j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, p.element, key)
            return (p.field, int(m.jnt_dofadr[j]), None, None)
        a = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, p.element, key)
        servo = bool(m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE
                     and np.isclose(m.actuator_biasprm[a, 1], -m.actuator_gainprm[a, 0]))
        return (p.field, a, servo, None)

    # -- parameters -------------------------------------------------------------------------
    def apply(self, model, params) -> None:
        """Write alpha into `model`'s fields (the goal coordinates change no dynamics)."""
        params = np.asarray(params, float)
        for (field, i, base, extra), value in zip(self._fields, params[:self.n_alpha]):
            value = float(value)
            if field == "body_mass":
                model.body_mass[i] = value
                model.body_inertia[i] = extra * (value / base)
            elif field == "body_inertia":
                model.body_inertia[i] = self.model.body_inertia[i] * value
            elif field == "geom_friction":
                model.geom_friction[i, 0] = value
            elif field == "dof_damping":
                model.dof_damping[i] = value
            else:
                model.actuator_gainprm[i, 0] = value
                if base:  # a position servo: its bias is -kp q
                    model.actuator_biasprm[i, 1] = -value

    def goal_target(self, params) -> np.ndarray:
        target = np.array(self.spec.goal_center if self.spec.goal_center is not None else (0.0, 0.0, 0.0))
        for a, v in zip(self.goal_axes, np.asarray(params, float)[self.n_alpha:]):
            target[a] = v  # the goal's coordinates are absolute (world frame)
        return target

    # -- one knot ---------------------------------------------------------------------------
    def n_substeps(self, duration: float) -> int:
        return max(1, int(math.ceil(duration / self.base_timestep - 1e-9)))

    def load(self, data, x) -> None:
        mujoco.mj_resetData(self.work, data)
        data.qpos[:] = x[:self.nq]
        data.qvel[:] = x[self.nq:self.nq + self.nv]
        if self.na:
            data.act[:] = x[self.nq + self.nv:]

    def state(self, data) -> np.ndarray:
        return np.concatenate([data.qpos, data.qvel, data.act])

    def knot(self, x, u, dt, params, n_substeps=None, judge=True, record=None):
        """Hold u for dt from x under params: (x', status or None). `record`: a list the state
        before every mj_step is appended to (the linearization's points)."""
        model, data = self.work, self.data
        self.apply(model, params)
        self._target = self.goal_target(params)
        n = self.n_substeps(dt) if n_substeps is None else int(n_substeps)
        model.opt.timestep = dt / n
        self.load(data, x)
        data.ctrl[:] = u
        status = None
        for _ in range(n):
            if record is not None:
                record.append(self.state(data))
            mujoco.mj_step(model, data)
            if judge:
                status = self.judge(model, data)
                if status is not None:
                    break
        out = self.state(data)
        if not np.all(np.isfinite(out)):
            return np.where(np.isfinite(out), out, 0.0) if judge else out, "invalid"
        return out, status

    def _model_for(self, params, timestep):
        key = (tuple(np.asarray(params, float).tolist()), float(timestep))
        model = self._batch_models.get(key)
        if model is None:
            if len(self._batch_models) > 4096:
                self._batch_models.clear()
            model = mujoco.MjModel.from_xml_path(str(self.spec.model_file)) if not self._batch_models else \
                _copy(next(iter(self._batch_models.values())))
            self.apply(model, params)
            model.opt.timestep = timestep
            self._batch_models[key] = model
        return model

    def knots_batch(self, X, U, dt, params_rows, n_substeps=None) -> np.ndarray:
        """The knot map for B rows at once (`mujoco.rollout`, no judging): equal to `knot(...,
        judge=False)` row by row (a clean start per row, the same mj_step sequence)."""
        X, U = np.atleast_2d(np.asarray(X, float)), np.atleast_2d(np.asarray(U, float))
        n = self.n_substeps(dt) if n_substeps is None else int(n_substeps)
        P = np.broadcast_to(np.asarray(params_rows, float), (len(X), len(self.param_names)))
        models = [self._model_for(p, dt / n) for p in P]
        state = np.repeat(self._state0[None], len(X), axis=0)
        state[:, 1:1 + self.dx] = X
        controls = np.repeat(U[:, None, :], n, axis=1)
        out, _ = mj_rollout.rollout(models, self._rollout_data, state, controls)
        return out[:, -1, 1:1 + self.dx]

    def judge(self, model, data, target=None) -> str | None:
        x = self.state(data)
        if not np.all(np.isfinite(x)):
            return "invalid"
        mujoco.mj_fwdPosition(model, data)
        for col, lo, hi in self._limits:
            if not lo <= x[col] <= hi:
                return "out_of_bounds"
        for k in range(data.ncon):
            c = data.contact[k]
            for a, b in self._contacts:
                if (a in (c.geom1, c.geom2)) and (b < 0 or b in (c.geom1, c.geom2)) and c.dist <= 0:
                    return "collision"
        return "goal" if self.in_goal(data, x, self._target if target is None else target) else None

    # -- residuals (goal region, cost and features) ------------------------------------------
    def term_residual(self, entry, data, x, target, u=None) -> np.ndarray:
        term, i, col, wrap = entry
        if term.kind in ("joint_pos", "joint_vel"):
            r = x[col] - term.target[0]
            if wrap:
                r = (r + np.pi) % (2 * np.pi) - np.pi
            return np.array([r])
        if term.kind == "ctrl":
            return np.zeros(self.nu) if u is None else np.asarray(u, float)
        if term.relative_to is not None:
            i, rk, j = i
            pos = (data.site_xpos[i] if term.kind == "site_pos" else data.xpos[i]) - \
                (data.site_xpos[j] if rk == "site" else data.xpos[j])
        else:
            pos = data.site_xpos[i] if term.kind == "site_pos" else data.xpos[i]
        goal = target if term.target == "goal" else np.asarray(term.target)
        return (pos - goal)[list(term.axes)]

    def in_goal(self, data, x, target) -> bool:
        for entry in self._terms:
            term = entry[0]
            if term.tolerance is not None and np.linalg.norm(self.term_residual(entry, data, x, target)) > term.tolerance:
                return False
        return True

    def residual_jacobian(self, model, data, x, target):
        """Weighted goal residual r(x) (state terms only) and dr/dx, at a state already loaded
        into `data` with `mj_fwdPosition` done. Returns (r, J, sqrt_weights)."""
        rows, jacs, weights = [], [], []
        jacp = np.zeros((3, self.nv))
        for entry in self._terms:
            term, i, col, wrap = entry
            if term.kind == "ctrl":
                continue
            r = self.term_residual(entry, data, x, target)
            J = np.zeros((len(r), self.dx))
            if col >= 0:
                J[0, col] = 1.0
            else:
                own = i[0] if term.relative_to is not None else i
                if term.kind == "site_pos":
                    mujoco.mj_jacSite(model, data, jacp, None, own)
                else:
                    mujoco.mj_jacBody(model, data, jacp, None, own)
                J[:, :self.nv] = jacp[list(term.axes)]  # hinge/slide only: dq columns = qpos columns
                if term.relative_to is not None:
                    _, rk, j = i
                    (mujoco.mj_jacSite if rk == "site" else mujoco.mj_jacBody)(model, data, jacp, None, j)
                    J[:, :self.nv] -= jacp[list(term.axes)]
            rows.append(r)
            jacs.append(J)
            weights.append(np.full(len(r), term.weight))
        return np.concatenate(rows), np.vstack(jacs), np.concatenate(weights)

    def ctrl_weight(self) -> float:
        return float(sum(t.weight for t, *_ in self._terms if t.kind == "ctrl"))
