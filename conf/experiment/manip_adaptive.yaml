# @package _global_
# The observable hand with the adaptive coverage loop (toil/coverage.py): 10 initial plans, then
# repairs where rollouts of training and fresh tasks fail, up to 60 oracle calls in all.
# call_from=x0 and the budget were chosen on development instances (test_seed=1, 200 of them)
# and the loop's own fresh streams, against call_from=first_uncovered (the loop's default) and
# against n_train=30 with 80 calls: a repair from x0 is a whole plan for the failing centre of
# mass, which later rollouts near it keep, and its solve did not fail where mid-rollout ones did.
# target_success=0.97 is not expected to certify at this budget: the loop runs to max_oracle_calls
# and metrics.json reports the bound the final generator reached.
# python scripts/train.py experiment=manip_adaptive
defaults:
  - override /domain: manip
  - override /learner: rf
n_train: 10
algo:
  coverage: adaptive
  target_success: 0.97
  max_oracle_calls: 60
  call_from: x0
