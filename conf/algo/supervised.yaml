# The paper's baseline 2: one random forest on all pairs of the initial trajectories.
name: supervised
_target_: toil.algorithms.supervised.run   # its entry point, run(ctx) -> (test rollouts, metrics, generator or None)
regressor_name: rf
regressor:
  _target_: toil.learners.forest.RandomForest
  n_estimators: 100
  bootstrap: true
  max_features: 1.0
  random_state: 0
answers_from: null   # a TOIL run directory: fit on every answer TOIL's oracle gave (scripts/benchmark.py gives its TOIL row's); null: one initial call per training task
