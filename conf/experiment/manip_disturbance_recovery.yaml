# @package _global_
# experiment=manip_disturbance (the start's frame and the disturbance-drawing oracle) with recovery
# plans (toil/recovery.py, docs/robustness.md): after the coverage loop, 30 disturbed rollouts of
# each training task at level 1.5; where the kept plan ran out short of the goal and the episode
# failed, an oracle plan from there (at most 80), replayed in the frame of its start where a test
# episode's plan runs out. Chosen on development instances (test_seed=1, 50, level 1.5) against
# 3, 10 and 20 draws (at most 50 calls).
# python scripts/robustness.py experiment=manip_disturbance_recovery
defaults:
  - manip_disturbance
algo:
  recovery:
    draws: 30
    level: 1.5
    max_calls: 80
