domain:
  _target_: domains.airplane.domain.AirplaneDomain
  start:
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  goal:
  - 0.0
  - 100.0
  goal_radius: 2.0
  obstacles:
  - - 1.5
    - 20.0
    - 4.0
  - - -4.0
    - 42.0
    - 4.0
  - - 3.5
    - 62.0
    - 4.0
  - - -2.0
    - 82.0
    - 3.0
  speed_range:
  - 5.0
  - 30.0
  uncertain:
  - speed
  gain_range:
  - 0.8
  - 1.2
  wind_range:
  - -1.0
  - 1.0
  drag_range:
  - 0.0
  - 0.2
  uncertain_weight: 0.1
  uncertain_fallback: nearest_knot
  gain: 1.0
  u_max: 3.0
  thetadot_max: 1.5
  max_substep: 0.05
  dt_clip:
  - 0.5
  - 1.5
  lqr_q:
  - 1.0
  - 1.0
  - 10.0
  - 1.0
  lqr_r:
  - 1.0
  - 10.0
  lqr_qf:
  - 100.0
  - 100.0
  - 10.0
  - 1.0
  mass_range:
  - 0.5
  - 2.0
  partial_speed: 15.0
  gain_scale: 1.0
  gain_log_std: 0.25
  disturbance:
    level: 0.0
    wind_std: 0.1
    gust_std: 0.1
    gust_correlation: 0.8
    actuator_std: 0.03
setting:
  name: partial
  n_samples: 5
algo:
  name: toil
  _target_: toil.algorithms.toil.run
  max_passes: 0
  coverage: sequential
  target_success: 0.95
  confidence: 0.95
  max_oracle_calls: 100
  fresh_per_pass: 20
  n_certify: null
  max_certify: 400
  call_from: first_uncovered
  call_uncovered: false
learner:
  _target_: toil.generator.ControllerSpec
  name: tvlqr
  regressor: null
  feedback: true
detector:
  _target_: toil.detectors.GaussianMMD
  name: mmd
  bandwidth: auto
  candidates: null
  condition_weight: 4
  sticky: true
  progress: true
  knot_query: null
  fallback: null
  identify: library
oracle:
  _target_: domains.airplane.oracle.AirplaneOracle
  n_knots: 21
  substeps: 4
  obstacle_margin: 0.5
  uncertain_obstacle_margin: 1.0
  uncertain_u_margin: 0.85
  goal_fraction: 0.5
  w_clear: 0.1
  clear_saturation: 5.0
  v_ref: 15.0
  time_bounds:
  - 0.9
  - 1.6
  n_retries: 2
  retry_bulge: 8.0
  max_iter: 1000
  max_cpu_time: 10.0
  robust_samples: ${oc.select:setting.n_samples,null}
  robust_goal_softness: 0.1
  robust_goal_window: 8
  robust_max_iter: 150
  robust_max_dropped: 1
  robust_u_margin: 1.0
parallel:
  name: serial
log:
  name: none
seed: 0
test_seed: 1000
n_train: 30
n_test: 200
n_val: 30
max_steps: 40
save_generator: true
resume: null
reuse_oracle_from: []
inject_oracle_failures: 0
train_disturbance_level: 0.0
benchmark_algos:
- trajopt
- toil
- dagger
- supervised
- nearest
budget_grid:
- 1
- 2
- 5
- 10
- 20
- 40
budget_algos:
- toil
- toil_no_coverage
- nearest
- supervised
- dagger
budget_dagger_max_n_train: null
ablation_rows:
- toil
- no_feedback
- no_coverage
- paper_selection
- median_bandwidth
- learner_tvlqr
- learner_rf
- learner_mlp
- detector_knn
- detector_ensemble
- nearest
