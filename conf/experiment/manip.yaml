# @package _global_
# The paper's sizes for the hand (section 5.2): 40 training centres of mass, 50 test.
# python scripts/train.py experiment=manip   (docs/manip.md says what it costs)
defaults:
  - override /domain: manip
  - override /learner: rf
n_train: 40
n_test: 50
n_val: 10
max_steps: 20      # the oracle's plans have 12 knots; room for replans from coverage states
