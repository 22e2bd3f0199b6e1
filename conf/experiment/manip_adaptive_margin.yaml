# @package _global_
# The observable hand's reported configuration: the adaptive coverage loop of manip_adaptive
# (10 initial plans, repairs from x0 where rollouts of fresh tasks fail, target 0.97, at most 60
# calls) with plans that hold under harder neighbouring centres of mass (oracle.com_margin: the
# COM 5 mm further out and, apart, 5 mm higher). Chosen on development instances (test_seed=1,
# 200 of them) against manip_adaptive without the margin; docs/manip.md has the diagnosis: the
# nearest library plan tipped because plain plans sit on the edge of tipping for their own COM.
# python scripts/train.py experiment=manip_adaptive_margin
defaults:
  - manip_adaptive
oracle:
  com_margin: 0.005
