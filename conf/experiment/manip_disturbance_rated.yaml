# @package _global_
# The observable hand under run-time disturbances (docs/robustness.md), from its reported
# configuration (experiment=manip_adaptive_margin: the adaptive loop, plans with COM slack): each
# plan runs in the goal frame of the cylinder's start (domain.register_start); a start rating
# (toil/start_rating.py) flies every whole plan on 400 fresh tasks disturbed at level 1.5, and a
# test episode starts on the plan that reached the goal most often on the 20 rating tasks nearest
# its COM, kept to its last knot; recovery plans (toil/recovery.py: 30 disturbed rollouts of each
# training task at level 1.5, at most 80 calls) where a kept plan runs out short of the goal. The
# adaptive loop's certificate is computed again on the final generator. Chosen on development
# instances (test_seed=1, 50, levels 0 and 1.5) against manip_adaptive_margin with the frame alone,
# with 200 rating tasks, and with and without the recovery plans.
# python scripts/robustness.py experiment=manip_disturbance_rated
defaults:
  - manip_adaptive_margin
domain:
  register_start: true
algo:
  start_rating:
    tasks: 400
    level: 1.5
    neighbours: 20
    commit: true
  recovery:
    draws: 30
    level: 1.5
    max_calls: 80
