# Random forest feed-forward (x, v) -> (u, dt) per trajectory, plus TVLQR correction.
# No bootstrap: the trees reproduce their trajectory (bootstrap blurs it, see README).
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
