# Paper section 5.1: fly at constant speed around circular obstacles into a goal disk.
_target_: domains.airplane.domain.AirplaneDomain
start: [0.0, 0.0, 0.0, 0.0]     # [x, y, theta, thetadot]; theta = 0 faces +y
goal: [0.0, 100.0]
goal_radius: 2.0
obstacles:                      # [x, y, r]
  - [1.5, 20.0, 4.0]
  - [-4.0, 42.0, 4.0]
  - [3.5, 62.0, 4.0]
  - [-2.0, 82.0, 3.0]
speed_range: [5.0, 30.0]        # the dynamics parameter v ~ U(speed_range)
# the uncertain (and observed) parameters of the observable setting, any subset of speed, gain,
# wind_x, wind_y, drag; the condition is their vector in this order (docs/airplane.md)
uncertain: [speed]              # the default: params [speed, gain], the paper's setting
gain_range: [0.8, 1.2]          # gain ~ U(gain_range) when uncertain lists gain
wind_range: [-1.0, 1.0]         # m/s, each of wind_x, wind_y ~ U(wind_range): a steady wind added to the ground velocity
drag_range: [0.0, 0.2]          # 1/s, drag ~ U(drag_range): thetadot' = gain * u - drag * thetadot
# ranges chosen on development instances (test_seed=1): wide enough to matter, narrow enough that the oracle still plans every draw
# selection with more uncertain parameters than [speed] (the default [speed] keeps the paper's rule): the TVLQR
# feedback covers gain, wind and drag, so their condition columns weigh this much beside the speed's 1, and
# an uncovered state takes the plan with the nearest knot (chosen on development instances, test_seed=1)
uncertain_weight: 0.1
uncertain_fallback: nearest_knot   # least_score | nearest_knot
gain: 1.0                       # d(thetadot)/dt = gain * u
u_max: 3.0                      # |u| bound, part of success
thetadot_max: 1.5               # the oracle's turn-rate bound
max_substep: 0.05               # RK4 substep bound of the simulator (s)
dt_clip: [0.5, 1.5]             # feedback may scale a knot's duration within this range
lqr_q: [1.0, 1.0, 10.0, 1.0]
lqr_r: [1.0, 10.0]              # [u, dt]
lqr_qf: [100.0, 100.0, 10.0, 1.0]
# setting=partial: the policy observes the mass m; the hidden parameter is the control gain
mass_range: [0.5, 2.0]          # o = m ~ U(mass_range), relative to a unit-mass airframe
partial_speed: 15.0             # speed is fixed (known) in the partial setting
gain_scale: 1.0                 # median gain of a unit-mass airframe
gain_log_std: 0.25              # gain | m ~ LogNormal(median gain_scale / m, this log-std)
# run-time disturbances (docs/robustness.md; domains/airplane/disturbance.py): off at level 0, the paper's setting
disturbance:
  level: 0.0                    # scales every magnitude below (dimensionless); scripts/robustness.py sweeps it
  wind_std: 0.1                 # m/s: the rollout's steady wind, per component, at level 1
  gust_std: 0.1                 # m/s: the per-step gust (AR(1), held over a step), per component, at level 1
  gust_correlation: 0.8         # the gust's AR(1) coefficient from one step to the next, in [0, 1)
  actuator_std: 0.03            # units of u: noise on each step's control (saturated at u_max), at level 1
  # magnitudes chosen on development instances (test_seed=1): level 1 is where TOIL still holds and the table has fallen (docs/robustness.md)
