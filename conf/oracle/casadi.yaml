# CasADi + IPOPT, direct multiple shooting, free final time (airplane).
_target_: domains.airplane.oracle.AirplaneOracle
n_knots: 21
substeps: 4             # RK4 substeps per interval inside the NLP
obstacle_margin: 0.5    # metres of clearance required at every NLP substep
uncertain_obstacle_margin: 1.0   # instead, with more uncertain parameters than [speed] (domain.uncertain): feedback flies each plan under other wind, gain and drag (chosen on development instances, test_seed=1); null: obstacle_margin
uncertain_u_margin: 0.85        # and plans keep |u| <= this fraction of u_max: headroom for the feedback, since gain varies (chosen on development instances, test_seed=1)
goal_fraction: 0.5      # final knot within this fraction of the goal radius
w_clear: 0.1            # weight of the (saturated, knot-averaged) clearance reward
clear_saturation: 5.0
v_ref: 15.0             # effort term is scaled by (v_ref / v)^3
time_bounds: [0.9, 1.6] # T within these multiples of distance / v (plus turning time)
n_retries: 2            # extra initial guesses (paths bent left / right) after a failure
retry_bulge: 8.0
max_iter: 1000
max_cpu_time: 10.0      # seconds per IPOPT solve
# partial setting: the M-sample robust NLP (Eqn. 3) is built once, up front (null: on first use)
robust_samples: ${oc.select:setting.n_samples,null}
robust_goal_softness: 0.1   # m^2: soft-min temperature of each sample's goal distance
robust_goal_window: 8       # each sample must pass the goal disk within the last intervals
robust_max_iter: 150        # IPOPT iterations of a robust solve: the solved ones need far fewer, a hard one fails fast (chosen on development instances, test_seed=1)
robust_max_dropped: 1       # no plan robust to all M samples: drop up to this many extreme gains, most sluggish first (scenario approach; chosen on development instances, test_seed=1)
robust_u_margin: 1.0        # robust plans keep |u| <= this fraction of u_max, headroom for feedback (1.0 chosen on development instances, test_seed=1: 0.85 failed more calls and did not help TOIL)
