# Paper section 5.2: a BarrettHand-like hand (MuJoCo, primitives only) moves a cylinder whose
# centre of mass alpha = (Cx, Cy, Cz) varies; see docs/manip.md. Lengths in metres.
_target_: domains.manip.domain.ManipDomain
radius: 0.035            # observable setting: the cylinder's size is fixed
length: 0.16
mass: 0.4                # kg
goal: [0.2, 0.0]         # where the cylinder's base centre must end (the cylinder starts at [0, 0])
radius_range: [0.03, 0.04]   # setting=partial: o = (r, l) ~ uniform over these ranges
length_range: [0.13, 0.17]
com_clip: 0.95           # observable: alpha uniform over the cylinder's volume within this x r of its axis (beyond ~0.98 r it tips over by itself)
posterior_clip: 0.85     # P(alpha | o) is clipped radially to this x r (a COM on the rim balances the cylinder on its edge)
dt_range: [0.02, 1.0]    # a knot's duration dt, s
fixed_com: null          # [cx, cy, cz]: every task uses this COM (must lie inside the cylinder)
feedback_gain: 0.0       # local controllers shift the palm target by this x the cylinder's planar deviation (chosen on development instances, test_seed=1: 1.0 gave 44/50, 0.0 48/50; docs/manip.md)
n_threads: 2             # mujoco.rollout threads
fingertip_features: false  # true: the 3 fingertips' positions relative to the cylinder (9 features, pytorch-kinematics; docs/manip.md)
hold_s: 1.0              # s: a goal counts only if, after the last knot, the hand keeps its last target this long and the cylinder stays at the goal, upright, at rest (0: no hold; docs/manip.md)
tolerances:              # success and violations (docs/manip.md)
  goal_tolerance: 0.02   # base centre within this of the goal (m), resting on the table
  final_tilt: 10.0       # deg, at the end
  max_tilt: 25.0         # deg, at every physics step ("never tipped")
  rest_speed: 0.05       # m/s, at the end
  max_penetration: 0.006 # m, any contact at any step
  max_table_force: 30.0  # N, hand on table at any step
  lift_height: 0.01      # m: a rollout "lifted" if the base rose above this (push/lift report)
bandwidth_candidates: [0.125*median, 0.25*median, 0.5*median]   # what detector.bandwidth=auto tries here (chosen on development instances, test_seed=1: the airplane's list picked the median, 17/50)
selection:               # TOIL's selection variant here, chosen on development instances (test_seed=1; detector.<key>=... wins; docs/manip.md has the measurements)
  condition_weight: 5.0  # alpha's 3 standardized columns x 5 against the 25 state columns (paper: 1)
  sticky: true           # keep the current controller while it covers, and when none covers (paper: false)
  progress: true         # a kept controller's knot advances along its plan (paper: nearest knot by state)
  knot_query: true       # a forest / MLP feed-forward is queried at its knot, so it advances too
  fallback: nearest_knot # when nothing covers (step 0: the home state, where no kernel window reaches): the nearest knot's controller (paper: least MMD)
register_start: false    # true: a plan runs in the goal frame of the cylinder's start pose (domains/manip/registration.py; off: the paper's setting)
disturbance:             # run-time disturbances (docs/robustness.md; domains/manip/disturbance.py): off at level 0, the paper's setting
  level: 0.0             # scales every magnitude below (dimensionless); scripts/robustness.py sweeps it
  pose_std: 0.01         # m: the cylinder starts offset by this per planar component, at level 1
  yaw_std: 0.3           # rad: ... and turned about its axis by this, at level 1
  palm_noise: 0.002      # m: each knot's palm slide targets are offset by this noise (clipped to the ranges), at level 1
  joint_noise: 0.02      # rad: ... and its 11 hinge targets by this, at level 1
  friction_log_std: 0.15 # finger and table friction each x exp(this x N(0, 1)) per rollout, at level 1
