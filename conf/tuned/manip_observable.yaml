# @package _global_
# The observable hand's best configuration on development instances (test_seed=1, 200 of them;
# docs/manip.md): the adaptive coverage loop (toil/coverage.py) from 10 initial plans, repairing
# from x0 where rollouts of fresh tasks fail, to a certified 0.97 or 60 oracle calls, with plans
# that hold under harder neighbouring centres of mass (oracle.com_margin: 5 mm further out and
# higher). `python scripts/train.py domain=manip` selects it; any key below can be overridden. TOIL's
# own keys (the loop, the start rating, the recovery plans): conf/tuned/algo/toil_manip_observable.yaml.
#
# Under run-time disturbances (domain.disturbance.level > 0, the one switch; docs/robustness.md),
# chosen on development instances at level 1.5: each plan runs in the goal frame of the
# cylinder's start; the oracle searches lifts first and scores every candidate under 8 draws of
# the servo-target noise and friction spread at level 1.5; a start rating flies every whole plan
# on 400 fresh tasks disturbed at level 1.5; recovery plans where a kept plan ran out short of
# the goal. `${when_disturbed:ON,OFF}` is ON when domain.disturbance.level > 0 (toil/cli.py).
n_train: 10
domain:
  register_start: ${when_disturbed:true,false}
oracle:
  com_margin: 0.005
  families: ${when_disturbed:[lift,push],[push,lift]}
  disturbance_draws: ${when_disturbed:8,0}
  disturbance_level: ${when_disturbed:1.5,1.0}
  disturbance_pass: ${when_disturbed:0.75,0.5}
  disturbance_start: ${when_disturbed:false,true}
  min_generations: ${when_disturbed:3,2}
benchmark_algos: ${when_disturbed:[toil,nearest],[toil,supervised,nearest]}   # scripts/benchmark.py: an online solve with COM slack takes tens of seconds here, DAgger hours (bench_generation.py times the oracle on fewer instances); under disturbances each also scores 8 draws
