# @package _global_
# The partially observable hand: the defaults (30 training observations, the robust oracle over
# 6 centres of mass) are its best measured configuration on development instances (docs/manip.md).
#
# Under run-time disturbances (domain.disturbance.level > 0, the one switch; docs/robustness.md),
# chosen on development measurements at level 1.5: each plan runs in the goal frame of the
# cylinder's start; the robust oracle searches lifts first and scores every candidate under 8
# draws of the servo-target noise and friction spread at level 1.5; a start rating flies every
# whole plan on 200 fresh tasks disturbed at level 1.5. `${when_disturbed:ON,OFF}` is ON when
# domain.disturbance.level > 0 (toil/cli.py).
domain:
  register_start: ${when_disturbed:true,false}
oracle:
  families: ${when_disturbed:[lift,push],[push,lift]}
  disturbance_draws: ${when_disturbed:8,0}
  disturbance_level: ${when_disturbed:1.5,1.0}
  disturbance_pass: ${when_disturbed:0.75,0.5}
  disturbance_start: ${when_disturbed:false,true}
  min_generations: ${when_disturbed:3,2}
benchmark_algos: [toil, supervised, nearest]   # scripts/benchmark.py: a robust online solve of the hand takes about a minute, DAgger hours; under disturbances the same rows
