# The paper's recipe: a bootstrap random forest per trajectory, no feedback.
_target_: toil.generator.ControllerSpec
name: rf_paper
feedback: false
regressor:
  _target_: toil.learners.forest.RandomForest
  n_estimators: 100
  bootstrap: true
  max_features: 1.0
  min_samples_leaf: 1
  random_state: 0
