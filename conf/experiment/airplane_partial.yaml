# @package _global_
# The partially observable airplane as reported (docs/results.md): TOIL commits to the robust
# plan its first pick belongs to and, from the observed transitions, flies the member whose
# posterior sample best predicts them (detector.identify=library: another plan when none of
# this one's members predicts well). Chosen on development instances (test_seed=1, 200 instances).
# python scripts/train.py experiment=airplane_partial
# To certify it (a lower bound on success over fresh tasks), add algo.coverage=adaptive
# algo.call_from=x0: that loop plans only from a task's x0, the one kind of plan identify can fly.
defaults:
  - override /setting: partial
algo:
  max_passes: 0          # no coverage calls: the robust plans' members already cover the posterior
detector:
  identify: library
  condition_weight: 4
  sticky: true
  progress: true
