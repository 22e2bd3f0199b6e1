domain:
  _target_: domains.manip.domain.ManipDomain
  radius: 0.035
  length: 0.16
  mass: 0.4
  goal:
  - 0.2
  - 0.0
  radius_range:
  - 0.03
  - 0.04
  length_range:
  - 0.13
  - 0.17
  com_clip: 0.95
  posterior_clip: 0.85
  dt_range:
  - 0.02
  - 1.0
  fixed_com: null
  feedback_gain: 0.0
  n_threads: 2
  fingertip_features: false
  hold_s: 1.0
  tolerances:
    goal_tolerance: 0.02
    final_tilt: 10.0
    max_tilt: 25.0
    rest_speed: 0.05
    max_penetration: 0.006
    max_table_force: 30.0
    lift_height: 0.01
  bandwidth_candidates:
  - 0.125*median
  - 0.25*median
  - 0.5*median
  selection:
    condition_weight: 5.0
    sticky: true
    progress: true
    knot_query: true
    fallback: nearest_knot
  register_start: true
  disturbance:
    level: 0.0
    pose_std: 0.01
    yaw_std: 0.3
    palm_noise: 0.002
    joint_noise: 0.02
    friction_log_std: 0.15
setting:
  name: partial
  n_samples: 5
algo:
  name: toil
  _target_: toil.algorithms.toil.run
  max_passes: 5
  coverage: sequential
  target_success: 0.95
  confidence: 0.95
  max_oracle_calls: 100
  fresh_per_pass: 20
  n_certify: null
  max_certify: 400
  call_from: first_uncovered
  call_uncovered: false
  start_rating:
    tasks: 200
    level: 1.5
    neighbours: 20
    commit: true
  recovery:
    draws: 0
    level: 1.0
    max_calls: 50
learner:
  _target_: toil.generator.ControllerSpec
  name: rf
  feedback: true
  regressor:
    _target_: toil.learners.forest.RandomForest
    n_estimators: 10
    bootstrap: false
    max_features: 1.0
    min_samples_leaf: 1
    random_state: 0
detector:
  _target_: toil.detectors.GaussianMMD
  name: mmd
  bandwidth: auto
  candidates: null
  condition_weight: null
  sticky: null
  progress: null
  knot_query: null
  fallback: null
  identify: null
oracle:
  _target_: domains.manip.oracle.ManipCMAOracle
  families:
  - lift
  - push
  stop_at_first_success: true
  popsize: 10
  max_generations: 8
  min_generations: 3
  give_up_generations: 4
  sigma0: 0.15
  robust_samples: 6
  finger_torque_weight: 0.1
  failure_penalty: 20.0
  margin_weight: 0.5
  seed: 0
  disturbance_draws: 8
  disturbance_level: 1.5
  disturbance_pass: 0.75
  disturbance_start: false
parallel:
  name: serial
log:
  name: none
seed: 0
test_seed: 1
n_train: 30
n_test: 50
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
