# The CasADi/IPOPT oracle, warm-started from the nearest stored solution (primal + dual,
# warm_start_init_point, small mu_init); same NLP, same verification. The fastest online
# optimizer here (scripts/bench_policy.py). Falls back to cold attempts when a warm one fails.
defaults:
  - casadi
  - _self_
_target_: domains.airplane.fast_oracle.WarmStartAirplaneOracle
mu_init: 1.0e-6
bound_push: 1.0e-6
remember: true      # every solution found is stored for later solves
