"""The manipulation domain (paper section 5.2): a three-finger hand moves a cylinder to a goal.

alpha = (Cx, Cy, Cz), the cylinder's centre of mass in its own frame, whose origin is the
centre of its base (so Cz is the height above the base and the mean COM is (0, 0, l/2), the
paper's convention). `params` = (Cx, Cy, Cz, radius, length): what a simulation needs.

Observable setting: radius and length fixed (`radius`, `length`), alpha ~ uniform over the
cylinder's volume; the policy sees alpha. Partially observable: o = (r, l) ~ uniform over
`radius_range` x `length_range`, alpha | o ~ N((0, 0, l/2), diag((r/2)^2, (r/2)^2, l^2))
clipped to the cylinder (radially to `posterior_clip` x r, see sample_posterior); the
policy sees o.

State (55): MuJoCo qpos (hand 14, cylinder base position 3 + quaternion 4), qvel (hand 14,
cylinder 6) and the servo targets (14). Control: the desired hand configuration (14) held as
a linear servo ramp over the knot's duration dt (the paper's u_t = (q_{t+1}, dt_{t+1})).
"""

from __future__ import annotations

import math

import numpy as np

from domains.manip import judge as judging
from domains.manip.disturbance import HandDisturbanceConfig, HandDisturbances
from domains.manip.model import (CTRL, N_HAND, NV, OBJ_LINVEL, OBJ_POS, OBJ_QUAT, PLAIN_FEATURES, STATE_DIM,
                                 STATE_NAMES, TIP_SITES, HandGeometry, ModelCache, Simulator, model_xml, ramp_controls)
from domains.manip.plans import Scene
from domains.manip.registration import HandStartRegistration
from domains.manip.schema import ManipConfig
from toil.config_schema import built
from toil.domain import StepResult, Task

HOME = np.array([-0.15, 0.0, 0.35, 0.0, 0.0, 0.0] + [0.0] * 8)


class ManipDomain(HandDisturbances, HandStartRegistration):
    name = "manip"
    state_dim = STATE_DIM
    control_dim = N_HAND
    param_names = ("com_x", "com_y", "com_z", "radius", "length")
    observed_param_indices = (0, 1, 2)  # observable setting: the condition is alpha
    state_names = STATE_NAMES  # NamedStates: recordings label the 55 columns with these

    def __init__(self, **config):
        """The `domain` keys: their types, ranges, defaults and the goal's and COM's checks are the
        record ManipConfig (domains/manip/schema.py); a bad one is a one-line ConfigError."""
        c = built(ManipConfig, config, "domain")
        self.radius, self.length, self.mass = c.radius, c.length, c.mass
        self.radius_range = tuple(c.radius_range)
        self.length_range = tuple(c.length_range)
        self.dt_range = tuple(c.dt_range)
        self.tol = judging.Tolerances(**c.tolerances.model_dump())
        self.hand = HandGeometry(**c.hand.model_dump())
        self.goal = np.asarray(c.goal, dtype=float)
        self.feedback_gain = c.feedback_gain
        self.fixed_com = None if c.fixed_com is None else np.asarray(c.fixed_com, dtype=float)
        self.posterior_clip = c.posterior_clip
        self.com_clip = c.com_clip
        self.n_threads = c.n_threads
        # a goal counts only if the cylinder stays there while the hand keeps its last target this long
        self.hold_s = c.hold_s
        # TOIL's selection variant for the hand (docs/manip.md); a `detector.<key>` given wins over it
        self.selection = c.selection.model_dump()
        # run-time disturbances (off at level 0): domains/manip/disturbance.py
        self.disturbance = HandDisturbanceConfig(**c.disturbance.model_dump())
        self.registers_start = c.register_start  # plans run in the goal frame of the cylinder's start (registration.py)
        # the MMD bandwidths `detector.bandwidth=auto` tries here when `detector.candidates` is
        # null: multiples of the median heuristic suit this 28-D feature space (docs/manip.md)
        self.bandwidth_candidates = list(c.bandwidth_candidates or []) or None
        self.fingertip_features = c.fingertip_features
        self._kinematics = None  # built on first use: only fingertip features import pytorch-kinematics
        self.x0 = np.concatenate([HOME, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], np.zeros(NV), HOME])
        self.models = ModelCache(self.mass, self.goal, self.hand)
        self._sim = None
        self.ranges = np.asarray(self.model_for(self.nominal_params()).actuator_ctrlrange, float)
        self._ctrl_low, self._ctrl_high = self.ranges[:, 0].copy(), self.ranges[:, 1].copy()
        self._push_geometry = self._measure_push_geometry()

    def selection_defaults(self) -> dict:
        return dict(self.selection)

    def nominal_params(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.length / 2, self.radius, self.length])

    # -- models and simulation -----------------------------------------------------------
    @property
    def sim(self) -> Simulator:
        if self._sim is None:
            self._sim = Simulator(self.n_threads)
        return self._sim

    @property
    def kinematics(self):
        """Fingertip forward kinematics (pytorch-kinematics, domains/manip/kinematics.py), built
        on first use from the nominal instance's MJCF (the hand does not depend on the cylinder)."""
        if self._kinematics is None:
            from domains.manip.kinematics import FingertipKinematics  # imports pytorch-kinematics (2 s)

            p = self.nominal_params()
            self._kinematics = FingertipKinematics(model_xml(p[3], p[4], p[:3], self.mass, self.goal, self.hand))
        return self._kinematics

    def model_for(self, params):
        cx, cy, cz, r, l = np.asarray(params, float)
        return self.models.get(r, l, (cx, cy, cz))

    def scene(self, params) -> Scene:
        p = np.asarray(params, float)
        reach, drop, gap = self._push_geometry
        return Scene(radius=p[3], length=p[4], goal=self.goal, finger_radius=self.hand.finger_radius,
                     push_reach=reach, push_drop=drop, push_half_gap=gap,
                     min_tip_height=self.hand.finger_radius + 0.004)

    def _measure_push_geometry(self):
        """Forward reach, drop and half gap of the two pushing fingertips (forward kinematics)."""
        import mujoco

        from domains.manip.plans import PUSH_FINGERS

        model = self.model_for(self.nominal_params())
        data = mujoco.MjData(model)
        data.qpos[:N_HAND] = np.concatenate([[0.0, 0.0, 0.3, np.pi, 0.0, 0.0], PUSH_FINGERS])
        mujoco.mj_kinematics(model, data)
        tips = np.array([data.site(s).xpos for s in TIP_SITES[:2]])
        return float(tips[:, 0].mean()), float(0.3 - tips[:, 2].mean()), float(abs(tips[0, 1] - tips[1, 1]) / 2)

    def n_substeps(self, duration: float) -> int:
        return max(1, int(round(float(duration) / self.hand.timestep)))

    def simulate(self, params_list, states, targets, durations, models=None):
        """Execute knot plans: B start states, targets (B, K, 14), durations (B, K) -> fine path.

        Plans of different lengths are padded by holding their last target; returns states
        (B, T, 55), sensors (B, T, 12), reset flags (B,), and per-plan knot-end step indices.
        `models`: B compiled models instead of each instance's own (run-time disturbances)."""
        states = np.atleast_2d(states)
        targets = np.asarray(targets, float).reshape(len(states), -1, N_HAND)
        durations = np.asarray(durations, float).reshape(len(states), -1)
        steps = np.array([[self.n_substeps(dt) for dt in row] for row in durations])
        T = int(steps.sum(axis=1).max())
        controls = np.empty((len(states), T, N_HAND))
        for b in range(len(states)):
            ramp = ramp_controls(states[b, CTRL], targets[b], steps[b])
            controls[b, :len(ramp)] = ramp
            controls[b, len(ramp):] = targets[b, -1]
        if models is None:
            models = [self.model_for(p) for p in np.atleast_2d(params_list)]
        fine, sensors, reset = self.sim.run(models, states, controls)
        return fine, sensors, reset, np.cumsum(steps, axis=1) - 1

    def hold_steps(self) -> int:
        """Physics steps of the hold after a knot at the goal (0: no hold)."""
        return self.n_substeps(self.hold_s) if self.hold_s > 0 else 0

    def hold_verdicts(self, knot_states, params_list, models=None) -> list[str]:
        """The success test's hold, for B knot-end states at the goal: from each, the hand keeps
        its servo target (the state's last target) for `hold_s` seconds; "goal" where nothing is
        violated meanwhile and the cylinder is still at the goal, upright and at rest, at the
        end, else why not (`judge.HOLD_FAILURES`). One batched simulation."""
        knot_states = np.asarray(knot_states, float).reshape(-1, STATE_DIM)
        n = self.hold_steps()
        if n == 0 or not len(knot_states):
            return ["goal"] * len(knot_states)
        controls = np.repeat(knot_states[:, None, CTRL], n, axis=1)
        if models is None:  # else B compiled models instead of each instance's own (run-time disturbances)
            models = [self.model_for(p) for p in np.atleast_2d(params_list)]
        fine, sensors, reset = self.sim.run(models, knot_states, controls)
        return [judging.hold_verdict(fine[b], sensors[b], reset[b], self.goal, self.tol, self.hand.table_half)
                for b in range(len(knot_states))]

    def targets_valid(self, targets) -> bool:
        t = np.atleast_2d(targets)
        return bool(np.all(np.isfinite(t)) and np.all(t >= self.ranges[:, 0] - 1e-9)
                    and np.all(t <= self.ranges[:, 1] + 1e-9))

    def judge_fine(self, fine, sensors, reset, knot_ends, params, start_index: int = 0):
        """(status, index of the knot where the episode ended or -1): the first violation wins,
        otherwise the first knot end at the goal ("goal" here is before the hold: callers that
        decide success pass that knot's state to `hold_verdicts`)."""
        if reset:
            return "invalid", 0
        status, where = judging.first_violation(fine, sensors, self.tol, self.hand.table_half)
        for k, end in enumerate(knot_ends):
            if status is not None and where <= end:
                return status, k
            if judging.at_goal(fine[end], self.goal, self.tol):
                return "goal", k
        return None, -1

    # -- the Domain protocol ---------------------------------------------------------------
    def sample_tasks(self, n: int, rng: np.random.Generator) -> list[Task]:
        """Observable: alpha uniform over the cylinder's volume within `com_clip` x r of its axis
        (or `fixed_com`). Beyond about 0.98 r the resting cylinder tips over by itself in
        MuJoCo before the hand touches it (measured: at 0.985 r half the angles tipped within
        1 s, at r all of them, at 0.98 r none in 6 s), so no plan can succeed there; the three
        online-oracle failures of an earlier 50-instance run were all such COMs."""
        r, l = self.radius, self.length
        tasks = []
        for _ in range(n):
            if self.fixed_com is not None:
                com = self.fixed_com.copy()
            else:
                rho, phi = self.com_clip * r * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
                com = np.array([rho * np.cos(phi), rho * np.sin(phi), rng.uniform(0, l)])
            tasks.append(Task(params=np.concatenate([com, [r, l]]), condition=com))
        return tasks

    def sample_observation(self, rng: np.random.Generator) -> np.ndarray:
        """Partial setting: o = (radius, length), uniform over the configured ranges."""
        return np.array([rng.uniform(*self.radius_range), rng.uniform(*self.length_range)])

    def sample_posterior(self, observation, n: int, rng: np.random.Generator) -> np.ndarray:
        """n draws of (Cx, Cy, Cz, r, l) given o = (r, l): the paper's clipped normal."""
        r, l = (float(v) for v in np.asarray(observation, float).reshape(-1)[:2])
        if not (r > 0 and l > 0):
            raise ValueError(f"radius and length must be positive, got {r}, {l}")
        xy = rng.normal(0.0, r / 2, size=(n, 2))
        rho = np.hypot(xy[:, 0], xy[:, 1])
        # clipped radially to posterior_clip x r: a COM on the rim itself balances the cylinder on
        # its edge, where no plan keeps it upright (13.5% of unclipped draws land outside r)
        limit = self.posterior_clip * r
        xy *= np.minimum(1.0, limit / np.maximum(rho, 1e-12))[:, None]
        z = np.clip(rng.normal(l / 2, l, size=n), 0.0, l)
        return np.column_stack([xy, z, np.full(n, r), np.full(n, l)])

    def features(self, states: np.ndarray, condition: np.ndarray) -> np.ndarray:
        """Servo targets (14), palm position (3), cylinder position (3), axis tilt (2), cylinder
        velocity (3), with `fingertip_features` the three fingertips' positions relative to the
        cylinder's base centre (9: tip 1 xyz, tip 2 xyz, tip 3 xyz, forward kinematics of qpos),
        and the condition last (`condition_weight` scales the last len(condition) columns):
        25 (+ 9) + len(condition) columns."""
        # this runs at every step of a rollout (the per-step hot path): one state is one concatenate
        s = np.atleast_2d(np.asarray(states, float))
        cond = np.asarray(condition, float).reshape(-1)
        if len(s) == 1 and not self.fingertip_features:
            s0 = s[0]
            q0, q1, q2, q3 = s0[OBJ_QUAT].tolist()
            return np.concatenate((s0[CTRL], s0[0:3], s0[OBJ_POS], (2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1)),
                                   s0[OBJ_LINVEL], cond))[None]
        n_tips = 9 if self.fingertip_features else 0
        out = np.empty((len(s), 25 + n_tips + len(cond)))
        out[:, :20] = s[:, PLAIN_FEATURES]
        q0, q1, q2, q3 = (s[:, OBJ_QUAT.start + i] for i in range(4))
        out[:, 20] = 2 * (q1 * q3 + q0 * q2)  # the axis's tilt towards x and y
        out[:, 21] = 2 * (q2 * q3 - q0 * q1)
        out[:, 22:25] = s[:, OBJ_LINVEL]
        if n_tips:
            tips = self.kinematics.tip_positions(s[:, :N_HAND]) - s[:, None, OBJ_POS]
            out[:, 25:34] = tips.reshape(len(s), -1)
        out[:, 25 + n_tips:] = cond
        return out

    def feature_row_kernel(self):
        """(state, condition, mean, scale) -> the standardized feature row, compiled; None with
        fingertip features (those stay on the numpy path). Equal to `features` + scaling."""
        if self.fingertip_features:
            return None
        from domains.manip.feature_kernel import feature_row

        return feature_row

    def onnx_features(self, graph, state: str, condition: str) -> str | None:
        """`features` as ONNX nodes (toil.export's `OnnxFeatures`): the plain columns, the axis's
        tilt from the quaternion, the cylinder's velocity, the condition; None with fingertip
        features (forward kinematics)."""
        if self.fingertip_features:
            return None
        take = lambda cols: graph.op("Gather", state, graph.const(np.asarray(cols, np.int64)), axis=1)  # noqa: E731
        q0, q1, q2, q3 = (take([OBJ_QUAT.start + i]) for i in range(4))
        mul = lambda a, b: graph.op("Mul", a, b)  # noqa: E731
        two = graph.const(2.0)
        tilt_x = graph.op("Mul", two, graph.op("Add", mul(q1, q3), mul(q0, q2)))
        tilt_y = graph.op("Mul", two, graph.op("Sub", mul(q2, q3), mul(q0, q1)))
        lin = take(np.arange(OBJ_LINVEL.start, OBJ_LINVEL.stop))
        return graph.op("Concat", take(PLAIN_FEATURES), tilt_x, tilt_y, lin, condition, axis=1)

    def state_difference(self, states: np.ndarray, reference: np.ndarray) -> np.ndarray:
        return np.asarray(states, float) - reference

    def step(self, state, control, duration, params) -> StepResult:
        control = np.asarray(control, float).reshape(-1)
        state = np.asarray(state, float)
        if (not np.isfinite(duration) or duration <= 0 or control.shape != (N_HAND,)
                or not self.targets_valid(control)):
            return StepResult(state, "invalid")
        fine, sensors, reset, ends = self.simulate([params], state[None], control[None, None], [[duration]])
        status, _ = self.judge_fine(fine[0], sensors[0], reset[0], ends[0], params)
        if status == "goal":  # the episode ends here; it succeeds only if the cylinder stays through the hold
            status = self.hold_verdicts(fine[0, -1:], [params])[0]
        return StepResult(fine[0, -1].copy(), status)

    def step_batch(self, states, controls, durations, params, n_substeps: int) -> np.ndarray:
        """The discrete step map for a batch with a fixed step count (no judging)."""
        states = np.atleast_2d(states)
        controls = np.asarray(controls, float).reshape(len(states), N_HAND)
        n = int(n_substeps)
        ramps = np.stack([ramp_controls(s[CTRL], c[None], [n]) for s, c in zip(states, controls)])
        models = [self.model_for(p) for p in np.broadcast_to(np.atleast_2d(params), (len(states), 5))]
        fine, _, _ = self.sim.run(models, states, ramps)
        return fine[:, -1]

    def control_box(self) -> np.ndarray:
        """(2, 15): the box `clip_control` clips [u..., dt] to (it ignores the nominal duration),
        so compiled kernels can clip in the same call."""
        return np.vstack([np.append(self._ctrl_low, self.dt_range[0]), np.append(self._ctrl_high, self.dt_range[1])])

    def goal_distance(self, state) -> float:
        """Metres from the cylinder's base centre to the goal in the table plane (`GoalDistance`)."""
        return judging.goal_distance(np.asarray(state, dtype=float), self.goal)

    def clip_control(self, control, duration, nominal_duration):
        u = np.minimum(np.maximum(np.asarray(control, float), self._ctrl_low), self._ctrl_high)
        return u, min(max(float(duration), self.dt_range[0]), self.dt_range[1])

    def lqr_weights(self) -> dict:
        """Diagonals for a TVLQR learner (not used by default: see `feedback_gains`)."""
        return {"Q": np.ones(STATE_DIM), "R": np.ones(N_HAND + 1), "Qf": np.full(STATE_DIM, 10.0)}

    def feedback_gains(self, trajectory, feedback_params=()) -> np.ndarray:
        """Gains for w = w* - K [x - x*; p - p*], in place of finite-difference TVLQR.

        Linearizing MuJoCo through making and breaking contacts by finite differences costs
        2 x (55 + 15 + 3) rollouts per knot and its gains are meaningless across contact
        events; what a plan needs is to stay registered to the object: shift the palm's
        target in the plane by the cylinder's deviation from the plan (`feedback_gain`). The
        default is 0: with the nearest-knot fallback and per-sample robust controllers, shifting
        the palm (gain 1) cost 4 of 50 observable and 5 of 50 partial test instances
        (docs/manip.md), so the plan is replayed as verified and the feedback stays an option.
        """
        K = np.zeros((trajectory.horizon, N_HAND + 1, STATE_DIM + len(feedback_params)))
        K[:, 0, OBJ_POS.start] = -self.feedback_gain
        K[:, 1, OBJ_POS.start + 1] = -self.feedback_gain
        return K

    def judge_plan(self, x0, controls, durations, params):
        """Judge an open-loop plan: (status, fine path (T, 55), knot states (n + 1, 55)).

        The knots end where the episode ends (a violation or the first knot at the goal); a goal
        is "goal" only if the hold after that knot keeps it (`hold_verdicts`; the fine path and
        the knots stop at the knot, the hold is not part of them)."""
        controls = np.asarray(controls, float).reshape(len(durations), N_HAND)
        durations = np.asarray(durations, float)
        x0 = np.asarray(x0, float)
        if np.any(~np.isfinite(durations)) or np.any(durations <= 0) or not self.targets_valid(controls):
            return "invalid", x0[None], x0[None]
        fine, sensors, reset, ends = self.simulate([params], x0[None], controls[None], durations[None])
        status, k = self.judge_fine(fine[0], sensors[0], reset[0], ends[0], params)
        if status == "goal":
            status = self.hold_verdicts(fine[0][ends[0][k]][None], [params])[0]
        last = len(durations) - 1 if k < 0 else k
        knots = np.vstack([x0[None], fine[0][ends[0][:last + 1]]])
        return status, fine[0][:ends[0][last] + 1], knots

    def knot_states(self, x0, controls, durations, params) -> np.ndarray:
        """The states at every knot of a plan (n + 1, 55), executed to its end without judging."""
        x0 = np.asarray(x0, float)
        fine, _, _, ends = self.simulate([params], x0[None], np.asarray(controls)[None], np.asarray(durations)[None])
        return np.vstack([x0[None], fine[0][ends[0]]])

    # -- drawing: the 3D view of a rerun recording (log=rerun; domains/manip/drawing.py) ----
    scene_3d_trace = "cylinder"  # the primitive whose centre the recording draws as a rollout's path

    def scene_3d(self, states, params) -> dict:
        """Named 3D primitives (cylinder, palm, fingers, fingertips) at every state (T, 55), from
        MuJoCo's forward kinematics of this instance's model."""
        from domains.manip import drawing

        return drawing.scene_frames(self.model_for(params), states, self.hand.finger_radius)

    def world_3d(self) -> dict:
        """The static 3D world: table outline, goal and its tolerance circle."""
        from domains.manip import drawing

        return drawing.world_primitives(self.goal, self.tol.goal_tolerance, self.hand.table_half)

    # -- reporting -------------------------------------------------------------------------
    def lifted(self, states: np.ndarray, params=None) -> bool:
        """Whether a rollout lifted the cylinder: its lowest point rose above `lift_height`.

        The lowest point of the base rim is z_base - r sin(tilt), so a cylinder that tips
        (whose base centre rises by up to r) does not count as lifted. Without `params` the
        largest radius of either setting is assumed (the stricter test)."""
        s = np.atleast_2d(np.asarray(states, float))
        r = float(params[3]) if params is not None else max(self.radius, self.radius_range[1])
        lowest = s[:, OBJ_POS.start + 2] - r * np.sin(np.radians(judging.tilt_deg(s)))
        return bool(np.max(lowest) > self.tol.lift_height)
