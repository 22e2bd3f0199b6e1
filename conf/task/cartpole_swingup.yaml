# dm_control's cart-pole swing-up (dm_control/suite/cartpole.xml, unchanged): from hanging at
# rest, bring the pole upright and nearly still. docs/mjcf.md explains every key.
name: cartpole_swingup
model: {package: dm_control, file: suite/cartpole.xml}
knot_duration: 0.1        # s a control is held (10 of the model's 0.01 s steps)
horizon: 30               # knots of an oracle plan (3 s)
initial:
  qpos: {hinge_1: 3.141592653589793}   # hanging down (the model's qpos0 is upright)
goal:                     # weighted residuals (oracle cost); the ones with a tolerance make the goal region
  - {term: joint_pos, joint: hinge_1, target: 0.0, tolerance: 0.25, weight: 1.0}   # rad, wrapped
  - {term: joint_vel, joint: hinge_1, target: 0.0, tolerance: 1.5, weight: 0.1}   # rad/s
  - {term: joint_vel, joint: slider, target: 0.0, tolerance: 1.5, weight: 0.05}    # m/s
  - {term: joint_pos, joint: slider, target: 0.0, weight: 0.05}                    # stay central (cost only)
  - {term: ctrl, weight: 0.01}
failure:
  joint_limits: {slider: [-1.6, 1.6]}   # m: the cart must not reach its rail's stops (1.8)
params:                   # alpha, uniform over these ranges (stated before any final run)
  pole_mass: {field: body_mass, element: pole_1, range: [0.05, 0.3]}     # kg (model: 0.1)
  cart_damping: {field: dof_damping, element: slider, range: [0.0, 1.0]}  # N s/m (model: 5e-4)
partial:                  # setting=partial: the pole's mass read with noise, the damping hidden
  observed: {pole_mass: 0.01}
  prior: {cart_damping: [0.0, 1.0]}
cost: {running: 0.2, terminal: 100.0}
lqr: {q: 1.0, qv: 0.1, r: 0.1, goal: 10.0}
