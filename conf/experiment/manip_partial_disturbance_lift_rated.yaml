# @package _global_
# The partially observable hand at its default sizes under run-time disturbances
# (docs/robustness.md), from experiment=manip_partial_disturbance_rated (the start's frame, a start
# rating of 200 fresh tasks at level 1.5) with robust plans made to tolerate the noise: the oracle
# searches the lift family first and scores every candidate also under 8 draws of the servo-target
# noise and friction spread at level 1.5, as experiment=manip_disturbance_lift_rated does for the
# observable hand. Chosen on development measurements against manip_partial_disturbance_rated: on
# the rating's own 200 fresh tasks (the same tasks and draws for both) the rated start's
# leave-one-out success was 0.96 against 0.89 (paired p = 0.0066); on the 50 development
# instances (test_seed=1, level 1.5) TOIL reached 45/50 against 49/50 (p = 0.22).
# python scripts/robustness.py experiment=manip_partial_disturbance_lift_rated
defaults:
  - manip_partial_disturbance_rated
oracle:
  families: [lift, push]
  disturbance_draws: 8
  disturbance_level: 1.5
  disturbance_pass: 0.75
  disturbance_start: false
  min_generations: 3
