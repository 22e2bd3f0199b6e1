#!/usr/bin/env python
"""An outside check of a run's success verdicts, independent of the toil and domains packages.

    python scripts/check_rollouts.py RUN_DIR [sample_dt=0.005]

It reads RUN_DIR/.hydra/config.yaml and RUN_DIR/rollouts.npz, re-simulates every stored rollout
from its first state and its stored controls and durations with a simulator of its own, judges
the result with its own judge, prints per domain how many verdicts agree (and every one that does
not), and exits 1 on any disagreement (2 on a domain it does not serve). Domains served
(dispatched on the config's `domain._target_`):

- airplane: scipy's adaptive integrator (DOP853, not the project's RK4), the path sampled every
  `sample_dt` seconds; success = the path enters the goal disk before any point lies inside an
  obstacle, and |u| <= u_max. A run with more uncertain parameters (`domain.uncertain`) stores
  wind_x, wind_y (m/s, added to the ground velocity) and drag (1/s: thetadot' = gain u - drag
  thetadot) columns; a run without them has none of either.
- manip (the hand): MuJoCo stepped here one physics step at a time (`mj_step`, not the project's
  batched `mujoco.rollout`), on the instance's model compiled from the MJCF template
  domains/manip/hand_cylinder.xml (read as a data file, filled in here with the stored alpha and
  size), from the stored first state (qpos, qvel, servo target). Each knot ramps the servo
  target linearly from the previous knot's target to its own over round(dt / timestep) steps.
  Judged at every physics step: no NaN / MuJoCo warning, cylinder tilt <= max_tilt, no contact
  deeper than max_penetration, hand-on-table force <= max_table_force (both from MuJoCo's
  contact list), cylinder on the table; at every knot end: at the goal = base centre within
  goal_tolerance of the goal in the plane and on the table, tilt <= final_tilt, speed <=
  rest_speed. The episode ends at the first violation or the first knot at the goal; a goal is
  a success only if the hand then holds its last target for `domain.hold_s` seconds with no
  violation and the cylinder still at the goal at the end. Every replayed knot state is compared
  with the stored one (the largest difference is printed: expected 0).
- quadrotor (the planar quadrotor): its own numpy RK4 of the documented dynamics
  (m xddot = -(u_l + u_r) sin(theta) + drag (wind - xdot), m zddot = (u_l + u_r) cos(theta) -
  drag zdot - m g, I thetaddot = arm (u_r - u_l)), each knot's thrusts held over
  ceil(dt / max_substep) equal substeps, alpha = (mass, inertia, wind) from the stored columns,
  every constant from the run's `domain` config. Judged at every substep point and at
  QUAD_REFINE cubic Hermite points between consecutive ones (exact velocities at both ends):
  the first of ground (z < 0) or obstacle (strictly inside) = collision, outside the world box =
  out_of_bounds, inside the goal disk = goal; a thrust outside [0, u_max], a non-positive
  duration or a non-finite state = invalid. Every replayed knot state is compared with the
  stored one (expected: rounding only). A second, independent integration (scipy DOP853, tight
  tolerances) of the same held thrusts reports how far the simulator's RK4 path is from the
  exact solution.

Run-time disturbances (a run with `domain.disturbance.level` > 0, docs/robustness.md): the
rollouts hold `shocks` (n, H, ds), what each step met, and `states[:, 0]` each episode's own
start; the replay applies them as the domains document them, with its own simulator:
- airplane, a row [w_x, w_y, e]: the ground velocity is v (-sin theta, cos theta) + (w_x, w_y)
  over the step, and the control that acts is clip(u + e, -u_max, u_max) (|u| <= u_max is
  checked on the commanded u);
- manip, a row [14 target offsets, log finger-friction factor, log table-friction factor]: each
  knot's servo target is clip(target + offset, joint range), and the instance's MJCF is filled
  with finger_friction x exp(column 15) and table_friction x exp(column 16) (constant over the
  rollout: checked).
A disturbed quadrotor run is not served (exit 2).

- mjcf (any MuJoCo model from a task file): the task file as the run's config holds it; the
  model loaded from its path or from the package that ships it; the task's params written into
  their named fields (a body's mass, its inertia scaled with it; an inertia factor; a geom's
  sliding friction; a joint's damping; an actuator's gain); each knot from a clean MjData with
  ceil(dt / timestep) plain `mj_step`s of dt / n; after every step (positions and contacts by
  `mj_fwdPosition`) a non-finite state is invalid, a listed joint or velocity limit left is
  out_of_bounds, a listed contact is collision, and every goal term with a tolerance within it
  is goal. Knot states compared with the stored ones (expected 0). A disturbed run is not served.
"""

import sys
from pathlib import Path
from string import Template

import numpy as np
import yaml

SUPPORTED = ("airplane", "manip", "quadrotor", "mjcf")
TICK_S = 5.0  # a replay longer than this says how far it is, on stderr (no phase silent over 10 s)


class Ticker:
    """`replayed 3/20 rollouts, 0.41/s, ETA 41 s` on stderr at most every TICK_S seconds."""

    def __init__(self, run_dir: Path, total: int):
        import time

        self.run_dir, self.total, self.clock = run_dir, total, time.monotonic
        self.started = self.last = self.clock()

    def tick(self, done: int):
        now = self.clock()
        if now - self.last < TICK_S or done >= self.total:
            return
        self.last = now
        rate = done / (now - self.started)
        eta = f", ETA {(self.total - done) / rate:.0f} s" if rate > 0 else ""
        print(f"{self.run_dir}: replayed {done}/{self.total} rollouts, {rate:.2f}/s{eta}", file=sys.stderr, flush=True)


# -- airplane ------------------------------------------------------------------------------------
def judge(run_dir: Path, sample_dt: float = 0.005):
    from scipy.integrate import solve_ivp

    cfg = run_config(run_dir)["domain"]
    goal, goal_r = np.array(cfg["goal"], float), float(cfg["goal_radius"])
    obstacles = np.array(cfg["obstacles"], float).reshape(-1, 3)
    u_max, gain_cfg = float(cfg["u_max"]), float(cfg.get("gain", 1.0))
    data = np.load(run_dir / "rollouts.npz", allow_pickle=False)
    verdicts, knot_errors = [], []
    n, H = data["controls"].shape[:2]
    shocks = data["shocks"] if "shocks" in data.files else np.zeros((n, H, 3))  # [w_x, w_y, e] per step
    ticker = Ticker(run_dir, len(data["success"]))
    for i in range(len(data["success"])):
        ticker.tick(i)
        v = float(data["speed"][i])
        gain = float(data["gain"][i]) if "gain" in data.files else gain_cfg
        steady = [float(data[k][i]) if k in data.files else 0.0 for k in ("wind_x", "wind_y")]
        drag = float(data["drag"][i]) if "drag" in data.files else 0.0
        x = data["states"][i, 0].astype(float)
        verdict, knots = False, [x]
        for u, dt, shock in zip(data["controls"][i, :, 0], data["durations"][i], shocks[i]):
            if dt <= 0:
                break
            if abs(u) > u_max + 1e-9:
                break
            wx, wy = steady[0] + float(shock[0]), steady[1] + float(shock[1])
            acting = float(np.clip(u + shock[2], -u_max, u_max))  # the actuator saturates

            def f(t, s, u=acting, wx=wx, wy=wy):
                return [-v * np.sin(s[2]) + wx, v * np.cos(s[2]) + wy, s[3], gain * u - drag * s[3]]

            ts = np.linspace(0.0, dt, max(2, int(np.ceil(dt / sample_dt)) + 1))
            sol = solve_ivp(f, (0.0, dt), x, t_eval=ts, rtol=1e-10, atol=1e-10, method="DOP853")
            xy = sol.y[:2].T
            in_goal = np.sum((xy - goal) ** 2, axis=1) <= goal_r ** 2
            in_obs = (np.any(np.sum((xy[:, None] - obstacles[None, :, :2]) ** 2, axis=2)
                             < obstacles[None, :, 2] ** 2, axis=1) if len(obstacles) else np.zeros(len(xy), bool))
            event = np.flatnonzero(in_goal | in_obs)
            x = sol.y[:, -1]
            knots.append(x)
            if event.size:
                verdict = bool(in_goal[event[0]] and not in_obs[event[0]])
                break
        verdicts.append(verdict)
        n = len(knots)
        knot_errors.append(float(np.max(np.abs(np.array(knots)[:, :2] - data["states"][i, :n, :2]))))
    return np.array(verdicts), data["success"].astype(bool), np.array(knot_errors)


def check_airplane(run_dir: Path, sample_dt: float) -> int:
    mine, stored, err = judge(run_dir, sample_dt)
    agree = mine == stored
    disturbed = "shocks" in np.load(run_dir / "rollouts.npz", allow_pickle=False).files
    print(f"{run_dir}: {int(agree.sum())}/{len(agree)} verdicts agree{' (run-time disturbances replayed)' if disturbed else ''} "
          f"(outside check: {int(mine.sum())} successes, stored: {int(stored.sum())}); "
          f"max knot position difference {err.max():.2e} m")
    for i in np.flatnonzero(~agree):
        print(f"  instance {i}: outside check says {mine[i]}, stored says {stored[i]}")
    return 0 if agree.all() else 1


# -- manip: the hand and the cylinder (MuJoCo) -----------------------------------------------------
MJCF_TEMPLATE = Path(__file__).resolve().parent.parent / "domains" / "manip" / "hand_cylinder.xml"

# What the template's placeholders are filled with besides the cylinder (the hand's sizes and servo
# gains): the documented defaults, overridden by a `domain.hand` mapping in the run's config.
HAND = {"prox_len": 0.07, "dist_len": 0.058, "finger_radius": 0.011, "mount_radius": 0.025,
        "finger_friction": 1.0, "table_friction": 0.3, "kp_slide": 2000.0, "f_slide": 60.0,
        "kp_wrist": 200.0, "f_wrist": 20.0, "kp_finger": 20.0, "f_finger": 4.0, "timestep": 0.002,
        "table_half": 0.5}
FINGERS_12_ANGLE_DEG = 140.0  # fingers 1 and 2 sit at +-140 deg from the thumb about the palm axis
# success and violations, overridden by `domain.tolerances`
TOLERANCES = {"goal_tolerance": 0.02, "final_tilt": 10.0, "max_tilt": 25.0, "rest_speed": 0.05,
              "max_penetration": 0.006, "max_table_force": 30.0}
ON_TABLE = 0.005  # m: "resting on the table" = the base centre at most this far from z = 0
# the order in which violations at the same physics step are named
VIOLATIONS = ("invalid", "tipped", "collision", "off_table")
# what a judge can say; another stored outcome (trajopt's "oracle_failure": no plan to execute) is
# compared by its success alone
JUDGE_OUTCOMES = {"goal", "timeout", *VIOLATIONS, *(f"hold_{v}" for v in (*VIOLATIONS, "unsettled"))}


def instance_mjcf(template: str, radius, length, com, mass, goal, hand) -> str:
    """The template with one cylinder (size, centre of mass in the base-centre frame) filled in.

    The centre of mass goes in as the body's `<inertial pos>` before compiling: a model compiled
    with another offset and `body_ipos` written afterwards is not the same model (the compiler
    derives per-dof quantities from the inertia, which the constraint solver uses)."""
    angle = np.deg2rad(FINGERS_12_ANGLE_DEG)
    values = dict(hand)
    values.update(radius=radius, half_length=length / 2, com_x=com[0], com_y=com[1], com_z=com[2], mass=mass,
                  ixx=mass * (3 * radius ** 2 + length ** 2) / 12.0, izz=mass * radius ** 2 / 2.0,
                  goal_x=goal[0], goal_y=goal[1], f12_x=hand["mount_radius"] * np.cos(angle),
                  f12_y=hand["mount_radius"] * np.sin(angle), f1_yaw=angle)
    return Template(template).substitute({k: repr(float(v)) for k, v in values.items()})


class HandChecker:
    """The hand's physics and judge, from the MJCF and the run's config."""

    def __init__(self, cfg: dict):
        import mujoco

        self.mj = mujoco
        self.template = MJCF_TEMPLATE.read_text()
        self.hand = {**HAND, **dict(cfg.get("hand") or {})}
        tol = dict(cfg.get("tolerances") or {})
        self.tol = {k: float(tol.get(k, v)) for k, v in TOLERANCES.items()}
        self.mass, self.goal = float(cfg["mass"]), np.asarray(cfg["goal"], float)
        self.has_hold = "hold_s" in cfg
        self.hold_s = float(cfg.get("hold_s") or 0.0)  # a run from before the hold was judged without one
        self._models = {}

    def model(self, params, friction=(1.0, 1.0)):
        """The instance's model; `friction` (finger, table) multiplies the hand's two coefficients."""
        cx, cy, cz, r, l = (float(v) for v in params)
        f1, f2 = (float(f) for f in friction)
        key = (cx, cy, cz, r, l, f1, f2)
        if key not in self._models:
            hand = dict(self.hand)
            if (f1, f2) != (1.0, 1.0):
                hand["finger_friction"], hand["table_friction"] = hand["finger_friction"] * f1, hand["table_friction"] * f2
            m = self.mj.MjModel.from_xml_string(
                instance_mjcf(self.template, r, l, (cx, cy, cz), self.mass, self.goal, hand))
            self._models = {key: (m, self._layout(m))}  # one instance at a time
        return self._models[key]

    def _layout(self, m) -> dict:
        obj = m.joint("object")
        palm = m.body("palm").id
        in_hand = np.zeros(m.nbody, bool)
        for b in range(m.nbody):  # the palm's subtree: palm and every finger link
            a = b
            while a > 0 and a != palm:
                a = m.body_parentid[a]
            in_hand[b] = a == palm
        table = m.geom("table").id
        return {"pos": int(obj.qposadr[0]), "vel": int(obj.dofadr[0]), "table": table,
                "hand_geom": in_hand[m.geom_bodyid], "table_half": np.asarray(m.geom_size[table, :2], float),
                "ctrl_range": np.asarray(m.actuator_ctrlrange, float), "nq": m.nq, "nv": m.nv, "nu": m.nu}

    # -- measurements of one physics step -------------------------------------------------
    @staticmethod
    def tilt_deg(quat) -> float:
        w, x, y, z = np.asarray(quat, float) / np.linalg.norm(quat)
        axis_z = 1.0 - 2.0 * (x * x + y * y)  # the cylinder axis's vertical component
        return float(np.degrees(np.arccos(np.clip(axis_z, -1.0, 1.0))))

    def _contacts(self, m, d, lay):
        """(deepest penetration, |net force of the hand on the table|) at this step's contacts."""
        n = d.ncon
        if n == 0:
            return 0.0, 0.0
        con = d.contact
        depth = float(max(0.0, -np.min(con.dist)))
        g1, g2 = np.asarray(con.geom1), np.asarray(con.geom2)
        hand_table = np.flatnonzero(((g1 == lay["table"]) & lay["hand_geom"][g2])
                                    | ((g2 == lay["table"]) & lay["hand_geom"][g1]))
        net = np.zeros(3)
        f6 = np.zeros(6)
        for i in hand_table:
            self.mj.mj_contactForce(m, d, int(i), f6)  # in the contact frame: normal, tangent 1, tangent 2
            frame = np.asarray(con.frame[i], float).reshape(3, 3)
            world = frame.T @ f6[:3]  # the force geom1 exerts on geom2, in world coordinates
            net += world if g2[i] == lay["table"] else -world  # on the table
        return depth, float(np.linalg.norm(net))

    def _violation(self, d, lay, depth, force, warned) -> str | None:
        p = lay["pos"]
        state = np.concatenate([d.qpos, d.qvel])
        if warned or not (np.all(np.isfinite(state)) and np.isfinite(depth) and np.isfinite(force)):
            return "invalid"
        if self.tilt_deg(d.qpos[p + 3:p + 7]) > self.tol["max_tilt"]:
            return "tipped"
        if depth > self.tol["max_penetration"] or force > self.tol["max_table_force"]:
            return "collision"
        if np.any(np.abs(d.qpos[p:p + 2]) > lay["table_half"]):
            return "off_table"
        return None

    def at_goal(self, d, lay) -> bool:
        p, v = lay["pos"], lay["vel"]
        base = np.asarray(d.qpos[p:p + 3], float)
        return bool(np.hypot(base[0] - self.goal[0], base[1] - self.goal[1]) <= self.tol["goal_tolerance"]
                    and abs(base[2]) <= ON_TABLE
                    and self.tilt_deg(d.qpos[p + 3:p + 7]) <= self.tol["final_tilt"]
                    and np.linalg.norm(d.qvel[v:v + 3]) <= self.tol["rest_speed"])

    def _steps(self, m, d, lay, commands) -> str | None:
        """Step once per row of servo commands (all of them: a knot runs to its end, where its
        state is stored); the first violation, or None."""
        mj, first = self.mj, None
        for ctrl in commands:
            d.ctrl[:] = ctrl
            before = [w.number for w in d.warning]
            t_before = d.time
            mj.mj_step(m, d)
            warned = d.time < t_before or any(w.number > b for w, b in zip(d.warning, before))
            depth, force = self._contacts(m, d, lay)
            if first is None:
                first = self._violation(d, lay, depth, force, warned)
        return first

    def replay(self, params, x0, controls, durations, n_steps, shocks=None):
        """(outcome, knot states (k + 1, nq + nv + nu), knots executed) of one stored rollout;
        `shocks` (H, 16): its run-time disturbance rows (target offsets, log friction factors)."""
        mj = self.mj
        friction = (1.0, 1.0) if shocks is None else tuple(np.exp(np.asarray(shocks[0, -2:], float)))
        m, lay = self.model(params, friction)
        nq, nv, nu = lay["nq"], lay["nv"], lay["nu"]
        ts = float(m.opt.timestep)
        d = mj.MjData(m)
        mj.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = x0[:nq], x0[nq:nq + nv]
        previous = np.asarray(x0[nq + nv:nq + nv + nu], float)  # the servo target at the start
        knots, outcome = [np.concatenate([d.qpos, d.qvel, previous])], "timeout"
        lo, hi = lay["ctrl_range"][:, 0], lay["ctrl_range"][:, 1]
        for k in range(int(n_steps)):
            target, dt = np.asarray(controls[k], float), float(durations[k])
            if not (np.isfinite(dt) and dt > 0 and np.all(np.isfinite(target))
                    and np.all(target >= lo - 1e-9) and np.all(target <= hi + 1e-9)):
                outcome = "invalid"  # nothing simulated; the state stays
                knots.append(knots[-1].copy())
                break
            if shocks is not None:  # the servo saturates at its range
                target = np.minimum(np.maximum(target + shocks[k, :nu], lo), hi)
            n = max(1, int(round(dt / ts)))
            frac = (np.arange(1, n + 1) / n)[:, None]
            commands = previous + frac * (target - previous)
            commands[-1] = target  # the ramp ends on the target itself
            status = self._steps(m, d, lay, commands)
            previous = target
            knots.append(np.concatenate([d.qpos, d.qvel, target]))
            if status is None and self.at_goal(d, lay):
                status = "goal"
            if status is not None:
                outcome = status
                break
        if outcome == "goal" and self.hold_s > 0:  # the hand keeps still: its last target, hold_s seconds
            status = self._steps(m, d, lay, np.repeat(previous[None], max(1, int(round(self.hold_s / ts))), 0))
            if status is not None:
                outcome = "hold_" + status
            elif not self.at_goal(d, lay):
                outcome = "hold_unsettled"
        return outcome, np.array(knots), len(knots) - 1


def check_manip(run_dir: Path, cfg: dict) -> int:
    try:
        checker = HandChecker(cfg["domain"])
    except ImportError as e:
        print(f"{run_dir}: the hand's check needs MuJoCo ({e})", file=sys.stderr)
        return 2
    data = np.load(run_dir / "rollouts.npz", allow_pickle=False)
    n = len(data["success"])
    stored_ok = data["success"].astype(bool)
    stored_outcome = data["outcome"].astype(str) if "outcome" in data.files else np.where(stored_ok, "goal", "?")
    mine, gaps, problems = [], [], []
    shocks = data["shocks"] if "shocks" in data.files else None
    ticker = Ticker(run_dir, n)
    for i in range(n):
        ticker.tick(i)
        n_steps = int(data["n_steps"][i])
        own = None if shocks is None else shocks[i]
        if own is not None and n_steps and not np.all(own[:n_steps, -2:] == own[0, -2:]):
            problems.append((i, "its friction factors change within the rollout (they are one per rollout)"))
        outcome, knots, executed = checker.replay(data["params"][i], data["states"][i, 0], data["controls"][i],
                                                  data["durations"][i], n_steps, own)
        mine.append(outcome)
        gaps.append(float(np.max(np.abs(knots - data["states"][i, :len(knots)]))))
        why = []
        if (outcome == "goal") != stored_ok[i]:
            why.append(f"success {outcome == 'goal'} vs stored {bool(stored_ok[i])}")
        if outcome != stored_outcome[i] and stored_outcome[i] in JUDGE_OUTCOMES:
            why.append(f"outcome {outcome} vs stored {stored_outcome[i]}")
        if executed != n_steps:
            why.append(f"episode ends after knot {executed}, stored after {n_steps}")
        if why:
            problems.append((i, "; ".join(why)))
    mine = np.array(mine)
    agree = n - len(problems)
    hold = f"hold {checker.hold_s:g} s" if checker.has_hold else "no domain.hold_s in the config: no hold, as the run was judged"
    if shocks is not None:
        hold += "; run-time disturbances replayed from the stored shocks"
    print(f"{run_dir}: {agree}/{n} verdicts agree (hand, MuJoCo replay; {hold}; outside check: "
          f"{int(np.sum(mine == 'goal'))} successes, stored: {int(stored_ok.sum())}); "
          f"max knot state difference {max(gaps) if gaps else 0.0:.2e}")
    for i in range(n):
        mark = "ok" if all(i != j for j, _ in problems) else "DISAGREES"
        print(f"  instance {i}: {mark}: outside check {mine[i]}, stored {stored_outcome[i]}, "
              f"{int(data['n_steps'][i])} knots, knot states differ by {gaps[i]:.2e}")
    for i, why in problems:
        print(f"  instance {i} disagrees: {why}")
    return 0 if not problems else 1


# -- quadrotor: the planar quadrotor (numpy RK4, Hermite-refined judge) ----------------------------
QUAD_REFINE = 8  # judged points per substep interval, as the domain defines success
# constants the run's config may leave out: the domain's documented defaults
QUAD_DEFAULTS = {"arm": 0.2, "drag": 0.3, "gravity": 9.81, "max_substep": 0.02, "obstacles": [],
                 "world": [-1.0, 10.0, 5.0]}
# what the judge can say; another stored outcome (trajopt's "oracle_failure") is compared by success
QUAD_OUTCOMES = {"goal", "collision", "out_of_bounds", "invalid", "timeout"}


class QuadrotorChecker:
    def __init__(self, cfg: dict):
        c = {**QUAD_DEFAULTS, **cfg}
        self.arm, self.drag, self.g = float(c["arm"]), float(c["drag"]), float(c["gravity"])
        self.max_substep, self.u_max = float(c["max_substep"]), float(c["u_max"])
        self.goal, self.goal_r = np.asarray(c["goal"], float), float(c["goal_radius"])
        self.obstacles = np.asarray(c["obstacles"] or [], float).reshape(-1, 3)
        self.x_lo, self.x_hi, self.z_hi = (float(v) for v in c["world"])

    def f(self, s, u, p):
        m, inertia, wind = p
        thrust = u[0] + u[1]
        return np.array([s[3], s[4], s[5], (-thrust * np.sin(s[2]) + self.drag * (wind - s[3])) / m,
                         (thrust * np.cos(s[2]) - self.drag * s[4]) / m - self.g, self.arm * (u[1] - u[0]) / inertia])

    def hold(self, x, u, dt, p):
        """RK4 substep points (n + 1, 6) of one held thrust pair."""
        n = max(1, int(np.ceil(dt / self.max_substep - 1e-9)))
        h = dt / n
        points = [x]
        for _ in range(n):
            k1 = self.f(x, u, p)
            k2 = self.f(x + 0.5 * h * k1, u, p)
            k3 = self.f(x + 0.5 * h * k2, u, p)
            k4 = self.f(x + h * k3, u, p)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            points.append(x)
        return np.array(points), h

    def judge(self, points, h):
        """The first event on the refined path after points[0]: an outcome or None."""
        if not np.all(np.isfinite(points)):
            return "invalid"
        s = np.arange(1, QUAD_REFINE + 1) / QUAD_REFINE
        for a, b in zip(points[:-1], points[1:]):
            for t in s:  # cubic Hermite between two substep points, ending on b
                xz = ((2 * t ** 3 - 3 * t ** 2 + 1) * a[:2] + (t ** 3 - 2 * t ** 2 + t) * h * a[3:5]
                      + (-2 * t ** 3 + 3 * t ** 2) * b[:2] + (t ** 3 - t ** 2) * h * b[3:5])
                if xz[1] < 0 or any((xz[0] - ox) ** 2 + (xz[1] - oz) ** 2 < r ** 2 for ox, oz, r in self.obstacles):
                    return "collision"
                if xz[0] < self.x_lo or xz[0] > self.x_hi or xz[1] > self.z_hi:
                    return "out_of_bounds"
                if (xz[0] - self.goal[0]) ** 2 + (xz[1] - self.goal[1]) ** 2 <= self.goal_r ** 2:
                    return "goal"
        return None

    def replay(self, p, x0, controls, durations, n_steps):
        """(outcome, knot states, largest RK4-vs-DOP853 position gap) of one stored rollout."""
        from scipy.integrate import solve_ivp

        x, knots, outcome, gap = np.asarray(x0, float), [np.asarray(x0, float)], "timeout", 0.0
        for k in range(int(n_steps)):
            u, dt = np.asarray(controls[k], float), float(durations[k])
            if not (np.isfinite(dt) and dt > 0 and np.all(np.isfinite(u)) and np.all(u >= -1e-9)
                    and np.all(u <= self.u_max + 1e-9)):
                outcome = "invalid"
                knots.append(x.copy())
                break
            points, h = self.hold(x, u, dt, p)
            exact = solve_ivp(lambda t, s: self.f(s, u, p), (0.0, dt), x, rtol=1e-11, atol=1e-11, method="DOP853")
            gap = max(gap, float(np.max(np.abs(exact.y[:2, -1] - points[-1, :2]))))
            x = points[-1]
            knots.append(x)
            status = self.judge(points, h)
            if status is not None:
                outcome = status
                break
        return outcome, np.array(knots), gap


def check_quadrotor(run_dir: Path, cfg: dict) -> int:
    try:
        checker = QuadrotorChecker(cfg["domain"])
    except KeyError as e:
        print(f"{run_dir}: its domain config has no {e.args[0]!r}, which the quadrotor's judge needs", file=sys.stderr)
        return 2
    data = np.load(run_dir / "rollouts.npz", allow_pickle=False)
    if "shocks" in data.files:
        print(f"{run_dir}: a disturbed quadrotor run (rollouts.npz holds shocks) is not served by this checker",
              file=sys.stderr)
        return 2
    n = len(data["success"])
    stored_ok = data["success"].astype(bool)
    stored_outcome = data["outcome"].astype(str)
    params = np.column_stack([data["mass"], data["inertia"], data["wind"]])
    mine, gaps, exact_gaps, problems = [], [], [], []
    ticker = Ticker(run_dir, n)
    for i in range(n):
        ticker.tick(i)
        n_steps = int(data["n_steps"][i])
        outcome, knots, exact = checker.replay(params[i], data["states"][i, 0], data["controls"][i],
                                               data["durations"][i], n_steps)
        mine.append(outcome)
        gaps.append(float(np.max(np.abs(knots - data["states"][i, :len(knots)]))))
        exact_gaps.append(exact)
        why = []
        if (outcome == "goal") != stored_ok[i]:
            why.append(f"success {outcome == 'goal'} vs stored {bool(stored_ok[i])}")
        if outcome != stored_outcome[i] and stored_outcome[i] in QUAD_OUTCOMES:
            why.append(f"outcome {outcome} vs stored {stored_outcome[i]}")
        if len(knots) - 1 != n_steps:
            why.append(f"episode ends after knot {len(knots) - 1}, stored after {n_steps}")
        if why:
            problems.append((i, "; ".join(why)))
    print(f"{run_dir}: {n - len(problems)}/{n} verdicts agree (quadrotor, numpy RK4 replay; outside check: "
          f"{sum(o == 'goal' for o in mine)} successes, stored: {int(stored_ok.sum())}); "
          f"max knot state difference {max(gaps) if gaps else 0.0:.2e}; "
          f"RK4 vs DOP853 position gap per knot at most {max(exact_gaps) if exact_gaps else 0.0:.2e} m")
    for i, why in problems:
        print(f"  instance {i} disagrees: {why}")
    return 0 if not problems else 1


# -- mjcf: any MuJoCo model from a task file (plain mj_step, the judge read from the task file) ------
MJCF_OUTCOMES = {"goal", "collision", "out_of_bounds", "invalid", "timeout"}


class MjcfChecker:
    """The task file's model, fields, failures and goal region, read here from the run's config."""

    def __init__(self, task: dict, task_dir: Path):
        import importlib.util

        import mujoco

        self.mj = mujoco
        model = task["model"]
        if "path" in model:
            path = Path(model["path"]).expanduser()
            path = next((p for p in (path, task_dir / path, Path.cwd() / path) if p.is_file()), path)
        else:
            spec = importlib.util.find_spec(model["package"])
            path = Path(list(spec.submodule_search_locations)[0]) / model["file"]
        self.path = path
        self.model = mujoco.MjModel.from_xml_path(str(path))
        self.base_model = mujoco.MjModel.from_xml_path(str(path))
        m = self.model
        self.data = mujoco.MjData(m)
        self.base_dt = float(m.opt.timestep)
        self.params = list((task.get("params") or {}).items())
        self.terms = task["goal"]
        failure = task.get("failure") or {}
        J = mujoco.mjtObj.mjOBJ_JOINT
        self.limits = [(m.jnt_qposadr[mujoco.mj_name2id(m, J, n)], lo, hi)
                       for n, (lo, hi) in (failure.get("joint_limits") or {}).items()]
        self.limits += [(m.nq + m.jnt_dofadr[mujoco.mj_name2id(m, J, n)], lo, hi)
                        for n, (lo, hi) in (failure.get("velocity_limits") or {}).items()]
        G = mujoco.mjtObj.mjOBJ_GEOM
        self.contacts = [(mujoco.mj_name2id(m, G, a), -1 if b == "*" else mujoco.mj_name2id(m, G, b))
                         for a, b in (failure.get("contacts") or [])]
        self.unlimited_hinges = {int(m.jnt_qposadr[j]) for j in range(m.njnt)
                                 if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and not m.jnt_limited[j]}
        self.goal_center = (task.get("goal_range") or {}).get("center")

    def apply(self, values: dict):
        mj, m, base = self.mj, self.model, self.base_model
        for name, p in self.params:
            v = float(values[name])
            if p["field"] == "body_mass":
                i = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, p["element"])
                m.body_mass[i], m.body_inertia[i] = v, base.body_inertia[i] * (v / base.body_mass[i])
            elif p["field"] == "body_inertia":
                i = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, p["element"])
                m.body_inertia[i] = base.body_inertia[i] * v
            elif p["field"] == "geom_friction":
                m.geom_friction[mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, p["element"]), 0] = v
            elif p["field"] == "dof_damping":
                m.dof_damping[m.jnt_dofadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, p["element"])]] = v
            else:  # actuator_gain (and a position servo's matching bias)
                a = mj.mj_name2id(m, mj.mjtObj.mjOBJ_ACTUATOR, p["element"])
                servo = (base.actuator_biastype[a] == mj.mjtBias.mjBIAS_AFFINE
                         and base.actuator_biasprm[a, 1] == -base.actuator_gainprm[a, 0])
                m.actuator_gainprm[a, 0] = v
                if servo:
                    m.actuator_biasprm[a, 1] = -v

    def in_goal(self, x, target) -> bool:
        mj, m, d = self.mj, self.model, self.data
        for t in self.terms:
            if t.get("tolerance") is None:
                continue
            kind = t["term"]
            if kind in ("joint_pos", "joint_vel"):
                j = mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, t["joint"])
                col = m.jnt_qposadr[j] if kind == "joint_pos" else m.nq + m.jnt_dofadr[j]
                r = x[col] - float(t.get("target", 0.0))
                if kind == "joint_pos" and col in self.unlimited_hinges:
                    r = (r + np.pi) % (2 * np.pi) - np.pi
                norm = abs(r)
            else:
                if kind == "site_pos":
                    pos = d.site_xpos[mj.mj_name2id(m, mj.mjtObj.mjOBJ_SITE, t["site"])]
                else:
                    pos = d.xpos[mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, t["body"])]
                goal = target if t["target"] == "goal" else np.asarray(t["target"], float)
                axes = list(t.get("axes", (0, 1, 2)))
                norm = float(np.linalg.norm((pos - goal)[axes]))
            if norm > float(t["tolerance"]):
                return False
        return True

    def judge(self, target):
        mj, m, d = self.mj, self.model, self.data
        x = np.concatenate([d.qpos, d.qvel, d.act])
        if not np.all(np.isfinite(x)):
            return "invalid"
        mj.mj_fwdPosition(m, d)
        if any(not lo <= x[col] <= hi for col, lo, hi in self.limits):
            return "out_of_bounds"
        for k in range(d.ncon):
            c = d.contact[k]
            if c.dist <= 0 and any(a in (c.geom1, c.geom2) and (b < 0 or b in (c.geom1, c.geom2))
                                   for a, b in self.contacts):
                return "collision"
        return "goal" if self.in_goal(x, target) else None

    def replay(self, x0, controls, durations, n_steps, target):
        mj, m, d = self.mj, self.model, self.data
        nq, nv = m.nq, m.nv
        low, high = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
        x, knots, outcome = np.asarray(x0, float), [np.asarray(x0, float)], "timeout"
        for k in range(int(n_steps)):
            u, dt = np.asarray(controls[k], float), float(durations[k])
            if not (np.isfinite(dt) and dt > 0 and np.all(np.isfinite(u)) and np.all(u >= low - 1e-9)
                    and np.all(u <= high + 1e-9)):
                outcome = "invalid"
                knots.append(x.copy())
                break
            n = max(1, int(np.ceil(dt / self.base_dt - 1e-9)))
            m.opt.timestep = dt / n
            mj.mj_resetData(m, d)  # every knot from a clean MjData, as the task format defines
            d.qpos[:], d.qvel[:] = x[:nq], x[nq:nq + nv]
            if m.na:
                d.act[:] = x[nq + nv:]
            d.ctrl[:] = u
            status = None
            for _ in range(n):
                mj.mj_step(m, d)
                status = self.judge(target)
                if status is not None:
                    break
            x = np.concatenate([d.qpos, d.qvel, d.act])
            knots.append(x)
            if status is not None:
                outcome = status
                break
        return outcome, np.array(knots)


def check_mjcf(run_dir: Path, cfg: dict) -> int:
    task = (cfg.get("domain") or {}).get("task")
    task = task if isinstance(task, dict) else cfg.get("task")
    if not isinstance(task, dict):
        print(f"{run_dir}: its config holds no task file (domain.task / task)", file=sys.stderr)
        return 2
    task_dir = Path((cfg.get("domain") or {}).get("task_dir") or Path(__file__).resolve().parent.parent / "conf" / "task")
    data = np.load(run_dir / "rollouts.npz", allow_pickle=False)
    if "shocks" in data.files:
        print(f"{run_dir}: a disturbed mjcf run is not served by this checker", file=sys.stderr)
        return 2
    checker = MjcfChecker(task, task_dir)
    n = len(data["success"])
    stored_ok, stored_outcome = data["success"].astype(bool), data["outcome"].astype(str)
    problems, gaps, mine = [], [], []
    for i in range(n):
        target = np.array(checker.goal_center if checker.goal_center is not None else (0.0, 0.0, 0.0), float)
        for a, axis in enumerate("xyz"):
            if f"goal_{axis}" in data.files:
                target[a] = float(data[f"goal_{axis}"][i])
        checker.apply({name: data[name][i] for name, _ in checker.params})
        n_steps = int(data["n_steps"][i])
        outcome, knots = checker.replay(data["states"][i, 0], data["controls"][i], data["durations"][i], n_steps,
                                        target)
        mine.append(outcome)
        gaps.append(float(np.max(np.abs(knots - data["states"][i, :len(knots)]))))
        why = []
        if (outcome == "goal") != stored_ok[i]:
            why.append(f"success {outcome == 'goal'} vs stored {bool(stored_ok[i])}")
        if outcome != stored_outcome[i] and stored_outcome[i] in MJCF_OUTCOMES:
            why.append(f"outcome {outcome} vs stored {stored_outcome[i]}")
        if len(knots) - 1 != n_steps:
            why.append(f"episode ends after knot {len(knots) - 1}, stored after {n_steps}")
        if why:
            problems.append((i, "; ".join(why)))
    print(f"{run_dir}: {n - len(problems)}/{n} verdicts agree (mjcf {task.get('name')}, plain mj_step replay of "
          f"{checker.path.name}; outside check: {sum(o == 'goal' for o in mine)} successes, stored: "
          f"{int(stored_ok.sum())}); max knot state difference {max(gaps) if gaps else 0.0:.2e}")
    for i, why in problems:
        print(f"  instance {i} disagrees: {why}")
    return 0 if not problems else 1


def run_config(run_dir: Path) -> dict:
    """A train.py run's `.hydra/config.yaml`, or a benchmark sub-directory's `config.yaml`."""
    for path in (run_dir / ".hydra" / "config.yaml", run_dir / "config.yaml"):
        if path.is_file():
            return yaml.safe_load(path.read_text())
    print(f"error: {run_dir} has no .hydra/config.yaml or config.yaml (not a run directory)", file=sys.stderr)
    raise SystemExit(2)


def run_domain(run_dir: Path) -> str:
    cfg = run_config(run_dir)
    target = str((cfg.get("domain") or {}).get("_target_", ""))
    parts = target.split(".")
    return parts[1] if len(parts) > 2 and parts[0] == "domains" else target


def main(argv):
    if not argv:
        print("usage: check_rollouts.py RUN_DIR [sample_dt=0.005]", file=sys.stderr)
        return 2
    run_dir = Path(argv[0])
    sample_dt = float(argv[1].split("=", 1)[1]) if len(argv) > 1 else 0.005
    domain = run_domain(run_dir)
    checks = {"airplane": lambda: check_airplane(run_dir, sample_dt),
              "manip": lambda: check_manip(run_dir, run_config(run_dir)),
              "quadrotor": lambda: check_quadrotor(run_dir, run_config(run_dir)),
              "mjcf": lambda: check_mjcf(run_dir, run_config(run_dir))}
    if domain in checks:
        import zipfile

        try:
            return checks[domain]()
        except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError) as exc:  # a damaged or cut file
            print(f"error: {run_dir / 'rollouts.npz'}: unreadable or incomplete ({type(exc).__name__}: "
                  f"{' '.join(str(exc).split())})", file=sys.stderr)
            return 2
    print(f"{run_dir}: domain {domain!r} is not served by this checker (it serves: {', '.join(SUPPORTED)})",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
