# @package _global_
# The partially observable hand at its default sizes under run-time disturbances
# (docs/robustness.md): each plan runs in the goal frame of the cylinder's start
# (domain.register_start, domains/manip/registration.py), so a grasp or push made for the home
# pose meets the cylinder where the plan expects it. Chosen on development instances
# (test_seed=1, 50 of them, at level 1.5) against the same answers without the frame. The oracle
# is the plain robust one (no disturbance draws); the test level is domain.disturbance.level.
# python scripts/robustness.py experiment=manip_partial_disturbance
defaults:
  - override /domain: manip
  - override /learner: rf
  - override /setting: partial
domain:
  register_start: true
