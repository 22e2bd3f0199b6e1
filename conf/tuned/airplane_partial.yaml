# @package _global_
# The partially observable airplane's best configuration on development instances (test_seed=1,
# 200 of them; docs/airplane.md, docs/history): TOIL commits to the robust plan its first pick
# belongs to and, from the observed transitions, flies the member whose posterior sample best
# predicts them, moving to another plan when none of this one's members predicts well
# (detector.identify=library). No coverage calls (conf/tuned/algo/toil_airplane_partial.yaml): the
# robust plans' members already cover the posterior. `python scripts/train.py setting=partial` selects it; any key below can be overridden.
detector:
  identify: library
  condition_weight: 4
  sticky: true
  progress: true
benchmark_algos: [trajopt, toil, supervised, nearest]   # scripts/benchmark.py: DAgger's labels are robust solves, hours here
