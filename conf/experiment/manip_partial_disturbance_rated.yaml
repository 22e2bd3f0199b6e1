# @package _global_
# experiment=manip_partial_disturbance (the partially observable hand at its default sizes, each
# plan in the goal frame of the cylinder's start) with a start rating (toil/start_rating.py,
# docs/robustness.md): after the coverage loop, every whole plan is flown on 200 fresh tasks
# (fresh observations, their hidden COMs and disturbances at level 1.5), and a test episode starts
# on the plan that reached the goal most often on the 20 rating tasks nearest its observation,
# kept to its last knot. Chosen on development instances (test_seed=1, 50, levels 0 and 1.5)
# against the same answers without the rating and with recovery plans instead.
# python scripts/robustness.py experiment=manip_partial_disturbance_rated
defaults:
  - manip_partial_disturbance
algo:
  start_rating:
    tasks: 200
    level: 1.5
    neighbours: 20
    commit: true
