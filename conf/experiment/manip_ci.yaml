# @package _global_
# The whole hand path in about a minute on 2 cores (tests/test_manip.py runs it): tiny sizes,
# median-heuristic bandwidth (no validation sweep), one pass of the paper's coverage loop (the
# hand's default adaptive loop rolls out hundreds of fresh tasks), a short CMA-ES.
defaults:
  - override /domain: manip
  - override /learner: rf
n_train: 3
n_test: 3
n_val: 2
max_steps: 14
detector:
  bandwidth: median
algo:
  coverage: sequential
  max_passes: 1
  start_rating:
    tasks: 0
  recovery:
    draws: 0
oracle:
  max_generations: 3
  popsize: 8
  # what domain.disturbance.level > 0 turns on (conf/tuned/) stays off at these sizes: a test sets
  # the one it checks
  families: [push, lift]
  disturbance_draws: 0
  disturbance_level: 1.0
  disturbance_pass: 0.5
  disturbance_start: true
  min_generations: 2
domain:
  register_start: false
