# @package _global_
# experiment=manip_partial_disturbance (the partially observable hand at its default sizes, each
# plan in the goal frame of the cylinder's start) with recovery plans (toil/recovery.py,
# docs/robustness.md): after the coverage loop, 30 disturbed rollouts of each training task at
# level 1.5; where the kept plan ran out short of the goal and the episode failed, a robust oracle
# plan from there (at most 80), replayed in the frame of its start where a test episode's plan runs
# out. The draws are those chosen for the observable hand (experiment=manip_disturbance_recovery);
# on development instances (test_seed=1, 50, level 1.5) checked against no recovery plans only.
# python scripts/robustness.py experiment=manip_partial_disturbance_recovery
defaults:
  - manip_partial_disturbance
algo:
  recovery:
    draws: 30
    level: 1.5
    max_calls: 80
