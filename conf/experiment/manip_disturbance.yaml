# @package _global_
# The observable hand under run-time disturbances (docs/robustness.md): each plan runs in the goal
# frame of the cylinder's start (domain.register_start, domains/manip/registration.py), and the
# oracle scores every candidate also under 8 draws of the servo-target noise and friction spread
# at level 1.5 (oracle.disturbance_draws; the start pose left out of the draws, since the frame
# takes it), preferring plans that pass 3 of 4 of them. Chosen on development instances
# (test_seed=1, 50 of them, at level 1.5) against the plain oracle with and without the frame, 12
# draws at level 2, and domain.feedback_gain 0.5. The paper's setting (no disturbance) is
# unchanged by either key; the test level is still domain.disturbance.level.
# python scripts/robustness.py experiment=manip_disturbance
defaults:
  - override /domain: manip
  - override /learner: rf
domain:
  register_start: true
oracle:
  disturbance_draws: 8
  disturbance_level: 1.5
  disturbance_pass: 0.75
  disturbance_start: false
  min_generations: 3
