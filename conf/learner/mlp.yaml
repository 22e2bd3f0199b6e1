# MLP ensemble local controllers (toil/learners/mlp.py; docs/neural.md has the measurements).
# fit_on: what each controller's ensemble is fit to, at its plan's knots:
#   knots               (u, dt); the TVLQR correction is added online (the MLP's own slope adds to it)
#   tube                TVLQR-labelled states perturbed around every knot; the MLP is the whole controller
#   sobolev             (u, dt) and the TVLQR law's Jacobian -K_j across the plan (Sobolev training):
#                       the MLP learns the feedback and is the whole controller
#   sobolev_feedforward (u, dt) and a zero Jacobian across the plan: a feed-forward flat across the plan,
#                       so it does not fight the TVLQR correction added online
# Default sobolev_feedforward with jacobian_weight 1 and refit_output (each member's output layer
# solved so the knots are reproduced exactly): chosen on development instances only (test_seed=1,
# training seeds 0 and 1): 50/50 with 30 oracle calls on both, where knots got 41/50 (57 calls) and
# 43/50 (45), sobolev (jacobian_weight 100) 49/50 (30) and 49/50 (40); on the hand (dev) 48/50 as
# learner=rf (observable), 36/50 against rf's 31/50 (partial). docs/neural.md.
# device: cpu | cuda (where torch.cuda.is_available(); the fit is float64 either way).
_target_: toil.controllers.controller_spec
name: mlp
device: cpu
feedback: true
fit_on: sobolev_feedforward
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
  jacobian_weight: 1.0   # the slope term's weight (relative to the law's own mean square slope)
  refit_output: true
  random_state: 0
