# @package _global_
# The paper's partially observable hand (section 5.2): the policy sees o = (radius, length)
# only; 40 training observations with 2 centres of mass each (the robust oracle adds fresh
# draws from P(alpha | o) up to oracle.robust_samples), 50 test observations.
# python scripts/train.py experiment=manip_partial   (docs/manip.md says what it costs)
defaults:
  - override /domain: manip
  - override /learner: rf
  - override /setting: partial
n_train: 40
n_test: 50
n_val: 10
max_steps: 20
setting:
  n_samples: 2
oracle:
  robust_samples: 12   # the robust problem over 12 centres of mass (the task's 2 + 10 drawn from P(alpha | o)); chosen on development instances (test_seed=1): 6 gave TOIL 41/50, 12 50/50 (docs/manip.md)
