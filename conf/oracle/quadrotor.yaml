# The quadrotor's default oracle (config.yaml picks conf/oracle/<domain>.yaml): CasADi/IPOPT,
# direct multiple shooting, free final time (domains/quadrotor/oracle.py).
_target_: domains.quadrotor.oracle.QuadrotorOracle
n_knots: 21
substeps: 4             # RK4 substeps per interval inside the NLP
obstacle_margin: 0.2    # m of clearance from every obstacle at every NLP substep
ground_margin: 0.2      # m from the ground and the walls
goal_fraction: 0.5      # final knot within this fraction of the goal radius
thrust_margin: 0.1      # plans keep thrust within [0.1, 0.9] x u_max: headroom for feedback
theta_max: 0.8          # rad, tilt bound at the knots
thetadot_max: 4.0       # rad/s
w_rate: 0.05            # weight of thetadot^2
w_clear: 0.5            # weight of the (saturated, knot-averaged) clearance reward
clear_saturation: 1.0   # m
cruise_speed: 3.0       # m/s of the initial guess
time_bounds: [0.3, 8.0] # s, the plan's total time
n_retries: 2            # extra initial guesses (bent left / right) after a failure
retry_bulge: 1.0        # m
max_iter: 500
max_cpu_time: 5.0       # s per IPOPT solve
# partial setting: the M-sample robust NLP (Eqn. 3) is built once, up front (null: on first use)
robust_samples: ${oc.select:setting.n_samples,null}
robust_goal_fraction: 0.9   # every sample's final knot within this fraction of the goal radius
robust_mu_init: 1.0e-3      # IPOPT's first barrier parameter: the robust solve starts from the nominal plan
robust_max_iter: 300
