# TOIL's own keys of the observable hand's default (conf/tuned/manip_observable.yaml): the adaptive
# loop from 10 initial plans, repairs from x0, to a certified 0.97 or 60 oracle calls; under
# disturbances (`${when_disturbed:ON,OFF}`, domain.disturbance.level > 0) a start rating of 400
# fresh tasks disturbed at level 1.5 and recovery plans (30 disturbed rollouts of each training
# task at level 1.5, at most 80 calls).
coverage: adaptive
target_success: 0.97
max_oracle_calls: 60
call_from: x0
start_rating:
  tasks: ${when_disturbed:400,0}
  level: 1.5
recovery:
  draws: ${when_disturbed:30,0}
  level: 1.5
  max_calls: 80
