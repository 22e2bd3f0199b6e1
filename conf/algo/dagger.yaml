# The paper's baseline 3: DAgger with the trajectory optimizer as the expert.
name: dagger
_target_: toil.algorithms.dagger.run   # its entry point, run(ctx) -> (test rollouts, metrics, generator or None)
iterations: 4
beta0: 1.0          # iteration 1 follows the expert
beta_decay: 0.5     # beta_i = beta0 * beta_decay^i
min_intervals: 2    # smallest knot budget of a label's plan
tasks_per_iteration: null   # null: every training task each iteration; k: a random k of them (each label is an oracle call)
regressor_name: rf
regressor:
  _target_: toil.learners.forest.RandomForest
  n_estimators: 100
  bootstrap: true
  max_features: 1.0
  random_state: 0
