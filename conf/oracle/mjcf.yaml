# domain=mjcf's oracle (domains/mjcf/oracle.py): CEM over batched mujoco.rollout seeding iLQR on
# mjd_transitionFD derivatives; robust (every posterior sample, one control sequence) in the partial setting.
_target_: domains.mjcf.oracle.MjcfOracle
n_knots: null             # null: the task's horizon + 1
cem_samples: 48
cem_elites: 8
cem_iterations: 4
cem_std: 0.6              # in the squashed control's units (u = mid + half tanh(v))
ilqr_iterations: 30
ilqr_tolerance: 1.0e-4    # stop when a step improves the cost by less than this fraction
n_restarts: 3             # fresh CEM populations after a plan that misses the goal
mu_init: 1.0e-3
saturation_weight: 1.0e-4
