# @package _global_
# The observable hand under run-time disturbances (docs/robustness.md), from
# experiment=manip_disturbance_rated (the adaptive loop with COM slack, the start's frame, a start
# rating of 400 tasks at level 1.5, recovery plans) with plans made to tolerate the noise: the
# oracle searches the lift family first (a push only where no lift is found) and scores every
# candidate also under 8 draws of the servo-target noise and friction spread at level 1.5, as
# experiment=manip_disturbance does. Chosen on development instances (test_seed=1, 50, levels 0
# and 1.5) against manip_disturbance_rated, the same with lift first but no draws, and
# manip_disturbance (push plans with the draws) with a 200-task rating.
# python scripts/robustness.py experiment=manip_disturbance_lift_rated
defaults:
  - manip_disturbance_rated
oracle:
  families: [lift, push]
  disturbance_draws: 8
  disturbance_level: 1.5
  disturbance_pass: 0.75
  disturbance_start: false
  min_generations: 3
