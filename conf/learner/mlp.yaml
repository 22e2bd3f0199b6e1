# MLP ensemble feed-forward (x, v) -> (u, dt) per trajectory, plus TVLQR correction.
# fit_on: knots (the trajectory's own knots, gains applied online) | tube (TVLQR-labelled
# states perturbed around every knot; the MLP is then the whole controller). See README.
_target_: toil.generator.ControllerSpec
name: mlp
feedback: true
fit_on: knots
tube_samples: 10
tube_scale: 0.05
tube_condition_scale: 0.05
regressor:
  _target_: toil.learners.mlp.MLPEnsemble
  n_members: 5
  hidden: 32
  depth: 2
  activation: tanh
  max_iter: 600
  learning_rate: 0.01
  random_state: 0
