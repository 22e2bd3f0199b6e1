# dm_control's two-link planar reacher (dm_control/suite/reacher.xml, unchanged): bring the
# fingertip to a target drawn over the workspace and arrive slowly. docs/mjcf.md explains every key.
name: reacher
model: {package: dm_control, file: suite/reacher.xml}
knot_duration: 0.1        # s (5 of the model's 0.02 s steps)
horizon: 20               # knots (2 s)
initial:
  qpos: {shoulder: 0.0, wrist: 0.0}   # the arm stretched along +x, at rest
goal:
  - {term: body_pos, body: finger, target: goal, axes: [0, 1], tolerance: 0.025, weight: 100.0}   # m, in the plane: dm_control reacher-hard (target .015 + finger .01)
  - {term: joint_vel, joint: shoulder, target: 0.0, tolerance: 2.0, weight: 0.01}            # rad/s
  - {term: joint_vel, joint: wrist, target: 0.0, tolerance: 2.0, weight: 0.01}
  - {term: ctrl, weight: 0.01}
goal_range:               # targets uniform over the annulus' area around the shoulder, z fixed
  center: [0.0, 0.0, 0.01]
  annulus: [0.06, 0.20]   # m (the fingertip reaches 0.24 stretched, about 0.02 folded)
params:                   # alpha, uniform over these ranges (stated before any final run)
  arm_mass: {field: body_mass, element: arm, range: [0.02, 0.08]}       # kg (model: 0.042)
  hand_mass: {field: body_mass, element: hand, range: [0.02, 0.08]}     # kg (model: 0.036)
  shoulder_damping: {field: dof_damping, element: shoulder, range: [0.002, 0.03]}   # N m s/rad (model: 0.01)
  wrist_damping: {field: dof_damping, element: wrist, range: [0.002, 0.03]}
partial:                  # setting=partial: the target seen exactly, the masses with noise, the damping hidden
  observed: {arm_mass: 0.003, hand_mass: 0.003}
features: [finger]        # pytorch-kinematics: the fingertip's position minus the target
cost: {running: 0.05, terminal: 20.0}
lqr: {q: 1.0, qv: 0.1, r: 0.1, goal: 100.0}
